"""The default SPVSoAP3D that ships with pr_model: it loads offline (``weights_only``), describes
deterministically, and on a simulated orchard it was not trained on (another seed, another
layout) it recognises places far better than chance and than the paper's network untrained.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import pr_model
from pr_model.checkpoint import PRETRAINED, load_checkpoint
from pr_model.data.tuples import loop_ground_truth
from pr_model.eval.metrics import true_revisit
from pr_model.eval.protocol import describe_sequence, evaluate_sequence
from pr_model.horto import write_sequence
from slam_pr.sim.sequence import START_NS

STRIDE = 4  # every 4th sweep: about 0.5 m apart
R_TH = 3.0  # m; in 12 m rows, 10 m would make almost any same-row scan a hit
WINDOW = 40  # scans (20 m of path): the database of a query is its earlier pass

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_default_weights_are_small_and_load_offline():
    assert PRETRAINED.is_file(), f"{PRETRAINED} is missing"
    assert PRETRAINED.stat().st_size < 8e6  # a few MB, committed to the repository
    ckpt = load_checkpoint(PRETRAINED)  # weights_only=True inside
    model = pr_model.load_pretrained()
    assert model.name == ckpt["model"] == "spvsoap3d"
    cloud = np.random.default_rng(0).uniform(-20, 20, (20_000, 4)).astype(np.float32)
    a, b = model.describe(cloud), model.describe(cloud)
    assert a.shape == (model.descriptor_dim,)
    np.testing.assert_array_equal(a, b)  # deterministic at test time
    assert np.linalg.norm(a) == pytest.approx(1.0, abs=1e-5)


@pytest.fixture(scope="module")
def unseen_sequence(small_sim, tmp_path_factory):
    """The small simulated orchard (seed 0, 2 x 12 m rows; training used other seeds and 50 m rows)
    as a HORTO-3DLM sequence of deskewed sweeps."""
    clouds, poses = [], []
    for k in range(0, small_sim.num_scans, STRIDE):
        s = small_sim.lidar.sweep(small_sim.trajectory, k, START_NS)
        clouds.append(s.deskewed())
        poses.append(s.pose)
    poses = np.array(poses)
    labels = small_sim.world.segments.label(poses[:, :2, 3])
    return write_sequence(tmp_path_factory.mktemp("unseen") / "seq", clouds, poses, labels=labels)


def test_default_model_recognises_unseen_places(unseen_sequence):
    seq = unseen_sequence
    trained = pr_model.load_pretrained()
    assert trained.config.get("positional"), "the default model pools the fixed row-frame features"
    plain_config = {k: v for k, v in trained.config.items() if k not in ("positional", "pos_max_range", "pos_heights")}
    torch.manual_seed(0)
    plain = pr_model.build_model("spvsoap3d", **plain_config).eval()  # the paper's model, untrained
    recall = {}
    for name, model in (("trained", trained), ("plain", plain)):
        desc = describe_sequence(model, seq)
        result = evaluate_sequence(model, seq, R_TH, WINDOW, descriptors=desc)
        recall[name] = result["recall@1"]
        assert result["queries"] >= 30
    # Chance: the expected recall@1 of a database scan drawn at random for each query.
    gt = loop_ground_truth(seq.positions, seq.labels, R_TH, WINDOW)
    chance = np.mean([true_revisit(seq.positions, seq.labels, int(q), np.arange(int(q) - WINDOW), R_TH).mean()
                      for q in gt.anchors])
    # Measured on 2026-12-21 with world seeds 0-3 (this test is seed 0): trained 0.917-0.958
    # (the weights shipped that afternoon: 0.958, 0.917, 0.927, 0.958; those of 2026-12-25,
    # trained on merged OS-16 sub-maps too, 0.958 on seed 0), the same network
    # untrained (the fixed features alone) 0.896-0.969; on 2026-12-18 the paper's model untrained
    # 0.094-0.146 (about chance, 0.10), Scan Context 0.917-0.927. In 12 m rows training neither
    # gains nor loses much; its gain shows on the six full-size test sequences (README: recall@1
    # 0.920 against 0.899 untrained), and it is not measured here, where the difference is one
    # or two queries of 96.
    # Training kept what the fixed features give: had the learned features swamped them (as
    # they do without the small initial gain), recall@1 would fall by about half, below this.
    assert recall["trained"] > chance + 0.6, (recall, chance)
    assert recall["trained"] > recall["plain"] + 0.5, recall


def test_the_cli_describes_and_evaluates_with_the_shipped_weights(unseen_sequence, tmp_path):
    """``pr-model describe/evaluate --pretrained``: the shipped weights by name, wherever the
    package is installed; with a model name as well it is one clear error."""
    from typer.testing import CliRunner

    from pr_model.cli import app

    seq, runner = unseen_sequence, CliRunner()
    res = runner.invoke(app, ["describe", str(seq.root), "--pretrained", "--device", "cpu", "-o", str(tmp_path / "d.npy")])
    assert res.exit_code == 0, res.output
    np.testing.assert_allclose(np.load(tmp_path / "d.npy"), describe_sequence(pr_model.load_pretrained(), seq),
                               atol=1e-6)
    res = runner.invoke(app, ["evaluate", str(seq.root), "--pretrained", "--device", "cpu", "--r-th", str(R_TH),
                              "--window", str(WINDOW), "-o", str(tmp_path / "e")])
    assert res.exit_code == 0, res.output
    report = json.loads((tmp_path / "e" / "evaluation.json").read_text())
    assert report["checkpoint"] == str(PRETRAINED) and report["model"] == "spvsoap3d"
    for args in (["--pretrained", "-m", "scancontext"], ["-m", "spvsoap3d"]):
        res = runner.invoke(app, ["describe", str(seq.root), *args, "-o", str(tmp_path / "x.npy")])
        assert res.exit_code != 0 and "--pretrained" in str(res.exception), args
    assert not (tmp_path / "x.npy").exists()
