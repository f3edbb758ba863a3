"""Training tuples and loop ground truth with the paper's three constraints (Sec. III-C).

A positive of anchor i is a scan j that is (1) within ``pos_radius`` (r_th = 2 m) of it, (2)
from a different revisit, and (3) in the same segment. Distances are 2-D (x, y), as in the
evaluation. "Different revisit" follows the reference: j is at least ``revisit_gap`` scans
(default 100) *earlier* than i, so the immediately preceding scans of the same pass never count.
Anchors are kept only if at least ``anchor_spacing`` (0.5 m) from the previously kept anchor.
Negatives are scans in another segment AND farther than ``neg_radius`` (10 m) from the anchor;
``num_negatives`` (20) of them are chosen spread evenly by distance rank from the nearest to the
farthest (hard and easy ones, as the reference spreads them), which is deterministic.
Scans outside every segment (label -1) are never anchors, positives or negatives.

Across recordings (:func:`build_cross_triplets`, not in the paper): where two sequences record
one site in one frame with one segment numbering, an anchor of one takes its positives from the
other, so that training pairs two days or two seasons of the same place.

Loop ground truth for evaluation (``loop_ground_truth``): a query is a scan that has a
same-segment scan within ``loop_range`` (10 m) among the scans more than ``revisit_gap``
earlier; its positives are all of those.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pr_model.horto import LoopGroundTruth, Triplets


@dataclass(frozen=True)
class TupleParams:
    pos_radius: float = 2.0
    neg_radius: float = 10.0
    anchor_spacing: float = 0.5
    revisit_gap: int = 100
    num_negatives: int = 20

    def file_name(self) -> str:
        """The dataset's file name for these parameters, e.g. ground_truth_ar0.5m_nr10m_pr2m.pkl."""
        from pr_model.horto import triplet_name

        return triplet_name(self.anchor_spacing, self.neg_radius, self.pos_radius)


def _xy(positions: np.ndarray) -> np.ndarray:
    return np.asarray(positions, dtype=np.float64)[:, :2]


def earlier_neighbours(positions: np.ndarray, labels: np.ndarray, radius: float, gap: int) -> list[np.ndarray]:
    """For each scan i: scans j <= i - gap in the same segment (label >= 0) within ``radius`` (2-D)."""
    xy = _xy(positions)
    labels = np.asarray(labels)
    out: list[np.ndarray] = []
    for i in range(len(xy)):
        end = i - gap + 1
        if end <= 0 or labels[i] < 0:
            out.append(np.zeros(0, dtype=np.int64))
            continue
        d = np.linalg.norm(xy[:end] - xy[i], axis=1)
        out.append(np.flatnonzero((d <= radius) & (labels[:end] == labels[i])))
    return out


def build_triplets(positions: np.ndarray, labels: np.ndarray, params: TupleParams = TupleParams()) -> Triplets:
    """Tuples (anchor, positives sorted nearest first, negatives) for one sequence."""
    candidates = earlier_neighbours(positions, labels, params.pos_radius, params.revisit_gap)
    return _assemble(_xy(positions), np.asarray(labels), candidates, _xy(positions), params)


def build_cross_triplets(positions: np.ndarray, labels: np.ndarray, other_positions: np.ndarray,
                         other_labels: np.ndarray, params: TupleParams = TupleParams()) -> Triplets:
    """Tuples of one sequence whose positives come from ``other``, another recording of the same
    site in the same frame and with the same segment ids (another day, another season).

    Anchor i of this sequence, spaced as in :func:`build_triplets`; its positives are the scans
    of ``other`` within ``pos_radius`` (2-D) in its segment, nearest first (indices into
    ``other``; no revisit gap: the other recording is the revisit); its negatives come from this
    sequence, as in :func:`build_triplets`."""
    xy, lab = _xy(positions), np.asarray(labels)
    oxy, olab = _xy(other_positions), np.asarray(other_labels)
    candidates = []
    for i in range(len(xy)):
        if lab[i] < 0:
            candidates.append(np.zeros(0, dtype=np.int64))
            continue
        d = np.linalg.norm(oxy - xy[i], axis=1)
        candidates.append(np.flatnonzero((d <= params.pos_radius) & (olab == lab[i])))
    return _assemble(xy, lab, candidates, oxy, params)


def _assemble(xy: np.ndarray, labels: np.ndarray, candidates: list[np.ndarray], positive_xy: np.ndarray,
              params: TupleParams) -> Triplets:
    """Spaced anchors with positive ``candidates`` (indices into ``positive_xy``) and negatives."""
    anchors, positives, negatives = [], [], []
    last = None
    for i, pos in enumerate(candidates):
        if len(pos) == 0:
            continue
        if last is not None and np.linalg.norm(xy[i] - xy[last]) < params.anchor_spacing:
            continue
        d = np.linalg.norm(xy - xy[i], axis=1)
        pool = np.flatnonzero((labels >= 0) & (labels != labels[i]) & (d > params.neg_radius))
        if len(pool) == 0:
            continue
        pool = pool[np.argsort(d[pool], kind="stable")]
        pick = np.unique(np.linspace(0, len(pool) - 1, min(params.num_negatives, len(pool))).round().astype(int))
        anchors.append(i)
        positives.append(pos[np.argsort(np.linalg.norm(positive_xy[pos] - xy[i], axis=1), kind="stable")])
        negatives.append(pool[pick])
        last = i
    return Triplets(np.asarray(anchors, dtype=np.int64), positives, negatives)


def loop_ground_truth(positions: np.ndarray, labels: np.ndarray, loop_range: float = 10.0, revisit_gap: int = 100) -> LoopGroundTruth:
    """Queries with a true earlier same-segment revisit within ``loop_range``, and those revisits."""
    near = earlier_neighbours(positions, labels, loop_range, revisit_gap + 1)  # j < q - revisit_gap
    anchors = [i for i, p in enumerate(near) if len(p)]
    return LoopGroundTruth(np.asarray(anchors, dtype=np.int64), [near[i] for i in anchors])
