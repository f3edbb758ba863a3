"""Training, evaluation protocol and the ``pr-model`` CLI on two tiny synthetic HORTO sequences.

Each sequence drives a 30 m row east, a teardrop turn in the headland and the row back west
(so every place of the row is revisited in the opposite direction). The world is a few random
"trees" per 2 m cell seeded by the cell, so a revisit sees the same trees; segments are the
row's thirds (0, 1, 2) and the turn (3).
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pr_model.data.tuples import loop_ground_truth
from pr_model.errors import PRModelError
from pr_model.horto import write_sequence
from pr_model.models.base import PlaceRecognitionModel
from pr_model.train.config import TrainConfig
from tests.conftest import run_pr_model

ROOT = Path(__file__).resolve().parents[1]
SPACING = 1.0  # m between scans
GAP = 15  # scans: revisit gap and evaluation window of these short sequences
TINY = dict(cr=0.16, num_points=1000, d=64)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


# --- synthetic sequences ----------------------------------------------------------------------


def _path() -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) positions (m) and (N,) yaw (rad): the row east, a teardrop turn, the row back."""
    east = np.c_[np.arange(0.0, 30.0, SPACING), np.zeros(30)]
    t = np.linspace(0, 1, 2000)
    loop = np.c_[30 + 8 * np.sin(np.pi * t), 3 * np.sin(2 * np.pi * t)]
    arc = np.r_[0, np.cumsum(np.linalg.norm(np.diff(loop, axis=0), axis=1))]
    loop = loop[np.searchsorted(arc, np.arange(SPACING, arc[-1] - SPACING / 2, SPACING))]
    west = np.c_[np.arange(30.0, 0.0, -SPACING), np.full(30, 0.2)]
    xy = np.concatenate([east, loop, west])
    step = np.gradient(xy, axis=0)
    return xy, np.arctan2(step[:, 1], step[:, 0])


def _labels(xy: np.ndarray) -> np.ndarray:
    return np.where(xy[:, 0] > 30.0, 3, np.minimum(xy[:, 0] // 10, 2)).astype(np.int64)


def _world(seed: int, path_xy: np.ndarray) -> np.ndarray:
    """(M, 4) world points of the trees: 0-2 trees per 2 m cell, seeded by (seed, cell)."""
    parts = []
    for cx in range(-8, 26):
        for cy in range(-10, 10):
            rng = np.random.default_rng([seed, cx + 100, cy + 100])
            for _ in range(rng.integers(0, 3)):
                base = np.array([2 * cx, 2 * cy]) + rng.uniform(0, 2, 2)
                if np.min(np.linalg.norm(path_xy - base, axis=1)) < 1.2:
                    continue  # keep the track clear
                h = rng.uniform(1.0, 3.0)
                trunk = np.c_[base + rng.normal(0, 0.05, (15, 2)), rng.uniform(0, h, 15)]
                crown = np.c_[base + rng.normal(0, 0.6, (35, 2)), h + rng.normal(0, 0.5, 35)]
                pts = np.concatenate([trunk, crown])
                parts.append(np.c_[pts, np.full(len(pts), rng.uniform(0.2, 1.0))])
    return np.concatenate(parts)


def _scan(world: np.ndarray, xy: np.ndarray, yaw: float, rng: np.random.Generator) -> np.ndarray:
    """About 1500 points in the sensor frame (1 m above the ground, x forward)."""
    near = world[np.linalg.norm(world[:, :2] - xy, axis=1) < 15.0]
    near = near[rng.choice(len(near), min(len(near), 1200), replace=False)]
    r, a = 15 * np.sqrt(rng.uniform(0, 1, 300)), rng.uniform(0, 2 * np.pi, 300)
    ground = np.c_[xy + np.c_[r * np.cos(a), r * np.sin(a)], rng.normal(0, 0.03, 300), np.full(300, 0.1)]
    pts = np.concatenate([near, ground])
    d = pts[:, :2] - xy
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], pts[:, 2] - 1.0, pts[:, 3]]
    return (local + np.r_[rng.normal(0, 0.02, 3), 0]).astype(np.float32)


def make_sequence(root: Path, seed: int, *, recording: int = 0, shift: float = 0.0):
    """A sequence of world ``seed``; another ``recording`` of it samples other points and other
    noise (another day); ``shift`` (m, along x) moves the whole recording, world and path."""
    xy, yaw = _path()
    world = _world(seed, xy)
    rng = np.random.default_rng(seed + 1000 if recording == 0 else [seed + 1000, recording])
    poses = np.tile(np.eye(4), (len(xy), 1, 1))
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    poses[:, :2, 3] = xy + [shift, 0.0]
    scans = [_scan(world, p, a, rng) for p, a in zip(xy, yaw)]
    return write_sequence(root, scans, poses, labels=_labels(xy))


@pytest.fixture(scope="module")
def sequences(tmp_path_factory):
    base = tmp_path_factory.mktemp("horto")
    return [make_sequence(base / name, seed) for name, seed in (("SEQA", 1), ("SEQB", 2))]


def tiny_config(**overrides) -> TrainConfig:
    base = dict(model="spvsoap3d", model_config=TINY, mode="batch_hard", epochs=1, batch_size=8, revisit_gap=GAP,
                val_fraction=0.25, val_stride=3, augment_rotation=False, device="cpu", seed=0)
    return TrainConfig.parse({**base, **overrides})


