"""Training tuples obey the paper's three constraints; recall metrics on hand-built cases."""

from __future__ import annotations

import numpy as np

from pr_model.data.tuples import TupleParams, build_triplets, loop_ground_truth
from pr_model.eval.metrics import earlier_topk_euclidean, recall_at
from pr_model.train.config import TrainConfig


def two_pass_row():
    """A robot drives a 40 m row east (segment 0), turns in a headland (segment 1), drives back
    west along the same row, then drives a neighbouring row (segment 2) 3.5 m away."""
    x = np.arange(0, 40, 0.25)
    east = np.stack([x, np.zeros_like(x)], 1)
    turn = np.stack([40 + 2 * np.sin(np.linspace(0, np.pi, 30)), 1.75 - 1.75 * np.cos(np.linspace(0, np.pi, 30))], 1)
    west = np.stack([x[::-1], np.full_like(x, 0.2)], 1)
    other = np.stack([x, np.full_like(x, 3.5)], 1)
    pos = np.concatenate([east, turn, west, other])
    labels = np.concatenate([np.zeros(len(east)), np.ones(len(turn)), np.zeros(len(west)), np.full(len(other), 2)]).astype(int)
    return np.concatenate([pos, np.zeros((len(pos), 1))], 1), labels


def test_tuples_respect_radius_revisit_segment_and_spacing():
    pos, labels = two_pass_row()
    p = TupleParams(revisit_gap=50)
    t = build_triplets(pos, labels, p)
    assert len(t.anchors) > 20
    xy = pos[:, :2]
    for a, pp, nn in zip(t.anchors, t.positives, t.negatives):
        assert len(pp) and len(nn) == min(p.num_negatives, len(nn))
        assert np.all(np.linalg.norm(xy[pp] - xy[a], axis=1) <= p.pos_radius)
        assert np.all(pp <= a - p.revisit_gap)  # a different (earlier) pass
        assert np.all(labels[pp] == labels[a])  # same segment
        assert np.all(labels[nn] != labels[a]) and np.all(np.linalg.norm(xy[nn] - xy[a], axis=1) > p.neg_radius)
    # The neighbouring row is 3.5 m away: never a positive, even where it is closer than 10 m.
    assert not any(np.any(labels[pp] == 2) for pp in t.positives)
    gaps = np.linalg.norm(np.diff(xy[t.anchors], axis=0), axis=1)
    assert gaps.min() >= p.anchor_spacing


def test_neg_radius_zero_makes_the_neighbouring_row_a_negative():
    # The default model's stage 2 trains with neg_radius 0: the protocol counts a retrieval of the
    # next row as a miss, so its scans must be negatives too, however near.
    pos, labels = two_pass_row()
    xy = pos[:, :2]
    for radius in (10.0, 0.0):
        cfg = TrainConfig.parse({"model": "spvsoap3d", "neg_radius": radius, "revisit_gap": 50, "num_negatives": 200})
        t = build_triplets(pos, labels, cfg.tuple_params())
        row0 = [(a, nn) for a, nn in zip(t.anchors, t.negatives) if labels[a] == 0]
        assert row0  # else the checks below would hold vacuously
        near = [nn[(labels[nn] == 2) & (np.linalg.norm(xy[nn] - xy[a], axis=1) < 4.0)] for a, nn in row0]
        assert all(np.all(labels[nn] != labels[a]) for a, nn in row0)
        assert sum(map(len, near)) == 0 if radius else all(len(n) for n in near)


def test_loop_ground_truth_queries_are_the_second_pass():
    pos, labels = two_pass_row()
    gt = loop_ground_truth(pos, labels, loop_range=10.0, revisit_gap=50)
    second = np.flatnonzero(np.arange(len(pos)) >= 160 + 30)
    assert set(gt.anchors) <= set(second)
    assert all(np.all(labels[p] == labels[a]) for a, p in zip(gt.anchors, gt.positives))


def test_recall_on_a_hand_built_retrieval():
    # 6 scans; queries 4 and 5 (window 2 -> databases [0, 2) and [0, 3)).
    pos = np.array([[0, 0], [10, 0], [20, 0], [30, 0], [0.5, 0], [20.5, 0]], dtype=float)
    labels = np.array([0, 0, 0, 0, 0, 1])  # scan 5 is in another segment than its near twin 2
    desc = np.array([[0, 1], [1, 0], [0.9, 0.1], [0, 0], [0.1, 0.9], [0.9, 0.12]], dtype=float)
    topk = earlier_topk_euclidean(desc, k=3, window=2)
    assert list(topk[4][:2]) == [0, 1] and topk[4][2] == -1  # database of 4 is scans 0 and 1
    r = recall_at(topk, [4, 5], pos, labels, r_th=2.0, ks=[1, 2], window=2)
    # Query 4 retrieves scan 0 (true); query 5 retrieves 2 first: near, but another segment.
    assert r["1"] == 0.5 and r["2"] == 0.5 and r["1%"] == 0.5


def test_the_top_k_is_the_exact_ranking_with_ties_to_the_earlier_scan():
    """Descriptors that sit close together (an untrained network's) and exact repeats: the top k
    is the order of the exact distances, equal ones by scan index, as the models' ``rank`` gives."""
    rng = np.random.default_rng(3)
    base = rng.normal(size=256).astype(np.float32) * 30.0
    desc = base + rng.normal(size=(300, 256)).astype(np.float32) * 1e-3  # large norm, tiny differences
    desc[::7] = desc[0]  # exact ties
    k, window = 5, 10
    topk = earlier_topk_euclidean(desc, k=k, window=window, chunk=64)
    exact = desc.astype(np.float64)
    for q in range(window + 1, len(desc)):
        d = np.linalg.norm(exact[: q - window] - exact[q], axis=1)
        np.testing.assert_array_equal(topk[q][: min(k, q - window)], np.argsort(d, kind="stable")[:k])


def test_recall_of_random_descriptors_is_near_chance_and_perfect_descriptors_hit():
    pos, labels = two_pass_row()
    gt = loop_ground_truth(pos, labels, loop_range=3.0, revisit_gap=50)
    perfect = np.concatenate([pos[:, :2], labels[:, None] * 100.0], 1)
    topk = earlier_topk_euclidean(perfect, k=5, window=50)
    assert recall_at(topk, gt.anchors, pos, labels, 3.0, [1], 50)["1"] == 1.0
    noise = np.random.default_rng(0).normal(size=(len(pos), 8))
    topk = earlier_topk_euclidean(noise, k=5, window=50)
    assert recall_at(topk, gt.anchors, pos, labels, 3.0, [1], 50)["1"] < 0.3
