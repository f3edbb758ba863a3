"""Place recognition across two sequences of one site: every scan of a query sequence looked up
among all the scans of a database sequence recorded on another day, or in another season.

This is not the paper's protocol, which retrieves within one sequence from its own earlier scans
(:mod:`pr_model.eval.protocol`). It is what a robot returning to a mapped site needs: to
recognise where it is in the earlier map, though the canopy has grown or fallen since.

The two sequences must share one frame and one segment numbering: ``positions.txt`` in the same
frame, and the same id for the same row in ``point_row_labels.pkl`` (sequences simulated from one
seed in different seasons; or exported from maps whose trajectories were placed in one frame,
by GNSS, with one segments file). Definitions, as in :mod:`pr_model.eval.metrics` otherwise:

- The database is every scan of the database sequence.
- A query is a scan of the query sequence (every ``stride``-th) with a database scan within r_th
  (2-D) in its segment. Scans with no such match are not queried.
- A hit at k: one of the top-k database scans is within r_th and in the query's segment.
- recall@1% uses k = max(1, round(1 % of the database size)).

Without labels in both sequences, segments are not compared (one segment each).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pr_model.errors import DatasetError
from pr_model.eval.protocol import ProgressFn, check_protocol, describe_sequence
from pr_model.horto import HortoSequence, read_sequence

_CHUNK = 256  # queries ranked at a time: a (256, N) distance matrix


def _matches(q_xy: np.ndarray, q_lab: np.ndarray, db_xy: np.ndarray, db_lab: np.ndarray, r_th: float) -> np.ndarray:
    """(Q, N) True where database scan j is within r_th (2-D) of query i and in its segment."""
    d = np.linalg.norm(q_xy[:, None, :] - db_xy[None, :, :], axis=2)
    return (d <= r_th) & (q_lab[:, None] == db_lab[None, :])


def _setup(queries, database):
    qs = queries if isinstance(queries, HortoSequence) else read_sequence(queries)
    db = database if isinstance(database, HortoSequence) else read_sequence(database)
    labelled = qs.labels is not None and db.labels is not None
    q_lab = qs.labels if labelled else np.zeros(len(qs), np.int64)
    db_lab = db.labels if labelled else np.zeros(len(db), np.int64)
    q_xy, db_xy = np.asarray(qs.positions, np.float64)[:, :2], np.asarray(db.positions, np.float64)[:, :2]
    return qs, db, labelled, q_xy, q_lab, db_xy, db_lab


def across_queries(queries: HortoSequence | str | Path, database: HortoSequence | str | Path, r_th: float = 10.0,
                   stride: int = 1, *, database_scans: np.ndarray | None = None) -> np.ndarray:
    """The scans of ``queries`` (every ``stride``-th) with a scan of ``database`` (of
    ``database_scans``, if given) within r_th (2-D) in their segment. None is a
    :class:`DatasetError` naming both folders."""
    check_protocol(r_th, 0)
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    qs, db, labelled, q_xy, q_lab, db_xy, db_lab = _setup(queries, database)
    rows = np.arange(len(db)) if database_scans is None else np.asarray(database_scans, np.int64)
    candidates = np.arange(0, len(qs), stride)
    has_match = np.zeros(len(candidates), bool)
    for s in range(0, len(candidates), _CHUNK):
        c = candidates[s : s + _CHUNK]
        has_match[s : s + _CHUNK] = _matches(q_xy[c], q_lab[c], db_xy[rows], db_lab[rows], r_th).any(axis=1)
    if not has_match.any():
        raise DatasetError(f"{qs.root} against {db.root}: no queries to evaluate: no scan has a database scan "
                           f"{'of its segment ' if labelled else ''}within r_th = {r_th:g} m (do the two share one frame?)")
    return candidates[has_match]


def evaluate_across(model, queries: HortoSequence | str | Path, database: HortoSequence | str | Path,
                    r_th: float = 10.0, ks: Sequence[int] = (1, 5, 10), *, stride: int = 1,
                    subset: Sequence[int] | None = None, database_stride: int = 1,
                    query_descriptors: np.ndarray | None = None, database_descriptors: np.ndarray | None = None,
                    batch_size: int = 16, progress: bool | ProgressFn | None = None) -> dict[str, Any]:
    """recall@1, recall@1% and recall@k for ``ks`` of ``model``, queries from ``queries`` looked up
    in all of ``database`` (definitions in the module doc).

    Args:
        stride: query every ``stride``-th scan of ``queries``.
        subset: query only these scans of ``queries`` (those that are queries).
        database_stride: the database is every ``database_stride``-th scan of ``database``
            (validation on a budget): a query is kept only if it has a match among them, and its
            1 % is of that database. With 1 (the default) the database is whole.
        query_descriptors, database_descriptors: (N, d) descriptors of every scan of each, if
            already computed.

    Returns a dict with ``recall@1``, ``recall@1%``, ``recall@<k>``, ``queries`` (count),
    ``query_scans``, ``database_scans``, ``r_th``, ``stride`` and ``labels`` (whether segments
    were compared). No query (the sequences do not overlap within r_th) is a
    :class:`DatasetError` (:func:`across_queries`).
    """
    qs, db, labelled, q_xy, q_lab, db_xy, db_lab = _setup(queries, database)
    for given, seq, what in ((query_descriptors, qs, "query"), (database_descriptors, db, "database")):
        if given is not None and len(given) != len(seq):
            raise ValueError(f"{len(given)} {what} descriptors for the {len(seq)} scans of {seq.root}")
    if database_stride < 1:
        raise ValueError(f"database_stride must be >= 1, got {database_stride}")
    rows = np.arange(0, len(db), database_stride)
    q = across_queries(qs, db, r_th, stride, database_scans=rows)
    if subset is not None:
        q = np.intersect1d(q, np.asarray(subset, np.int64))
    ks = sorted({int(k) for k in ks})
    result: dict[str, Any] = {"queries": int(len(q)), "query_scans": len(qs), "database_scans": len(rows),
                              "r_th": float(r_th), "stride": int(stride), "labels": labelled}
    if len(q) == 0:  # the subset holds no query
        return {**{f"recall@{k}": float("nan") for k in ks}, "recall@1%": float("nan"), **result}
    k1 = max(1, int(round(0.01 * len(rows))))
    k_max = min(max(max(ks), k1), len(rows))
    dq = (np.asarray(query_descriptors)[q] if query_descriptors is not None
          else describe_sequence(model, qs, batch_size, progress, indices=q))
    dd = (np.asarray(database_descriptors)[rows] if database_descriptors is not None
          else describe_sequence(model, db, batch_size, progress, indices=rows))
    first = np.full(len(q), np.iinfo(np.int64).max)
    for s in range(0, len(q), _CHUNK):
        idx, _ = model.rank(dq[s : s + _CHUNK], dd, k_max)
        batch = q[s : s + _CHUNK]
        ok = np.take_along_axis(_matches(q_xy[batch], q_lab[batch], db_xy[rows], db_lab[rows], r_th), idx, axis=1)
        first[s : s + _CHUNK] = np.where(ok.any(axis=1), np.argmax(ok, axis=1), first[s : s + _CHUNK])
    recalls = {f"recall@{k}": float(np.mean(first < k)) for k in ks}
    return {**recalls, "recall@1%": float(np.mean(first < k1)), **result}


__all__ = ["across_queries", "evaluate_across"]
