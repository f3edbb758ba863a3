"""Training data from HORTO-3DLM-layout sequence folders: tuples, the validation split, batches.

Tuples. Each sequence uses its shipped ``triplet/<name>.pkl`` when ``name`` is the file name of
the requested parameters (``TupleParams.file_name()``, e.g. ``ground_truth_ar0.5m_nr10m_pr2m.pkl``;
the name carries the anchor spacing and the two radii, not the revisit gap or the number of
negatives), else tuples are built from ``positions.txt`` and ``point_row_labels.pkl`` with
:func:`pr_model.data.tuples.build_triplets` (the paper's three constraints). Segment labels are
required: without them no negative (another segment) can be told apart. In lazy mode a tuple's
``num_negatives`` negatives are drawn from its list each epoch (all of them, shuffled, for
built tuples; repeated when a shipped list is shorter).

Validation split (no test sequence is ever used). In each training sequence a fraction
``val_fraction`` of its segments is held out: ``round(fraction * S)`` of its S segments, at least
one when S >= 3, and never more than S - 2 (training needs two segments left, because a
negative lies in another segment); none when the fraction is 0. Held-out segments are drawn
with the run's seed, preferring segments that hold validation queries. Then:

- a tuple whose anchor OR positive lies in a held-out segment is not trained on, and negatives
  in held-out segments are dropped from the tuples that remain (a tuple left without negatives
  is dropped), so no held-out cloud is ever seen in training;
- validation queries are the loop-ground-truth queries (a same-segment scan within ``val_r_th``
  among the scans more than ``revisit_gap`` earlier) that lie in held-out segments; the database
  of query q is every scan of that sequence with index < q - revisit_gap, as in
  :mod:`pr_model.eval.metrics` (it holds training-segment scans too: the query must not retrieve
  them, and in deployment it would not be able to avoid them either).

Sites (``sites``: groups of sequences recording one site in one frame with one segment
numbering, e.g. the same rows in June and in November). Within a site each sequence also gets
tuples whose positive comes from another of its recordings
(:func:`pr_model.data.tuples.build_cross_triplets`), the held-out segments are drawn once for the
whole site (so no held-out place is seen in training through another recording), and validation
adds, for each ordered pair of its recordings, the held-out scans of one looked up among the
scans of the other (:func:`pr_model.eval.across.evaluate_across`).

Batches. :class:`TupleDataset` returns the preprocessed clouds of one tuple (anchor, positive,
and in lazy mode ``num_negatives`` negatives) after augmentation (rotation about z by a random
multiple of 90 degrees, drawn independently per cloud), with the segment label and 2-D position
of each cloud. :class:`TupleCollate` stacks all clouds of a batch into ONE model batch, ordered
anchors (B), positives (B), negatives (B x K, tuple by tuple), so the network runs once per step.
:class:`TupleBatchSampler` draws every batch from one frame (a sequence, or a site), because
positions and segment ids are only comparable within it: the in-batch negatives of
``batch_hard`` mode are the other clouds of the batch in another segment AND farther than
``neg_radius`` (:func:`negative_mask`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from pr_model.data.tuples import TupleParams, build_cross_triplets, build_triplets, loop_ground_truth
from pr_model.errors import DatasetError, PRModelError
from pr_model.horto import HortoSequence, Triplets, read_sequence, read_triplets


def sequence_name(path: str | Path) -> str:
    """The sequence's name: its folder, or the folder above ``extracted/``."""
    path = Path(path).resolve()
    return path.parent.name if path.name == "extracted" else path.name


def sequence_names(paths: Sequence[str | Path]) -> list[str]:
    """One distinct name per sequence, for tables and reports: :func:`sequence_name`, prefixed
    with the folders above it where two would be equal (``a/horto`` and ``b/horto`` become
    ``a/horto`` and ``b/horto``, not ``horto`` twice)."""
    folders = [Path(p).resolve() for p in paths]
    folders = [p.parent if p.name == "extracted" else p for p in folders]
    names = [p.name for p in folders]
    depth = 1
    while len(set(names)) < len(names) and depth < 16:
        counts = {n: names.count(n) for n in names}
        names = ["/".join(p.parts[-(depth + 1):]) if counts[n] > 1 else n for p, n in zip(folders, names)]
        depth += 1
    if len(set(names)) < len(names):
        raise PRModelError(f"the same sequence is given twice: {', '.join(map(str, paths))}")
    return names