# --- training ---------------------------------------------------------------------------------


def test_batch_hard_training_loss_falls(sequences, tmp_path):
    from pr_model.train.trainer import train

    # An untrained SPVSoAP3D maps every cloud to nearly the same descriptor (pairwise L2 ~ 0.002
    # here), so the loss starts near the margin and moves by the growth of that spread: a small
    # margin makes the fall visible in three short epochs.
    cfg = tiny_config(epochs=3, lr=2e-3, margin=0.05, val_fraction=0.0)
    result = train(cfg, [sequences[0].root], tmp_path / "run")
    losses = [e["loss"] for e in result.history["epochs"]]
    assert len(losses) == 3
    assert losses[-1] < 0.8 * losses[0], losses
    assert result.history["epochs"][0]["tuples_per_s"] > 0
    assert (tmp_path / "run" / "last.pt").is_file() and (tmp_path / "run" / "train_config.yaml").is_file()


def test_lazy_mode_step_uses_the_paper_tuples(sequences, tmp_path):
    from pr_model.checkpoint import load_checkpoint
    from pr_model.train.trainer import train

    cfg = tiny_config(mode="lazy", num_negatives=3, batch_size=2, max_tuples_per_epoch=2, val_fraction=0.0,
                      augment_rotation=True)
    result = train(cfg, [sequences[0].root], tmp_path / "run")
    (entry,) = result.history["epochs"]
    assert entry["tuples"] == 2 and entry["clouds_per_s"] == pytest.approx(5 * entry["tuples_per_s"])
    assert np.isfinite(entry["loss"]) and entry["loss"] >= 0
    assert load_checkpoint(result.last_checkpoint)["epoch"] == 1


def test_validation_queries_never_come_from_training_segments(sequences, tmp_path):
    from pr_model.train.data import load_training_data, validation_segment_count

    cfg = tiny_config()
    data = load_training_data([s.root for s in sequences], cfg.tuple_params(), val_fraction=0.25,
                              val_r_th=cfg.val_r_th, seed=3)
    for s in data.sequences:
        assert len(s.val_segments) == 1 and len(s.val_queries) > 0 and len(s.tuples) > 0
        held = np.isin(s.labels, s.val_segments)
        assert held[s.val_queries].all()
        for t in s.tuples:
            seen = np.r_[t.anchor, t.positive, t.negatives]
            assert not held[seen].any()
            assert s.labels[t.anchor] == s.labels[t.positive]
            assert (s.labels[t.negatives] != s.labels[t.anchor]).all()
    # a sequence that ships tuples under the requested parameters' name trains on those
    from pr_model.data.tuples import build_triplets

    seq = sequences[0]
    params = cfg.tuple_params()
    shipped = build_triplets(seq.positions, seq.labels, params)
    shipped.negatives = [n[:5] for n in shipped.negatives]
    copy = write_sequence(tmp_path / "SHIPPED", seq.iter_scans(), seq.poses, labels=seq.labels,
                          triplets={params.file_name(): shipped})
    (again,) = load_training_data([copy.root], params, val_fraction=0.25, seed=3).sequences
    assert again.tuple_source == f"triplet/{params.file_name()}"
    assert max(len(t.negatives) for t in again.tuples) == 5
    # at least one segment of three or more, and two always left for training
    assert validation_segment_count(3, 0.01) == 1 and validation_segment_count(4, 0.9) == 2
    assert validation_segment_count(2, 0.5) == 0 and validation_segment_count(10, 0.0) == 0


def test_one_batch_holds_anchors_positives_then_each_tuples_negatives(sequences):
    from pr_model.models import build_model
    from pr_model.train.data import TupleCollate, TupleDataset, load_training_data, negative_mask, rotate_z90

    cfg = tiny_config()
    data = load_training_data([s.root for s in sequences], cfg.tuple_params(), val_fraction=0.25, seed=3)
    model = build_model("spvsoap3d", **TINY)
    lazy = TupleDataset(data, model, lazy=True, num_negatives=2, augment_rotation=True, seed=0)
    ids = [i for i, t in enumerate(lazy.tuples) if t.seq == 0][:3]
    batch = TupleCollate(model)([lazy[i] for i in ids])
    labels, xy = batch["labels"], batch["xy"]
    assert batch["size"] == 3 and batch["negatives"] == 2 and len(labels) == 3 * 4
    assert int(batch["clouds"].batch.max()) + 1 == 12  # one model batch
    assert (labels[:3] == labels[3:6]).all() and (torch.linalg.norm(xy[:3] - xy[3:6], dim=1) <= cfg.pos_radius).all()
    negs, negs_xy = labels[6:].reshape(3, 2), xy[6:].reshape(3, 2, 2)
    assert (negs != labels[:3, None]).all()
    assert (torch.linalg.norm(negs_xy - xy[:3, None], dim=2) > cfg.neg_radius).all()
    assert [int(t.anchor) for t in (lazy.tuples[i] for i in ids)] == [int(np.argmin(np.linalg.norm(
        sequences[0].positions[:, :2] - p.numpy(), axis=1))) for p in xy[:3]]

    hard = TupleDataset(data, model, lazy=False, num_negatives=2, augment_rotation=False, seed=0)
    spread = [i for i in range(len(hard)) if hard.tuples[i].seq == 0][::3]  # anchors along the whole path
    pairs = TupleCollate(model)([hard[i] for i in spread])
    mask = negative_mask(pairs, cfg.neg_radius)
    b = pairs["size"]
    assert mask.shape == (b, 2 * b) and mask.any() and not mask[torch.arange(b), b + torch.arange(b)].any()
    d = torch.cdist(pairs["xy"][:b], pairs["xy"][: 2 * b])
    assert ((pairs["labels"][:b, None] != pairs["labels"][None, : 2 * b]) & (d > cfg.neg_radius) == mask).all()
    # neg_radius 0 (the default model's stage 2): every cloud of another segment, however near.
    any_other = negative_mask(pairs, 0.0)
    assert (any_other == (pairs["labels"][:b, None] != pairs["labels"][None, : 2 * b])).all()
    assert (any_other & (d <= cfg.neg_radius)).any()  # the near ones that neg_radius keeps out

    cloud = np.array([[1.0, 0.0, 0.5, 0.3]], np.float32)
    assert np.allclose(rotate_z90(cloud, 1), [[0.0, 1.0, 0.5, 0.3]]) and np.allclose(rotate_z90(cloud, 4), cloud)


