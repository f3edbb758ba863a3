"""The paper's evaluation protocol: recall@1 and recall@1% per sequence (Table III). The range
sweep of Fig. 5 is in :mod:`pr_model.eval.range_sweep`, leave-one-out cross-validation in
:mod:`pr_model.eval.cross_validation`.

Queries, database and hits are those of :mod:`pr_model.eval.metrics`: the queries of a sequence
at threshold r_th are its scans with a same-segment scan within r_th (2-D) among the scans more
than ``window`` (100) earlier (:func:`pr_model.data.tuples.loop_ground_truth`), computed from
``positions.txt`` and ``point_row_labels.pkl`` (not read from ``eval/``, so that every r_th
of the sweep uses one definition). A sequence without labels is taken as one segment, and one
without queries cannot be evaluated (:func:`protocol_queries`).
Models with the default Euclidean ``distance`` are ranked by
:func:`~pr_model.eval.metrics.earlier_topk_euclidean`; others (Scan Context's yaw-shift
distance) through their own ``rank`` (:func:`~pr_model.eval.metrics.earlier_topk`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pr_model.atomic import atomic_write_text
from pr_model.data.tuples import loop_ground_truth
from pr_model.errors import DatasetError, PRModelError
from pr_model.eval.metrics import earlier_topk, earlier_topk_euclidean, one_percent_k, recall_at, true_revisit
from pr_model.horto import HortoSequence, read_sequence

ProgressFn = Callable[[int, int], None]
"""progress(done, total) while describing a sequence."""


def _as_sequence(seq: HortoSequence | str | Path) -> HortoSequence:
    return seq if isinstance(seq, HortoSequence) else read_sequence(seq)


def sequence_labels(seq: HortoSequence) -> np.ndarray:
    """Segment labels, or one segment (0) for every scan when the sequence has none."""
    return seq.labels if seq.labels is not None else np.zeros(len(seq), np.int64)


def uses_euclidean(model) -> bool:
    """True when the model keeps the default Euclidean descriptor distance and ranking."""
    from pr_model.models.base import PlaceRecognitionModel

    cls = type(model)
    return cls.distance is PlaceRecognitionModel.distance and cls.rank is PlaceRecognitionModel.rank


def check_protocol(r_th: float, window: int) -> None:
    """A ValueError unless ``r_th`` is a finite distance > 0 m and ``window`` a count of scans >= 0."""
    if not (math.isfinite(r_th) and r_th > 0):
        raise ValueError(f"r_th must be a finite distance > 0 m, got {r_th}")
    if window < 0:
        raise ValueError(f"window must be >= 0 scans, got {window}")


def protocol_queries(seq: HortoSequence, r_th: float, window: int) -> np.ndarray:
    """The query scans of ``seq``: those with a true revisit among the scans more than ``window``
    earlier. None (no scans, or no revisit) is a :class:`DatasetError` naming the sequence's
    folder, since recall over no query is undefined."""
    return _ground_truth(seq, r_th, window).anchors


def _ground_truth(seq: HortoSequence, r_th: float, window: int):
    check_protocol(r_th, window)
    gt = loop_ground_truth(seq.positions, sequence_labels(seq), r_th, window)
    if len(gt.anchors) == 0:
        why = "it has no scans" if len(seq) == 0 else (
            f"none of its {len(seq)} scans has a scan of its segment within r_th = {r_th:g} m among the scans more "
            f"than window = {window} earlier")
        raise DatasetError(f"{seq.root}: no queries to evaluate: {why}")
    return gt


def window_reach(positions: np.ndarray, labels: np.ndarray, window: int) -> float:
    """m; how far back (2-D) the recent-frame window reaches: the median distance between a scan
    and the latest scan of its database (``window`` + 1 scans earlier), over the scans that share
    a segment with it. Past this r_th a scan's own pass counts as a true revisit of it, so the
    query set takes in scans that were never revisited. NaN where no such pair exists."""
    xy = np.asarray(positions, dtype=np.float64)[:, :2]
    labels = np.asarray(labels)
    q = np.arange(window + 1, len(xy))
    last = q - window - 1
    same = (labels[q] == labels[last]) & (labels[q] >= 0)
    d = np.linalg.norm(xy[q] - xy[last], axis=1)[same]
    return float(np.median(d)) if len(d) else float("nan")


def segment_visits(labels: np.ndarray) -> np.ndarray:
    """(N,) visit number of each scan: it grows by one wherever the segment label changes, so the
    scans of one pass through a segment share one number and a later revisit has another."""
    labels = np.asarray(labels)
    return np.r_[0, np.cumsum(labels[1:] != labels[:-1])].astype(np.int64) if len(labels) else np.zeros(0, np.int64)


def own_pass_queries(anchors: np.ndarray, revisits: Sequence[np.ndarray], labels: np.ndarray) -> np.ndarray:
    """Of the queries ``anchors`` (with their true ``revisits``, :func:`loop_ground_truth`), those
    whose every true revisit lies on their own pass through the segment, just outside the recent
    window: where the window reaches back less than r_th (:func:`window_reach`), scans that were
    never revisited become queries. The paper's protocol counts them; :func:`evaluate_sequence`
    says how many there are."""
    visit = segment_visits(labels)
    own = [q for q, pos in zip(anchors, revisits) if np.all(visit[pos] == visit[q])]
    return np.asarray(own, dtype=np.int64)


# --- descriptors ------------------------------------------------------------------------------


def describe_sequence(model, seq: HortoSequence | str | Path, batch_size: int = 16,
                      progress: bool | ProgressFn | None = None, *, indices: Sequence[int] | None = None) -> np.ndarray:
    """(N, d) float32 descriptors of every scan (or of ``indices``, in that order), in eval mode.

    A scan without a finite point is a :class:`DatasetError`, a descriptor that is not finite
    (NaN weights, say) a :class:`PRModelError`; both name the scan's file.
    ``progress``: True for a rich progress bar, or a callable(done, total)."""
    seq = _as_sequence(seq)
    idx = np.arange(len(seq)) if indices is None else np.asarray(indices, np.int64)
    out = []
    bar = _Bar(progress, f"describing {seq.root.name}", len(idx))
    with bar:
        for start in range(0, len(idx), batch_size):
            chunk = idx[start : start + batch_size]
            clouds = [_cloud(seq, int(i)) for i in chunk]
            try:
                desc = model.describe_batch(clouds, batch_size=len(chunk))
            except ValueError:
                for i, cloud in zip(chunk, clouds):  # which scan: describe them one by one
                    try:
                        model.describe_batch([cloud])
                    except ValueError as e:
                        raise DatasetError(f"{seq.scan_paths[i]}: {e}") from None
                raise
            bad = ~np.isfinite(desc).all(axis=1)
            if bad.any():
                raise PRModelError(f"{seq.scan_paths[chunk[np.argmax(bad)]]}: {model.name} gives a descriptor that "
                                   "is not finite (NaN or infinite weights?)")
            out.append(desc)
            bar.advance(len(chunk))
    if not out:
        return np.zeros((0, model.descriptor_dim), np.float32)
    return np.concatenate(out).astype(np.float32, copy=False)


def _cloud(seq: HortoSequence, index: int) -> np.ndarray:
    """Scan ``index`` as a cloud; a scan without a finite point is an error naming its file."""
    from pr_model.models.base import as_cloud

    try:
        return as_cloud(seq.read_scan(index))
    except ValueError as e:
        raise DatasetError(f"{seq.scan_paths[index]}: {e}") from None


class _Bar:
    """A rich progress bar, a callback, or nothing."""

    def __init__(self, progress: bool | ProgressFn | None, label: str, total: int) -> None:
        self.fn = progress if callable(progress) else None
        self.rich = None
        if progress is True:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            console = Console(stderr=True)
            if console.is_terminal:  # a live bar only where someone watches it
                self.rich = Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                                     transient=True, console=console)
        self.total, self.done = total, 0

    def __enter__(self) -> _Bar:
        if self.rich is not None:
            self.rich.start()
            self.task = self.rich.add_task("", total=self.total)
        return self

    def advance(self, n: int) -> None:
        self.done += n
        if self.rich is not None:
            self.rich.update(self.task, completed=self.done)
        if self.fn is not None:
            self.fn(self.done, self.total)

    def __exit__(self, *exc: Any) -> None:
        if self.rich is not None:
            self.rich.stop()


# --- one sequence -----------------------------------------------------------------------------


def _topk(model, desc: np.ndarray, rows: np.ndarray, n: int, k: int, window: int, queries: np.ndarray) -> np.ndarray:
    """(n, k) top-k database scans (original indices) for ``queries``; ``desc[r]`` is the
    descriptor of scan ``rows[r]``, and only described scans can be retrieved."""
    if uses_euclidean(model) and np.array_equal(rows, np.arange(len(rows))):
        # Scans 0 .. m-1 described: the database of every query is inside them.
        out = np.full((n, k), -1, np.int64)
        out[: len(rows)] = earlier_topk_euclidean(desc, k, window)
        return out
    row_of = np.full(n, -1, np.int64)
    row_of[rows] = np.arange(len(rows))

    def rank(q: int, end: int, kk: int) -> np.ndarray:
        db = rows[rows < end]
        if len(db) == 0:
            return np.zeros(0, np.int64)
        idx, _ = model.rank(desc[row_of[q]][None], desc[row_of[db]], kk)
        return db[idx[0]]

    return earlier_topk(rank, n, k, window, queries.tolist())


def evaluate_sequence(model, seq: HortoSequence | str | Path, r_th: float = 10.0, window: int = 100,
                      ks: Sequence[int] = (1, 5, 10), *, queries: Sequence[int] | None = None, stride: int = 1,
                      descriptors: np.ndarray | None = None, batch_size: int = 16,
                      progress: bool | ProgressFn | None = None) -> dict[str, Any]:
    """recall@1, recall@1% and recall@k for ``ks`` of ``model`` on one sequence.

    Args:
        r_th: m; a retrieved scan is a true revisit within r_th (2-D) in the query's segment.
        window: scans; the database of query q is the scans with index < q - window.
        queries: restrict the queries to these scans (they must also satisfy the definition).
        stride: describe only every ``stride``-th database scan (validation on a budget): a query
            is kept only if a true revisit remains among them, and its 1 % is of the described
            database. With 1 (the default) this is exactly :func:`~pr_model.eval.metrics.recall_at`.
        descriptors: (N, d) descriptors of every scan, if already computed.

    Returns a dict with ``recall@1``, ``recall@1%``, ``recall@<k>``, ``queries`` (count),
    ``scans``, ``r_th``, ``window``, ``window_reach_m`` (:func:`window_reach`) and, for a labelled
    sequence, ``own_pass_queries`` (how many of the queries :func:`own_pass_queries` are) and,
    where there are any (``stride`` 1), ``revisits_only``: the recalls over the other queries. A
    sequence without queries is a :class:`DatasetError` (:func:`protocol_queries`); ``queries`` or
    ``stride`` that leave none give NaN recalls.
    """
    seq = _as_sequence(seq)
    gt = _ground_truth(seq, r_th, window)
    q_all = gt.anchors
    n = len(seq)
    labels, positions = sequence_labels(seq), seq.positions
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    q = q_all if queries is None else np.intersect1d(q_all, np.asarray(queries, np.int64))
    ks = sorted({int(k) for k in ks})
    result: dict[str, Any] = {"scans": n, "r_th": float(r_th), "window": int(window), "labels": seq.labels is not None,
                              "window_reach_m": window_reach(positions, labels, window)}
    # without labels a pass cannot be told from a revisit
    own = own_pass_queries(gt.anchors, gt.positives, labels) if seq.labels is not None else None
    if own is not None:
        result["own_pass_queries"] = int(np.isin(q, own).sum())
    if len(q) == 0:
        result.update({**{f"recall@{k}": math.nan for k in ks}, "recall@1%": math.nan, "queries": 0})
        return result
    last_db = int(q.max()) - window
    if stride == 1:
        rows = np.arange(n if queries is None else int(q.max()) + 1)
    else:
        rows = np.union1d(np.arange(0, max(last_db, 0), stride), q)
    if descriptors is not None:
        desc = np.asarray(descriptors)[rows]
    else:
        desc = describe_sequence(model, seq, batch_size, progress, indices=rows)
    if stride == 1:
        k_max = max(max(ks), one_percent_k(n, window))
        topk = _topk(model, desc, rows, n, k_max, window, q)
        rec = recall_at(topk, q, positions, labels, r_th, ks, window)
        if result.get("own_pass_queries"):  # beside the paper's figures, the true revisits alone
            rest = np.setdiff1d(q, own)
            result["revisits_only"] = {"queries": int(len(rest)), **{
                f"recall@{k}": float(v) for k, v in recall_at(topk, rest, positions, labels, r_th, ks, window).items()}}
    else:
        db_sizes = np.searchsorted(rows, q - window)  # described scans with index < q - window
        keep = np.array([true_revisit(positions, labels, int(qq), rows[:m], r_th).any() for qq, m in zip(q, db_sizes)])
        q, db_sizes = q[keep], db_sizes[keep]
        if own is not None:
            result["own_pass_queries"] = int(np.isin(q, own).sum())
        if len(q) == 0:
            result.update({**{f"recall@{k}": math.nan for k in ks}, "recall@1%": math.nan, "queries": 0})
            return result
        k1 = np.maximum(1, np.round(0.01 * db_sizes).astype(int))
        topk = _topk(model, desc, rows, n, max(max(ks), int(k1.max())), window, q)
        hits = {str(k): 0 for k in ks} | {"1%": 0}
        for qq, kk in zip(q, k1):
            ok = true_revisit(positions, labels, int(qq), topk[qq], r_th)
            first = int(np.argmax(ok)) if ok.any() else None
            for k in ks:
                hits[str(k)] += first is not None and first < k
            hits["1%"] += first is not None and first < kk
        rec = {key: v / len(q) for key, v in hits.items()}
    result.update({f"recall@{k}": float(v) for k, v in rec.items()})
    result["queries"] = int(len(q))
    result["stride"] = int(stride)
    return result


def json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.integer, np.floating)):
        return json_safe(value.item())
    return value


def write_json(path: str | Path, data: Any) -> None:
    """Atomic, standard JSON (NaN written as null)."""
    atomic_write_text(path, json.dumps(json_safe(data), indent=2) + "\n")


__all__ = [
    "check_protocol", "describe_sequence", "evaluate_sequence", "json_safe", "own_pass_queries", "protocol_queries",
    "segment_visits", "sequence_labels", "uses_euclidean", "window_reach", "write_json",
]