@dataclass(frozen=True)
class TrainTuple:
    """One training tuple, as scan indices into sequence ``seq`` of :class:`TrainingData`."""

    seq: int
    anchor: int
    positive: int
    """The closest positive (2-D) outside the held-out segments, a scan of ``positive_seq``."""
    negatives: np.ndarray
    positive_seq: int | None = None
    """The sequence the positive comes from: None for ``seq`` itself, else another recording of
    its site."""


@dataclass
class TrainingSequence:
    """A training sequence after the split."""

    name: str
    seq: HortoSequence
    labels: np.ndarray
    triplets: Triplets
    tuple_source: str
    val_segments: np.ndarray
    val_queries: np.ndarray
    tuples: list[TrainTuple] = field(default_factory=list)
    frame: int = 0
    """Sequences with the same frame share positions and segment ids: its own index, or the
    first index of its site."""
    site: list[str] = field(default_factory=list)
    """The names of the other recordings of its site (none outside a site)."""

    def summary(self) -> dict[str, Any]:
        segments = np.unique(self.labels[self.labels >= 0])
        cross = sum(t.positive_seq is not None for t in self.tuples)
        return {
            "name": self.name, "path": str(self.seq.root), "scans": len(self.seq), "segments": segments.tolist(),
            "val_segments": self.val_segments.tolist(), "tuples_total": int(len(self.triplets.anchors)),
            "tuples_train": len(self.tuples), "val_queries": int(len(self.val_queries)), "tuple_source": self.tuple_source,
            "site": self.site, "tuples_across": cross,
        }


@dataclass
class TrainingData:
    sequences: list[TrainingSequence]

    @property
    def tuples(self) -> list[TrainTuple]:
        return [t for s in self.sequences for t in s.tuples]

    @property
    def tuple_frames(self) -> list[int]:
        """The frame of each of :attr:`tuples`: batches are drawn from one frame."""
        return [s.frame for s in self.sequences for _ in s.tuples]

    def site_names(self) -> list[list[str]]:
        """The sites as lists of sequence names, in the order of the sequences."""
        frames = sorted({s.frame for s in self.sequences if s.site})
        return [[s.name for s in self.sequences if s.frame == f] for f in frames]

    def site_pairs(self) -> list[tuple[TrainingSequence, TrainingSequence]]:
        """Every ordered pair of two recordings of one site."""
        return [(a, b) for a in self.sequences for b in self.sequences if a is not b and a.frame == b.frame]

    def summary(self) -> list[dict[str, Any]]:
        return [s.summary() for s in self.sequences]


# --- loading and the split ------------------------------------------------------------------


def sequence_labels(seq: HortoSequence) -> np.ndarray:
    if seq.labels is None:
        raise DatasetError(
            f"{seq.root}: no point_row_labels.pkl; training needs segment labels (negatives lie in another segment)"
        )
    return seq.labels


def sequence_tuples(seq: HortoSequence, params: TupleParams) -> tuple[Triplets, str]:
    """The shipped tuples when their file matches ``params``, else built ones; and where from."""
    name = params.file_name()
    if name in seq.triplet_files():
        return read_triplets(seq, name), f"triplet/{name}"
    return build_triplets(seq.positions, sequence_labels(seq), params), "built"


def validation_segment_count(num_segments: int, fraction: float) -> int:
    """How many of ``num_segments`` segments are held out (see the module docstring)."""
    if fraction <= 0 or num_segments < 3:
        return 0
    return int(min(max(1, round(fraction * num_segments)), num_segments - 2))


