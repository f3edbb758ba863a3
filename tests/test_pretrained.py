"""The default SPVSoAP3D that ships with pr_model: it loads offline (``weights_only``), describes
deterministically, and on a simulated orchard it was not trained on (another seed, another
layout) it recognises places better than the same network untrained, and better than chance.
"""

from __future__ import annotations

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
    torch.manual_seed(0)
    untrained = pr_model.build_model("spvsoap3d", **trained.config).eval()
    recall = {}
    for name, model in (("trained", trained), ("untrained", untrained)):
        desc = describe_sequence(model, seq)
        recall[name] = evaluate_sequence(model, seq, R_TH, WINDOW, descriptors=desc)
    queries = recall["trained"]["queries"]
    assert queries >= 30
    # Chance: the expected recall@1 of a database scan drawn at random for each query.
    gt = loop_ground_truth(seq.positions, seq.labels, R_TH, WINDOW)
    chance = np.mean([true_revisit(seq.positions, seq.labels, int(q), np.arange(int(q) - WINDOW), R_TH).mean()
                      for q in gt.anchors])
    r1, r0 = recall["trained"]["recall@1"], recall["untrained"]["recall@1"]
    assert r1 > chance + 0.2, (r1, chance)
    assert r1 > r0 + 0.1, (r1, r0)
