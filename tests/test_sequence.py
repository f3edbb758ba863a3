"""simulate -> bag (each format) -> read back gives identical points, times, poses and fixes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pr_model.horto import read_sequence
from slam_pr.io.bag import open_bag
from slam_pr.io.gnss import GeodeticDatum, geodetic_to_enu
from slam_pr.io.reference import read_navsatfix, read_odometry
from slam_pr.io.tum import read_tum
from pr_model.row_boxes import RowBoxes
from slam_pr.segments import Segment, Segments
from slam_pr.sim.config import SensorParams
from slam_pr.sim.sequence import START_NS, Simulation, simulate
from tests.conftest import small_config


@pytest.mark.parametrize(("fmt", "sensor"), [("ros1", "vlp32"), ("ros2", "os16"), ("mcap", "os64")])
def test_round_trip_through_each_bag_format(tmp_path, fmt, sensor):
    cfg = small_config(format=fmt, sensor=SensorParams(name=sensor), max_scans=6)
    result = simulate(cfg, tmp_path)
    sim = Simulation(cfg)  # same seeds: the same sweeps again, for comparison
    expected = list(sim.sweeps())
    with open_bag(result.bag) as bag:
        assert bag.pointcloud_topic == "/points"
        scans = list(bag)
        stamps, poses = read_odometry(bag, "/ground_truth")
        fixes = read_navsatfix(bag, "/gnss")
    assert len(scans) == len(expected) == 6
    for got, want in zip(scans, expected):
        rec = want.records.reshape(-1)
        rec = rec[np.isfinite(rec["x"])]
        assert got.stamp_ns == want.stamp_ns
        np.testing.assert_array_equal(got.points, np.stack([rec["x"], rec["y"], rec["z"]], 1).astype(np.float64))
        np.testing.assert_array_equal(got.intensity, rec["intensity"])
        t = rec["time"].astype(np.float64) if sensor == "vlp32" else rec["t"].astype(np.float64) * 1e-9
        np.testing.assert_allclose(got.times, t, atol=1e-9)
    np.testing.assert_array_equal(stamps, sim.stamps_ns)
    np.testing.assert_allclose(poses, sim.poses, atol=1e-9)
    tum_stamps, tum_poses = read_tum(tmp_path / "ground_truth.tum")
    np.testing.assert_array_equal(tum_stamps, sim.stamps_ns)
    np.testing.assert_allclose(tum_poses, sim.poses, atol=1e-6)
    datum = GeodeticDatum(*sim.world.datum)
    enu = geodetic_to_enu(fixes.lat, fixes.lon, fixes.alt, datum)
    keep = sim.fixes.stamps_ns + (sim.stamps_ns[0] - sim.lidar.stamp_offsets_ns(1)[0]) <= sim.stamps_ns[-1]
    np.testing.assert_allclose(enu, sim.fixes.enu[keep], atol=1e-4)


def test_outputs_beside_the_bag(small_bag):
    out = small_bag.out_dir
    for name in ("ground_truth.tum", "segments.json", "simulation.yaml"):
        assert (out / name).is_file()
    segments = Segments.load(out / "segments.json")
    assert [s.kind for s in segments].count("headland") == 2
    import yaml

    record = yaml.safe_load((out / "simulation.yaml").read_text())
    assert record["config"]["world"]["rows"] == 2  # resolved values, enough to reproduce the run
    assert record["derived"]["scans"] == small_bag.num_scans == 30
    assert not list(out.glob(".*tmp*"))  # no temporary left behind


def test_horto_export_has_true_poses_and_segment_labels(tmp_path):
    cfg = small_config(max_scans=12)
    simulate(cfg, tmp_path, horto=True)
    seq = read_sequence(tmp_path / "horto")
    sim = Simulation(cfg)
    assert len(seq) == 12
    np.testing.assert_allclose(seq.poses, sim.poses, atol=1e-5)
    np.testing.assert_array_equal(seq.labels, sim.world.segments.label(sim.poses[:, :2, 3]))
    np.testing.assert_array_equal(seq.timestamps, sim.stamps_ns)
    # gps.txt: the 5 Hz fixes at each 10 Hz scan's own stamp, not the nearest fix's (0.1 s away
    # for every other scan)
    fix_ns = START_NS + sim.fixes.stamps_ns
    at_scans = np.stack([np.interp(seq.timestamps, fix_ns, sim.fixes.enu[:, a]) for a in range(3)], axis=1)
    np.testing.assert_allclose(seq.gps, at_scans, atol=1e-6)
    cloud = seq.read_scan(5)
    assert cloud.shape[1] == 4 and len(cloud) > 10000
    # The segments in HORTO's row-box form label the path exactly as the polygons do.
    boxes = RowBoxes.from_dict(json.loads((tmp_path / "horto" / "row_boxes.json").read_text()))
    np.testing.assert_array_equal(boxes.label(seq.positions), seq.labels)


def test_row_boxes_of_a_turned_site_label_like_the_polygons():
    """A site whose rows run north-east: the row frame turns them onto x and boxes still fit."""
    world = Simulation(small_config(max_scans=1)).world
    theta = np.radians(35.0)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    turned = Segments(
        [Segment(s.id, s.name, s.kind, s.polygon @ rot.T, None if s.heading is None else theta) for s in world.segments]
    )
    rng = np.random.default_rng(0)
    path = rng.uniform([-10, -5], [25, 10], (2000, 2)) @ rot.T
    np.testing.assert_array_equal(turned.to_row_boxes(path).label(path), turned.label(path))


def test_simulating_into_a_folder_never_mixes_two_sequences(tmp_path):
    """Another format, or no --horto this time, would leave the earlier bag or horto/ beside the
    new sequence's ground truth: refused, naming them. The same run again replaces everything."""
    from slam_pr.errors import ConfigError

    first = simulate(small_config(max_scans=2, format="ros2"), tmp_path, horto=True)
    with pytest.raises(ConfigError, match="orchard_vlp32/, horto/ this run would leave"):
        simulate(small_config(max_scans=2), tmp_path)
    assert read_tum(tmp_path / "ground_truth.tum")[0].shape == (2,) and first.bag.is_dir()
    again = simulate(small_config(max_scans=3, format="ros2"), tmp_path, horto=True)
    assert read_tum(tmp_path / "ground_truth.tum")[0].shape == (3,) and again.bag == first.bag
    with pytest.raises(ConfigError, match="ground_truth.tum: exists and is not a folder"):
        simulate(small_config(max_scans=2), tmp_path / "ground_truth.tum")


@pytest.mark.parametrize("content, message", [
    ('{"segments": "x"}', "'segments' must be a list"),
    ('{"segments": [{"foo": 1}]}', "segment 0 has no 'id' or 'polygon'"),
    ('{"segments": [{"id": 0, "polygon": [[0, 0], [1, 0]]}]}', "segment 0 polygon must be at least 3"),
    ('{"segments": [7]}', "segment 0 must be a mapping"),
])
def test_a_malformed_segments_file_says_what_is_wrong_and_where(tmp_path, content, message):
    from slam_pr.errors import InputError

    path = tmp_path / "segments.json"
    path.write_text(content)
    with pytest.raises(InputError, match=f"segments.json: malformed segments file: {message}"):
        Segments.load(path)