@pytest.fixture(scope="module")
def site(sequences, tmp_path_factory):
    """SEQA recorded again on another day (other points, other noise), in SEQA's frame."""
    return make_sequence(tmp_path_factory.mktemp("site") / "SEQA_AGAIN", 1, recording=1)


def test_a_site_pairs_scans_of_its_two_recordings_and_holds_out_the_same_places_in_both(sequences, site):
    from pr_model.models import build_model
    from pr_model.train.data import TupleCollate, TupleDataset, load_training_data, negative_mask

    cfg = tiny_config()
    paths = [sequences[0].root, sequences[1].root, site.root]
    data = load_training_data(paths, cfg.tuple_params(), val_fraction=0.25, seed=3, sites=[[0, 2]])
    first, other, again = data.sequences
    assert first.frame == again.frame != other.frame and first.site == ["SEQA_AGAIN"] and not other.site
    # the site's held-out places are the same in both recordings (none reaches training through the other)
    assert (first.val_segments == again.val_segments).all() and len(first.val_segments) == 1
    for s in data.sequences:
        for t in s.tuples:
            p = s if t.positive_seq is None else data.sequences[t.positive_seq]
            assert not np.isin(np.r_[s.labels[t.anchor], p.labels[t.positive], s.labels[t.negatives]], s.val_segments).any()
            assert p.labels[t.positive] == s.labels[t.anchor]
            assert np.linalg.norm(p.seq.positions[t.positive, :2] - s.seq.positions[t.anchor, :2]) <= cfg.pos_radius
    across = [t for t in first.tuples if t.positive_seq is not None]
    assert across and {t.positive_seq for t in across} == {2} and first.summary()["tuples_across"] == len(across)
    assert not any(t.positive_seq is not None for t in other.tuples)
    # an across tuple's positive is read from the other recording, and the batch is one frame
    model = build_model("spvsoap3d", **TINY)
    dataset = TupleDataset(data, model, lazy=False, num_negatives=2, augment_rotation=False, seed=0)
    ids = [i for i, t in enumerate(dataset.tuples) if t.seq == 0 and t.positive_seq == 2][::4]
    ids += [i for i, t in enumerate(dataset.tuples) if t.seq == 2 and t.positive_seq is None][::4]
    t = dataset.tuples[ids[0]]
    whole = build_model("spvsoap3d", **{**TINY, "num_points": 10_000})  # samples every point: no draw
    item = TupleDataset(data, whole, lazy=False, num_negatives=2, augment_rotation=False, seed=0)[ids[0]]
    assert np.allclose(item["xy"][1], site.positions[t.positive, :2])
    voxels = lambda cloud: np.unique(cloud[0].numpy(), axis=0)  # noqa: E731
    assert np.array_equal(voxels(item["items"][1]), voxels(whole.preprocess(site.read_scan(t.positive))))
    assert not np.array_equal(voxels(item["items"][1]), voxels(whole.preprocess(sequences[0].read_scan(t.positive))))
    batch = TupleCollate(model)([dataset[i] for i in ids])
    assert (batch["frame"] == first.frame).all()
    mask = negative_mask(batch, cfg.neg_radius)
    b = batch["size"]
    n_first = sum(dataset.tuples[i].seq == 0 for i in ids)
    assert mask[:n_first, n_first:b].any()  # a scan of the other recording is a negative of this one's anchors
    # the sampler never mixes frames
    from pr_model.train.data import TupleBatchSampler

    frames = np.array(data.tuple_frames)
    for plan in TupleBatchSampler(data.tuple_frames, 8, seed=0).plan(0):
        assert len(set(frames[plan])) == 1