def choose_validation_segments(labels: np.ndarray, query_labels: np.ndarray, fraction: float,
                               rng: np.random.Generator) -> np.ndarray:
    """Sorted held-out segment ids; segments holding validation queries are preferred."""
    segments = np.unique(labels[labels >= 0])
    count = validation_segment_count(len(segments), fraction)
    if count == 0:
        return np.zeros(0, np.int64)
    with_queries = np.intersect1d(segments, query_labels)
    without = np.setdiff1d(segments, with_queries)
    order = np.concatenate([rng.permutation(with_queries), rng.permutation(without)])
    return np.sort(order[:count]).astype(np.int64)


def split_tuples(index: int, triplets: Triplets, positions: np.ndarray, labels: np.ndarray,
                 val_segments: np.ndarray, neg_radius: float | None = None, *,
                 positives_from: tuple[int, np.ndarray, np.ndarray] | None = None) -> list[TrainTuple]:
    """Training tuples with no cloud in ``val_segments`` (see the module docstring).

    Positives outside the anchor's segment, and negatives inside it or within ``neg_radius``
    (2-D), are dropped too: a no-op for built tuples, a guard for shipped files.
    ``positives_from``: (index, positions, labels) of the sequence the positives index into,
    when it is another recording of the site."""
    xy = np.asarray(positions, dtype=np.float64)[:, :2]
    usable = (labels >= 0) & ~np.isin(labels, val_segments)
    pos_seq, pos_xy, pos_labels, pos_usable = None, xy, labels, usable
    if positives_from is not None:
        pos_seq, pos_positions, pos_labels = positives_from
        pos_xy = np.asarray(pos_positions, dtype=np.float64)[:, :2]
        pos_usable = (pos_labels >= 0) & ~np.isin(pos_labels, val_segments)
    out = []
    for a, pos, neg in zip(triplets.anchors, triplets.positives, triplets.negatives):
        if not usable[a]:
            continue
        pos = pos[pos_usable[pos] & (pos_labels[pos] == labels[a])]
        keep = usable[neg] & (labels[neg] != labels[a])
        if neg_radius is not None:
            keep &= np.linalg.norm(xy[neg] - xy[a], axis=1) > neg_radius
        neg = neg[keep]
        if len(pos) == 0 or len(neg) == 0:
            continue
        closest = pos[np.argmin(np.linalg.norm(pos_xy[pos] - xy[a], axis=1))]
        out.append(TrainTuple(index, int(a), int(closest), np.asarray(neg, np.int64), pos_seq))
    return out


def _site_frames(count: int, sites: Sequence[Sequence[int]]) -> list[int]:
    """The frame of each of ``count`` sequences given ``sites`` (groups of their indices)."""
    frames = list(range(count))
    seen: set[int] = set()
    for site in sites:
        members = sorted({int(i) for i in site})
        if len(members) < 2:
            raise PRModelError(f"a site needs at least two different sequences, got {members}")
        for i in members:
            if not 0 <= i < count:
                raise PRModelError(f"site {members}: no training sequence {i} (there are {count})")
            if i in seen:
                raise PRModelError(f"sequence {i} is in two sites: a sequence has one frame")
            seen.add(i)
            frames[i] = min(members)
    return frames


