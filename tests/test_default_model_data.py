"""``scripts/default_model.py data``: the default model's sequences hold the kind of cloud
``slam-pr map`` describes for their sensor, so that the shipped model is trained and tested on
what the mapping pipeline gives it: merged sub-maps with SLAM ground truth for a 16-beam sensor,
single deskewed scans with the true poses for a dense one."""

from __future__ import annotations

import json

import numpy as np

from pr_model.horto import read_sequence
from slam_pr.sim.lidar import SPECS

TINY = ("--rows", "1", "--row-length", "10", "--max-scans", "80")


def test_every_sensor_kind_trains_and_tests_the_default_model(load_script):
    script = load_script("default_model")
    for specs in (script.TRAIN, script.TEST):
        assert {sensor for _, sensor, _, _ in specs} & script.MERGED, "no merged 16-beam sequence"
        assert {sensor for _, sensor, _, _ in specs} - script.MERGED, "no dense sequence"
    train_seeds = {seed for *_, seed, _ in script.TRAIN}
    assert not train_seeds & {seed for *_, seed, _ in script.TEST}  # test worlds are unseen worlds
    assert {world for world, *_ in script.TRAIN} == {"orchard", "polytunnel", "greenhouse"}


def test_a_sixteen_beam_sequence_is_mapped_and_exported_as_merged_clouds(tmp_path, load_script):
    script = load_script("default_model")
    out = tmp_path / "orchard_os16_s3"
    script.make_sequence(out, "orchard", "os16", 3, TINY)
    export = json.loads((out / "horto" / "export.json").read_text())
    assert export["cloud"] == "merged"
    assert export["trajectory"] == str(out / "map" / "trajectory.tum")  # SLAM ground truth
    assert json.loads((out / "map" / "run.json").read_text())["descriptor_input"] == "merged"
    assert not list(out.glob("*.bag"))  # training reads the HORTO folder only
    seq = read_sequence(out / "horto")
    one_sweep = len(SPECS["os16"].elevations_deg) * SPECS["os16"].columns  # at most, every beam a return
    assert seq.read_scan(len(seq) // 2).shape[0] > one_sweep

    dense = tmp_path / "orchard_vlp32_s3"
    script.make_sequence(dense, "orchard", "vlp32", 3, TINY)
    assert not (dense / "map").exists() and not (dense / "horto" / "export.json").exists()
    truth = np.loadtxt(dense / "ground_truth.tum")[:, 1:4]
    np.testing.assert_allclose(read_sequence(dense / "horto").positions[:, :2], truth[:, :2], atol=1e-6)