def test_recordings_that_do_not_share_a_frame_are_not_a_site(sequences, tmp_path):
    from pr_model.errors import DatasetError
    from pr_model.train.data import load_training_data

    params = tiny_config().tuple_params()
    away = make_sequence(tmp_path / "SEQA_ELSEWHERE", 1, recording=1, shift=500.0)
    with pytest.raises(DatasetError, match="share one frame"):
        load_training_data([sequences[0].root, away.root], params, sites=[[0, 1]])
    with pytest.raises(PRModelError, match="at least two"):
        load_training_data([sequences[0].root, away.root], params, sites=[[0, 0]])
    with pytest.raises(PRModelError, match="two sites"):
        load_training_data([sequences[0].root, sequences[1].root, away.root], params, sites=[[0, 1], [1, 2]])


def test_training_a_site_validates_each_recording_in_the_other(sequences, site, tmp_path):
    run = tmp_path / "run"
    done = run_pr_model("train", str(sequences[0].root), str(site.root), "--out", str(run), "--set", "model=spvsoap3d",
                        *[f"--set=model_config.{k}={v}" for k, v in TINY.items()], "--set", f"revisit_gap={GAP}",
                        "--set", "max_tuples_per_epoch=16", "--set", "val_stride=3", "--set", "device=cpu",
                        "--mode", "batch_hard", "--epochs", "1", "--site", f"{sequences[0].root},{site.root}")
    assert done.returncode == 0, done.stderr[-3000:]
    assert "(across recordings" in done.stderr  # the console reports it beside the pooled recall
    history = json.loads((run / "history.json").read_text())
    val = history["epochs"][0]["val"]
    assert set(val["across"]) == {"SEQA in SEQA_AGAIN", "SEQA_AGAIN in SEQA"}
    assert all(r["queries"] > 0 and 0 <= r["recall@1"] <= 1 for r in val["across"].values())
    within = sum(r["queries"] for r in val["sequences"].values())
    assert val["queries"] == within + sum(r["queries"] for r in val["across"].values())
    assert [d["site"] for d in history["data"]] == [["SEQA_AGAIN"], ["SEQA"]]
    assert all(d["tuples_across"] > 0 for d in history["data"])
    # a resume must name the same site; a folder that is not trained on is refused
    again = run_pr_model("train", str(sequences[0].root), str(site.root), "--out", str(run), "--resume", "--epochs", "2")
    assert again.returncode == 1 and "sites" in again.stderr, again.stderr[-2000:]
    bad = run_pr_model("train", str(sequences[0].root), "--out", str(tmp_path / "bad"), "--site",
                       f"{sequences[0].root},{site.root}")
    assert bad.returncode == 1 and "is not one of the training sequences" in bad.stderr
    assert "Traceback" not in bad.stderr