def load_training_data(data_dirs: Sequence[str | Path], params: TupleParams, *, val_fraction: float = 0.2,
                       val_r_th: float = 10.0, seed: int = 0, sites: Sequence[Sequence[int]] = ()) -> TrainingData:
    """Open each sequence, get its tuples and split its segments into training and validation.

    ``sites``: groups of indices into ``data_dirs`` that record one site (see the module
    docstring); each sequence is in one site at most."""
    names = sequence_names(data_dirs)
    frames = _site_frames(len(data_dirs), sites)
    seqs = [read_sequence(path) for path in data_dirs]
    labels = [sequence_labels(seq) for seq in seqs]
    queries = [loop_ground_truth(seq.positions, lab, val_r_th, params.revisit_gap).anchors
               for seq, lab in zip(seqs, labels)]
    # The split of a sequence depends on the seed and its position in the list only; a site's on
    # the seed and the position of its first sequence.
    val_segments = {}
    for frame in sorted(set(frames)):
        members = [i for i, f in enumerate(frames) if f == frame]
        rng = np.random.default_rng([seed, frame])
        all_labels = np.concatenate([labels[i] for i in members])
        query_labels = np.concatenate([labels[i][queries[i]] for i in members])
        val_segments[frame] = choose_validation_segments(all_labels, query_labels, val_fraction, rng)
    sequences = []
    for index, (seq, name) in enumerate(zip(seqs, names)):
        held = val_segments[frames[index]]
        triplets, source = sequence_tuples(seq, params)
        val_queries = queries[index][np.isin(labels[index][queries[index]], held)]
        ts = TrainingSequence(name, seq, labels[index], triplets, source, held, val_queries, frame=frames[index])
        ts.tuples = split_tuples(index, triplets, seq.positions, labels[index], held, params.neg_radius)
        for other in (i for i, f in enumerate(frames) if f == frames[index] and i != index):
            ts.site.append(names[other])
            cross = build_cross_triplets(seq.positions, labels[index], seqs[other].positions, labels[other], params)
            found = split_tuples(index, cross, seq.positions, labels[index], held, params.neg_radius,
                                 positives_from=(other, seqs[other].positions, labels[other]))
            if not found:
                raise DatasetError(f"{seq.root} and {seqs[other].root} are given as one site, but no scan of the first "
                                   f"has a scan of the second within pos_radius = {params.pos_radius:g} m in its "
                                   "segment (outside the held-out segments): do the two share one frame and one "
                                   "segment numbering?")
            ts.tuples += found
        sequences.append(ts)
    return TrainingData(sequences)


# --- dataset, sampler, collate ----------------------------------------------------------------


def rotate_z90(points: np.ndarray, quarter_turns: int) -> np.ndarray:
    """The cloud turned about z by ``quarter_turns`` x 90 degrees (exact: a swap of x and y)."""
    k = int(quarter_turns) % 4
    if k == 0:
        return points
    out = points.copy()
    x, y = points[:, 0], points[:, 1]
    out[:, 0], out[:, 1] = {1: (-y, x), 2: (-x, -y), 3: (y, -x)}[k]
    return out


class TupleDataset(Dataset):
    """Item i = the preprocessed clouds of tuple i and their metadata.

    Randomness (negative draw, rotation, the model's point sampling) comes from a generator
    seeded by (seed, epoch, i), so an epoch is the same with any number of workers and after a
    resume. Call :meth:`set_epoch` before each epoch.
    """

    def __init__(self, data: TrainingData, model, *, lazy: bool, num_negatives: int, augment_rotation: bool,
                 seed: int = 0) -> None:
        self.data, self.model = data, model
        self.tuples = data.tuples
        self.lazy, self.num_negatives = lazy, num_negatives
        self.augment_rotation, self.seed = augment_rotation, seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.tuples)

    def negatives_of(self, t: TrainTuple, rng: np.random.Generator) -> np.ndarray:
        """``num_negatives`` of the tuple's negatives: a random subset, repeated when it has fewer
        (the hardest of them counts, so a repeat changes nothing)."""
        k, pool = self.num_negatives, t.negatives
        return rng.choice(pool, k, replace=len(pool) < k)

    def __getitem__(self, i: int) -> dict[str, Any]:
        t = self.tuples[i]
        rng = np.random.default_rng([self.seed, self.epoch, i])
        s = self.data.sequences[t.seq]
        p = s if t.positive_seq is None else self.data.sequences[t.positive_seq]
        scans = [(s, t.anchor), (p, t.positive)]
        if self.lazy:
            scans += [(s, int(j)) for j in self.negatives_of(t, rng)]
        items = []
        for src, j in scans:
            points = src.seq.read_scan(j)
            if self.augment_rotation:
                points = rotate_z90(points, rng.integers(4))
            items.append(self.model.preprocess(points, train=True, rng=rng))
        labels = np.array([src.labels[j] for src, j in scans], np.int64)
        xy = np.array([src.seq.positions[j, :2] for src, j in scans], np.float64)
        return {"items": items, "frame": s.frame, "labels": labels, "xy": xy}


