"""Recall metrics for place recognition, as pure functions (arrays in, numbers out).

Definitions (paper Sec. IV, with the reference's ambiguities resolved and documented):

- Database of query q: scans with index < q - ``window`` (default 100), i.e. earlier scans
  outside a recent-scan window.
- Queries: scans that have at least one *true revisit* in their database: a scan within r_th
  (2-D distance, z ignored) and in the same segment. Other scans are not queried.
- A query is a hit at k if any of its top-k retrieved database scans is within r_th AND in the
  query's segment.
- recall@k = hits / queries. recall@1% uses k = max(1, round(1 % of that query's database
  size)); the reference took 1 % of the whole sequence size for every query (for GTJ23 that
  was k = 25 even for queries whose database was tiny).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

RankFn = Callable[[int, int, int], np.ndarray]
"""rank(query_index, database_end, k) -> indices (<= k) of the nearest database scans [0, end)."""


def exact_topk(query: np.ndarray, database: np.ndarray, approx_sq: np.ndarray, k: int,
               largest_sq: float | None = None, rounding: float = float(np.finfo(np.float64).eps)) -> np.ndarray:
    """Indices of the ``k`` finite-distance rows of ``database`` nearest to ``query``, nearest
    first, equal distances by index.

    ``approx_sq`` (N,) are squared distances from ``|a|^2 + |b|^2 - 2 a.b`` (one matrix product
    for all pairs; ``inf`` where a row may not be retrieved). They pick the candidates, with a
    margin for their rounding, which are then ranked by distances computed from the differences:
    those are exact for equal descriptors (0) and do not depend on how the product was blocked.
    ``largest_sq``: the largest squared norm in ``database`` (computed when None); ``rounding``:
    the machine epsilon of the precision ``approx_sq`` was computed in.
    """
    finite = np.isfinite(approx_sq)
    k = min(k, int(finite.sum()))
    if k == 0:
        return np.zeros(0, np.int64)
    kth = np.partition(np.where(finite, approx_sq, np.inf), k - 1)[k - 1]
    if largest_sq is None:
        largest_sq = float((database[finite] ** 2).sum(1).max())
    scale = float(query @ query) + largest_sq
    cand = np.flatnonzero(finite & (approx_sq <= kth + 64 * rounding * scale))
    exact = np.sqrt(((database[cand] - query) ** 2).sum(1))
    return cand[np.lexsort((cand, exact))][:k]


def earlier_topk_euclidean(descriptors: np.ndarray, k: int, window: int, chunk: int = 512) -> np.ndarray:
    """(N, k) nearest earlier scans (index < q - window) by Euclidean descriptor distance,
    nearest first, -1 where the database has fewer than k scans.

    The ranking is that of the exact distances, equal ones by scan index (the earlier scan
    first), as the models' ``rank`` gives: it does not depend on rounding
    (:func:`exact_topk`)."""
    exact_desc = np.asarray(descriptors, dtype=np.float64)
    desc = exact_desc.astype(np.float32)  # the product in float32 (BLAS, 2-4x faster); ties re-ranked exactly
    n = len(desc)
    out = np.full((n, k), -1, dtype=np.int64)
    sq = (desc * desc).sum(1, dtype=np.float64).astype(np.float32)
    largest = float(sq.max()) if n else 0.0
    kk = min(k, n)
    for start in range(0, n, chunk):
        rows = np.arange(start, min(n, start + chunk))
        dist = sq[rows, None] + sq[None, :] - 2.0 * desc[rows] @ desc.T
        dist[np.arange(n)[None, :] >= (rows - window)[:, None]] = np.inf
        part = np.argpartition(dist, kk - 1, axis=1)[:, :kk]
        part_dist = np.take_along_axis(dist, part, 1)
        order = np.lexsort((part, part_dist), axis=1)
        best, best_dist = np.take_along_axis(part, order, 1), np.take_along_axis(part_dist, order, 1)
        # Rows where rounding could decide the order (two candidates, or the k-th and one left
        # out, closer than the product's rounding) are ranked exactly; elsewhere the order stands.
        tol = 64 * np.finfo(np.float32).eps * (sq[rows].astype(np.float64) + largest)
        with np.errstate(invalid="ignore"):
            close = (np.diff(best_dist, axis=1) < tol[:, None]).any(1)
        near_kth = (dist <= (best_dist[:, -1] + tol)[:, None]).sum(1) > kk
        for r in np.flatnonzero(close | near_kth):
            exact = exact_topk(exact_desc[rows[r]], exact_desc, dist[r].astype(np.float64), kk, largest,
                               rounding=np.finfo(np.float32).eps)
            best[r] = -1
            best[r, : len(exact)] = exact
        valid = np.isfinite(np.take_along_axis(dist, np.maximum(best, 0), 1)) & (best >= 0)
        out[rows, :kk] = np.where(valid, best, -1)
    return out


def earlier_topk(rank: RankFn, n: int, k: int, window: int, queries: Sequence[int]) -> np.ndarray:
    """Like :func:`earlier_topk_euclidean` for any model's ``rank``, only for ``queries`` rows."""
    out = np.full((n, k), -1, dtype=np.int64)
    for q in queries:
        end = q - window
        if end > 0:
            idx = np.asarray(rank(q, end, k))[:k]
            out[q, : len(idx)] = idx
    return out


def true_revisit(positions: np.ndarray, labels: np.ndarray, q: int, cand: np.ndarray, r_th: float) -> np.ndarray:
    """Boolean per candidate: within r_th of query q (2-D) and in its segment."""
    cand = np.asarray(cand)
    ok = cand >= 0
    c = np.where(ok, cand, 0)
    d = np.linalg.norm(positions[c, :2] - positions[q, :2], axis=1)
    return ok & (d <= r_th) & (labels[c] == labels[q])


def recall_at(
    topk: np.ndarray, queries: Sequence[int], positions: np.ndarray, labels: np.ndarray, r_th: float, ks: Sequence[int], window: int
) -> dict[str, float]:
    """recall@k for each k in ``ks`` and recall@1% (key "1%") over ``queries``."""
    positions = np.asarray(positions, dtype=np.float64)
    labels = np.asarray(labels)
    queries = list(queries)
    if not queries:
        return {**{str(k): float("nan") for k in ks}, "1%": float("nan")}
    hits = {str(k): 0 for k in ks}
    hits["1%"] = 0
    for q in queries:
        ok = true_revisit(positions, labels, q, topk[q], r_th)
        first = int(np.argmax(ok)) if ok.any() else None
        for k in ks:
            hits[str(k)] += first is not None and first < k
        k1 = max(1, int(round(0.01 * max(0, q - window))))
        if k1 > topk.shape[1]:
            raise ValueError(f"recall@1% needs the top {k1} candidates, only {topk.shape[1]} were ranked")
        hits["1%"] += first is not None and first < k1
    return {key: v / len(queries) for key, v in hits.items()}


def one_percent_k(n: int, window: int) -> int:
    """The largest k that recall@1% needs in a sequence of ``n`` scans."""
    return max(1, int(round(0.01 * max(0, n - 1 - window))))