def test_resume_continues_from_the_last_epoch(sequences, tmp_path):
    from pr_model.checkpoint import load_checkpoint
    from pr_model.train.trainer import train

    cfg = tiny_config(max_tuples_per_epoch=8)
    run = tmp_path / "run"
    first = train(cfg, [sequences[0].root], run)
    assert [e["epoch"] for e in first.history["epochs"]] == [1]
    assert first.best_checkpoint is not None  # validation ran on the held-out segment
    with pytest.raises(PRModelError, match="already holds"):
        train(cfg, [sequences[0].root], run)
    with pytest.raises(PRModelError, match="lr"):
        train(cfg.replace(epochs=2, lr=1e-3), [sequences[0].root], run, resume=True)
    with pytest.raises(PRModelError, match="was trained on SEQA, not SEQA, SEQB"):
        train(cfg.replace(epochs=2), [sequences[0].root, sequences[1].root], run, resume=True)
    second = train(cfg.replace(epochs=2), [sequences[0].root], run, resume=True)
    history = json.loads((run / "history.json").read_text())
    assert [e["epoch"] for e in history["epochs"]] == [1, 2]
    assert history["epochs"][0] == json.loads(json.dumps(first.history["epochs"][0]))
    # The untrained model's validation is measured once, before the first epoch, and kept.
    assert 0.0 <= first.history["initial"]["val"]["recall@1"] <= 1.0
    assert history["initial"] == json.loads(json.dumps(first.history["initial"]))
    assert load_checkpoint(run / "last.pt")["epoch"] == 2 and second.epochs == 2
    # training.png is redrawn from the whole history: epoch 0 (before training), 1 and 2
    from pr_model.train.curves import history_figure

    loss_ax, recall_ax = history_figure(history).axes
    (loss_line,) = loss_ax.get_lines()
    assert list(loss_line.get_xdata()) == [1, 2]
    np.testing.assert_allclose(loss_line.get_ydata(), [e["loss"] for e in history["epochs"]])
    r1 = next(line for line in recall_ax.get_lines() if line.get_label() == "recall@1")
    assert list(r1.get_xdata()) == [0, 1, 2]
    np.testing.assert_allclose(r1.get_ydata(), [history["initial"]["val"]["recall@1"],
                                                *(e["val"]["recall@1"] for e in history["epochs"])])
    (best,) = [line for line in recall_ax.get_lines() if line.get_label().startswith("best.pt")]
    assert list(best.get_xdata()) == [history["best"]["epoch"]]
    assert (run / "training.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_an_interrupted_run_resumes_to_the_history_of_an_uninterrupted_one(sequences, tmp_path):
    """Stopped in its first epoch (no last.pt yet) a run starts again; stopped later, with last.pt
    two epochs old (checkpoint_every=2) and best.pt perhaps newer, it resumes and records the same
    epochs, best flags and best epoch as a run never stopped."""
    from pr_model.train.trainer import train

    cfg = tiny_config(max_tuples_per_epoch=8, epochs=4, checkpoint_every=2, lr=3e-3)
    data = [sequences[0].root]

    def stop_in(epoch: int):
        def progress(event: dict) -> None:
            if event["event"] == "step" and event["epoch"] == epoch:
                raise KeyboardInterrupt
        return progress

    run = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        train(cfg, data, run, progress=stop_in(1))
    assert (run / "history.json").exists() and not (run / "last.pt").exists()
    with pytest.raises(KeyboardInterrupt):
        train(cfg, data, run, progress=stop_in(4))  # starts again; last.pt from epoch 2
    train(cfg, data, run, resume=True)
    full = train(cfg, data, tmp_path / "full")

    def record(history: dict) -> tuple:
        return [(e["epoch"], e["val"]["recall@1"], e["best"]) for e in history["epochs"]], history["best"]

    assert record(json.loads((run / "history.json").read_text())) == record(json.loads(json.dumps(full.history)))


def test_hand_crafted_model_cannot_be_trained(sequences, tmp_path):
    from pr_model.train.trainer import train

    with pytest.raises(PRModelError, match="trainable=False"):
        train(TrainConfig(model="scancontext"), [sequences[0].root], tmp_path / "run")


# --- evaluation protocol ----------------------------------------------------------------------


class LookupModel(PlaceRecognitionModel):
    """A stub: the descriptor of a scan is looked up by the scan's bytes (an oracle when the
    table holds place-derived vectors, chance when it holds random ones)."""

    name = "lookup"

    def __init__(self, table: dict[bytes, np.ndarray], dim: int) -> None:
        super().__init__()
        self.table, self.dim = table, dim

    @property
    def descriptor_dim(self) -> int:
        return self.dim

    def describe_batch(self, clouds, batch_size: int = 16) -> np.ndarray:
        return np.stack([self.table[np.asarray(c, np.float32).tobytes()] for c in clouds]).astype(np.float32)


class LookupRanked(LookupModel):
    """Same, with its own distance, so evaluation goes through ``rank`` (as for Scan Context)."""

    def distance(self, queries, database):
        return np.linalg.norm(np.atleast_2d(queries)[:, None] - np.atleast_2d(database)[None], axis=2)


def _lookup(seq, desc: np.ndarray, cls=LookupModel) -> LookupModel:
    return cls({seq.read_scan(i).tobytes(): desc[i] for i in range(len(seq))}, desc.shape[1])


def test_evaluation_protocol_oracle_and_chance(sequences, tmp_path):
    from pr_model.eval.metrics import true_revisit
    from pr_model.eval.protocol import evaluate_sequence
    from pr_model.eval.range_sweep import plot_range_sweep, range_sweep

    seq = sequences[0]
    oracle = np.c_[seq.positions[:, :2], 1000.0 * seq.labels]  # same segment first, then nearest
    queries = loop_ground_truth(seq.positions, seq.labels, 10.0, GAP).anchors
    res = evaluate_sequence(_lookup(seq, oracle), seq, r_th=10.0, window=GAP)
    assert res["queries"] == len(queries) > 20
    assert res["recall@1"] == res["recall@1%"] == res["recall@5"] == 1.0
    ranked = evaluate_sequence(_lookup(seq, oracle, LookupRanked), seq, r_th=10.0, window=GAP)
    assert ranked == res
    strided = evaluate_sequence(_lookup(seq, oracle), seq, 10.0, GAP, queries=queries[::2], stride=3)
    assert strided["recall@1"] == 1.0 and 0 < strided["queries"] <= len(queries[::2])

    # random descriptors score the chance level: the mean share of true revisits in a database
    chance = np.mean([true_revisit(seq.positions, seq.labels, q, np.arange(q - GAP), 10.0).mean() for q in queries])
    rng = np.random.default_rng(0)
    draws = [evaluate_sequence(LookupModel({}, 8), seq, 10.0, GAP, descriptors=rng.normal(size=(len(seq), 8)))["recall@1"]
             for _ in range(30)]
    assert abs(np.mean(draws) - chance) < 0.06, (np.mean(draws), chance)

    sweep = range_sweep(LookupModel({}, 3), seq, window=GAP, steps=5, descriptors=oracle)
    assert sweep["r_th"][0] == 1.0 and sweep["r_th"][-1] == pytest.approx(sweep["segment_length"], abs=0.01)
    assert sweep["recall@1"][-1] == 1.0 and sweep["queries"] == sorted(sweep["queries"])
    png = plot_range_sweep({"oracle": sweep, "random": {**sweep, "recall@1": [0.1] * 5}}, tmp_path / "sweep.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_sweep_marks_where_a_querys_own_pass_enters_its_database(tmp_path):
    """One straight pass, 0.5 m a scan, never revisited: below the window's reach (GAP + 1 scans,
    8 m) it has no queries; past it every scan far enough in becomes a query of its own pass.
    The sweep reports that reach, so a recall that falls there is read as the protocol's."""
    from pr_model.eval.range_sweep import plot_range_sweep, range_sweep

    n = 60
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = 0.5 * np.arange(n)
    scans = [np.random.default_rng(i).normal(size=(50, 4)).astype(np.float32) for i in range(n)]
    seq = write_sequence(tmp_path / "straight", scans, poses, labels=np.zeros(n, dtype=np.int64))
    desc = np.random.default_rng(0).normal(size=(n, 4))
    sweep = range_sweep(LookupModel({}, 4), seq, r_ths=[4.0, 7.9, 8.1, 12.0], window=GAP, descriptors=desc)
    assert sweep["window_reach_m"] == pytest.approx(0.5 * (GAP + 1))
    assert sweep["queries"][:2] == [0, 0] and sweep["queries"][2] == n - GAP - 1 > 0
    png = plot_range_sweep({"random": sweep}, tmp_path / "sweep.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_queries_whose_only_revisit_is_their_own_pass_are_counted(tmp_path):
    """Out along a row and back, 0.5 m a scan, a headland turn between: with a window of GAP
    scans (8 m) and r_th = 10 m, every outbound query's only "revisit" is its own pass, and every
    return query has the outbound pass. The evaluation counts the first kind and says how far
    back the window reaches."""
    from pr_model.eval.protocol import evaluate_sequence

    out, turn = 0.5 * np.arange(60), 4
    x = np.r_[out, np.full(turn, out[-1] + 0.5), out[::-1]]
    y = np.r_[np.zeros(60), np.linspace(0.5, 2.0, turn), np.full(60, 2.5)]
    labels = np.r_[np.zeros(60), np.ones(turn), np.zeros(60)].astype(np.int64)
    poses = np.tile(np.eye(4), (len(x), 1, 1))
    poses[:, 0, 3], poses[:, 1, 3] = x, y
    scans = [np.random.default_rng(i).normal(size=(50, 4)).astype(np.float32) for i in range(len(x))]
    seq = write_sequence(tmp_path / "out_and_back", scans, poses, labels=labels)
    res = evaluate_sequence(LookupModel({}, 4), seq, r_th=10.0, window=GAP,
                            descriptors=np.random.default_rng(0).normal(size=(len(x), 4)))
    assert res["own_pass_queries"] == 60 - GAP - 1  # outbound scans 16 or more scans in
    assert res["queries"] == res["own_pass_queries"] + 60  # every return scan sees the outbound pass
    assert res["window_reach_m"] == pytest.approx(0.5 * (GAP + 1))
    # with the window past r_th, the own pass is left out and only true revisits remain
    wide = evaluate_sequence(LookupModel({}, 4), seq, r_th=10.0, window=40,
                             descriptors=np.random.default_rng(0).normal(size=(len(x), 4)))
    assert wide["own_pass_queries"] == 0 and wide["queries"] > 0
    # and the command line says so
    cli = run_pr_model("evaluate", str(seq.root), "-m", "scancontext", "--window", str(GAP), "-o", str(tmp_path / "e"))
    assert cli.returncode == 0, cli.stderr
    assert f"warning: out_and_back: 44 of the {res['queries']} queries have no revisit but their own pass" in cli.stdout
    # beside the paper's figures, recall over the true revisits alone: the return pass's 60
    report = json.loads((tmp_path / "e" / "evaluation.json").read_text())["sequences"]["out_and_back"]
    assert report["revisits_only"]["queries"] == 60 and 0.0 <= report["revisits_only"]["recall@1"] <= 1.0
    assert "Over the 60 true revisits alone: recall@1" in cli.stdout


def test_cross_validate_writes_table_iii(sequences, tmp_path):
    from pr_model.eval.cross_validation import cross_validate

    models = {"scancontext": TrainConfig(model="scancontext"),
              "spvsoap3d": tiny_config(max_tuples_per_epoch=8)}
    names = ["SEQA", "SEQB"]
    cross_validate(models, [s.root for s in sequences], tmp_path / "cv", window=GAP)
    with open(tmp_path / "cv" / "results.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["model"] + [f"{s} {m}" for s in [*names, "MEAN"] for m in ("R@1", "R@1%")]
    assert [r[0] for r in rows[1:]] == ["scancontext", "spvsoap3d"]
    for r in rows[1:]:
        vals = [float(v) for v in r[1:]]
        assert all(0.0 <= v <= 1.0 for v in vals)
        assert vals[4] == pytest.approx((vals[0] + vals[2]) / 2, abs=1e-4)  # MEAN R@1
        assert vals[5] == pytest.approx((vals[1] + vals[3]) / 2, abs=1e-4)  # MEAN R@1%
    md = (tmp_path / "cv" / "results.md").read_text().splitlines()
    assert md[0] == "| Model | SEQA R@1 / R@1% | SEQB R@1 / R@1% | MEAN R@1 / R@1% |"
    assert md[2].startswith("| scancontext | ") and md[3].startswith("| spvsoap3d | ")
    # under the table: how many queries of each sequence have no revisit but their own pass
    for n in names:
        ev = json.loads((tmp_path / "cv" / "folds" / n / "scancontext" / "evaluation.json").read_text())["evaluation"]
        assert ev["own_pass_queries"] > 0  # a window of GAP scans reaches back less than r_th here
        note = f"- {n}: {ev['own_pass_queries']} of the {ev['queries']} queries have no revisit but their own pass"
        assert any(line.startswith(note) for line in md), md
    # each learned model was trained without its test sequence
    fold = json.loads((tmp_path / "cv" / "folds" / "SEQA" / "spvsoap3d" / "evaluation.json").read_text())
    assert fold["settings"]["train_on"] == [str(sequences[1].root)]
    # a rerun reuses the finished folds instead of training again
    events = []
    cross_validate(models, [s.root for s in sequences], tmp_path / "cv", window=GAP, progress=events.append)
    assert {e["event"] for e in events} == {"cached"}

    # Fig. 5 asked for later: every fold is swept with the model it trained, none is trained
    # again, the table stays as it was, and each held-out sequence gets one figure of all models
    table = (tmp_path / "cv" / "results.csv").read_text()
    best = tmp_path / "cv" / "folds" / "SEQA" / "spvsoap3d" / "train" / "best.pt"
    stamp = best.stat().st_mtime_ns
    events.clear()
    swept = cross_validate(models, [s.root for s in sequences], tmp_path / "cv", window=GAP, sweep=True,
                           progress=events.append)
    assert [e["event"] for e in events] == ["sweep"] * 4 and best.stat().st_mtime_ns == stamp
    assert (tmp_path / "cv" / "results.csv").read_text() == table
    assert swept["figures"] == {n: tmp_path / "cv" / f"range_sweep_{n}.png" for n in names}
    assert all(p.read_bytes()[:4] == b"\x89PNG" for p in swept["figures"].values())
    for n in names:
        sweeps = [swept["results"][m][n]["sweep"] for m in models]
        assert sweeps[0]["r_th"] == sweeps[1]["r_th"] and sweeps[0]["queries"] == sweeps[1]["queries"]
    events.clear()
    cross_validate(models, [s.root for s in sequences], tmp_path / "cv", window=GAP, sweep=True, progress=events.append)
    assert {e["event"] for e in events} == {"cached"}
    # a fresh run with the sweep gives the same table as one without
    fresh = cross_validate({"scancontext": models["scancontext"]}, [s.root for s in sequences], tmp_path / "cv2",
                           window=GAP, sweep=True)
    assert {n: fresh["results"]["scancontext"][n]["recall@1"] for n in names} == \
        {n: swept["results"]["scancontext"][n]["recall@1"] for n in names}


# --- command line -----------------------------------------------------------------------------


def test_cli_help_and_a_clear_error_for_an_unknown_setting(sequences, tmp_path):
    assert run_pr_model("--help").returncode == 0
    bad = run_pr_model("train", str(sequences[0].root), "--out", str(tmp_path / "run"), "--set", "epoch=3")
    assert bad.returncode == 1, bad.stderr
    assert "epoch: unknown setting" in bad.stderr and "did you mean 'epochs'" in bad.stderr
    assert "Traceback" not in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_torchrun_trains_on_two_cpu_ranks_splitting_the_tuples_and_writing_once(sequences, tmp_path):
    """``torchrun --nproc-per-node 2 -m pr_model.cli train`` on the CPU (gloo): the two ranks take
    half the batches each, the epoch's loss and tuple count are summed over both (so they cover
    what one process would train on), and rank 0 alone validates and writes the run folder."""
    from pr_model.checkpoint import load_checkpoint

    cfg = tiny_config(max_tuples_per_epoch=16, epochs=2)  # of 21 training tuples: 2 batches of 8 an epoch
    (tmp_path / "cfg.yaml").write_text(cfg.to_yaml())
    env = {**os.environ, "PYTHONPATH": str(ROOT), "COLUMNS": "200", "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "pr_model.cli",
         "train", str(sequences[0].root), "--out", str(tmp_path / "ddp"), "--config", str(tmp_path / "cfg.yaml")],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("trained spvsoap3d for 2 epochs") == 1  # rank 0 speaks, rank 1 does not
    history = json.loads((tmp_path / "ddp" / "history.json").read_text())
    assert [e["tuples"] for e in history["epochs"]] == [16, 16]  # one batch on each rank, as one process trains
    assert all(np.isfinite(e["loss"]) and "val" in e for e in history["epochs"])
    assert load_checkpoint(tmp_path / "ddp" / "last.pt")["epoch"] == 2
    # one set of files, no partial or per-rank leftovers
    assert sorted(p.name for p in (tmp_path / "ddp").iterdir()) == ["best.pt", "history.json", "last.pt",
                                                                     "train_config.yaml", "training.png"]


def test_sequence_names_tell_same_named_folders_apart(tmp_path):
    """The simulator writes every sequence to <out>/horto: reports and folds must not merge them."""
    from pr_model.train.data import sequence_names

    a, b, c = tmp_path / "orchard" / "horto", tmp_path / "tunnel" / "horto", tmp_path / "gh" / "extracted"
    assert sequence_names([a, b, c]) == ["orchard/horto", "tunnel/horto", "gh"]
    with pytest.raises(PRModelError, match="given twice"):
        sequence_names([a, a])


def test_a_diverging_run_stops_with_a_clear_error(sequences, tmp_path):
    from pr_model.train.trainer import train

    # AdamW moves every weight by about lr per step: at 1e30 the features overflow after a step.
    cfg = tiny_config(lr=1e30, max_tuples_per_epoch=24, val_fraction=0.0)
    with pytest.raises(PRModelError, match="diverged; lower lr"):
        train(cfg, [sequences[0].root], tmp_path / "run")
    assert not (tmp_path / "run" / "best.pt").exists()


def test_a_frozen_backbone_keeps_its_weights_and_statistics_while_the_head_learns(sequences, tmp_path):
    from pr_model.checkpoint import load_model
    from pr_model.train.trainer import train

    cfg = tiny_config(freeze_backbone=True, max_tuples_per_epoch=16, val_fraction=0.0, lr=1e-2)
    result = train(cfg, [sequences[0].root], tmp_path / "run")
    torch.manual_seed(cfg.seed)
    start = cfg.build_model().state_dict()
    after = load_model(result.last_checkpoint).state_dict()
    backbone = [k for k in start if k.startswith("backbone.")]
    assert any("running_mean" in k for k in backbone)
    assert all(torch.equal(start[k], after[k]) for k in backbone)
    assert not torch.equal(start["head.fc.weight"], after["head.fc.weight"])
    with pytest.raises(PRModelError, match="no backbone"):
        small = dict(image_size=64, column_channels=[8, 16, 16, 32, 32, 32, 32], d_model=32, heads=4,
                     feedforward_dim=64, local_dim=64, clusters=8)
        train(tiny_config(model="overlap_transformer", model_config=small, freeze_backbone=True),
              [sequences[0].root], tmp_path / "ot")


def test_installing_the_default_weights_ships_both_stages_history(sequences, tmp_path, load_script):
    """``scripts/default_model.py train --install``: the weights installed are stage 2's best
    checkpoint byte for byte, and the history beside them is stage 2's with stage 1's validation
    and loss by epoch, so no provenance file is written by hand."""
    from pr_model.train.trainer import train

    script = load_script("default_model")
    first = train(tiny_config(epochs=2, max_tuples_per_epoch=16, lr=1e-2), [sequences[0].root], tmp_path / "backbone")
    second = train(tiny_config(model_config={**TINY, "positional": True, "fc": False}, max_tuples_per_epoch=16,
                               init_backbone=str(first.checkpoint)), [sequences[0].root], tmp_path / "default")
    dest = tmp_path / "weights" / "spvsoap3d_default.pt"
    dest.parent.mkdir()
    history = script.install(first, second, dest)
    assert history == dest.parent / "spvsoap3d_default.history.json"
    assert dest.read_bytes() == second.checkpoint.read_bytes()
    shipped = json.loads(history.read_text())
    stage2_record = json.loads((tmp_path / "default" / "history.json").read_text())
    assert {k: v for k, v in shipped.items() if k != "stage_1"} == stage2_record  # the run's own record
    assert [e["loss"] for e in shipped["epochs"]] == [e["loss"] for e in second.history["epochs"]]
    assert shipped["config"]["init_backbone"] == str(first.checkpoint)
    stage1 = shipped["stage_1"]
    assert stage1["config"] == "pr_model/weights/spvsoap3d_backbone.train.yaml"
    assert stage1["loss_by_epoch"] == [e["loss"] for e in first.history["epochs"]] and len(stage1["loss_by_epoch"]) == 2
    assert stage1["validation_recall@1_by_epoch"] == [e["val"]["recall@1"] for e in first.history["epochs"]]
    assert stage1["best"]["recall@1"] == first.best_recall


def test_a_second_stage_starts_from_the_first_stages_backbone(sequences, tmp_path):
    """Stage 2 (another head: the row-frame features, no FC) takes stage 1's backbone, weights and
    BatchNorm statistics, as they were; a checkpoint without a backbone is refused by name."""
    from pr_model.checkpoint import load_model, save_checkpoint
    from pr_model.models import build_model
    from pr_model.train.trainer import init_backbone, train

    first = train(tiny_config(max_tuples_per_epoch=16, val_fraction=0.0, lr=1e-2), [sequences[0].root],
                  tmp_path / "stage1")
    stage1 = load_model(first.last_checkpoint).backbone.state_dict()
    second = tiny_config(model_config={**TINY, "positional": True, "fc": False}, freeze_backbone=True,
                         init_backbone=str(first.last_checkpoint), max_tuples_per_epoch=16, val_fraction=0.0)
    after = load_model(train(second, [sequences[0].root], tmp_path / "stage2").last_checkpoint).backbone.state_dict()
    assert any("running_mean" in k for k in stage1)
    assert all(torch.equal(stage1[k], after[k]) for k in stage1)
    torch.manual_seed(0)
    fresh = second.build_model().backbone.state_dict()
    assert not all(torch.equal(stage1[k], fresh[k]) for k in stage1)  # so the equality above is the init's doing

    small = dict(image_size=64, column_channels=[8, 16, 16, 32, 32, 32, 32], d_model=32, heads=4,
                 feedforward_dim=64, local_dim=64, clusters=8)
    save_checkpoint(tmp_path / "ot.pt", build_model("overlap_transformer", **small))
    with pytest.raises(PRModelError, match="ot.pt: init_backbone: the checkpoint's overlap_transformer model has no"):
        init_backbone(second.build_model(), tmp_path / "ot.pt")