class TupleBatchSampler(Sampler[list[int]]):
    """Batches of ``batch_size`` tuple indices, each from ONE frame (``tuple_frames``: a sequence,
    or a site), in a random order per epoch.

    ``max_tuples`` caps the tuples drawn per epoch (a random subset). Under torchrun each rank
    takes every ``world_size``-th batch; the list is padded by repetition to a multiple of
    ``world_size`` so that every rank takes the same number of steps (DDP needs that).
    """

    def __init__(self, tuple_frames: Sequence[int], batch_size: int, *, seed: int = 0, max_tuples: int | None = None,
                 rank: int = 0, world_size: int = 1) -> None:
        self.tuple_frames = np.asarray(tuple_frames, np.int64)
        self.batch_size, self.seed, self.max_tuples = batch_size, seed, max_tuples
        self.rank, self.world_size = rank, world_size
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def plan(self, epoch: int) -> list[list[int]]:
        rng = np.random.default_rng([self.seed, epoch, 7])
        chosen = rng.permutation(len(self.tuple_frames))
        if self.max_tuples is not None:
            chosen = chosen[: self.max_tuples]
        batches = []
        for f in np.unique(self.tuple_frames[chosen]):
            mine = chosen[self.tuple_frames[chosen] == f]
            batches += [mine[i : i + self.batch_size].tolist() for i in range(0, len(mine), self.batch_size)]
        batches = [batches[i] for i in rng.permutation(len(batches))]
        if self.world_size > 1 and batches:
            total = math.ceil(len(batches) / self.world_size) * self.world_size
            batches = (batches * math.ceil(total / len(batches)))[:total]
            batches = batches[self.rank :: self.world_size]
        return batches

    def __iter__(self) -> Iterator[list[int]]:
        return iter(self.plan(self.epoch))

    def __len__(self) -> int:
        return len(self.plan(self.epoch))


class TupleCollate:
    """Items -> one model batch: ``{"clouds", "size" (B), "negatives" (K), "frame", "labels", "xy"}``.

    ``clouds`` are ordered anchors, positives, then the K negatives of each tuple in turn;
    ``frame``, ``labels`` and ``xy`` (m, 2-D) are per cloud in the same order.
    """

    def __init__(self, model) -> None:
        self.model = model

    def __call__(self, items: list[dict[str, Any]]) -> dict[str, Any]:
        b = len(items)
        k = len(items[0]["items"]) - 2
        order = [(i, 0) for i in range(b)] + [(i, 1) for i in range(b)] + [(i, 2 + j) for i in range(b) for j in range(k)]
        return {
            "clouds": self.model.collate([items[i]["items"][c] for i, c in order]),
            "size": b,
            "negatives": k,
            "frame": torch.tensor([items[i]["frame"] for i, _ in order], dtype=torch.long),
            "labels": torch.tensor(np.array([items[i]["labels"][c] for i, c in order]), dtype=torch.long),
            "xy": torch.tensor(np.array([items[i]["xy"][c] for i, c in order]), dtype=torch.float64),
        }


def negative_mask(batch: dict[str, Any], neg_radius: float) -> torch.Tensor:
    """(B, 2B) True where cloud j of [anchors; positives] is a valid negative of anchor i: same
    frame, both in a segment, different segments and farther than ``neg_radius`` (2-D)."""
    b = batch["size"]
    frame, labels, xy = batch["frame"][: 2 * b], batch["labels"][: 2 * b], batch["xy"][: 2 * b]
    far = torch.cdist(xy[:b], xy) > neg_radius
    other = labels[:b, None] != labels[None, :]
    same_frame = frame[:b, None] == frame[None, :]
    return far & other & same_frame & (labels[None, :] >= 0) & (labels[:b, None] >= 0)


__all__ = [
    "TrainTuple", "TrainingData", "TrainingSequence", "TupleBatchSampler", "TupleCollate", "TupleDataset",
    "choose_validation_segments", "load_training_data", "negative_mask", "rotate_z90", "sequence_name",
    "sequence_names",
    "sequence_tuples", "split_tuples", "validation_segment_count",
]
