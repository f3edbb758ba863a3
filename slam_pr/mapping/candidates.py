"""Loop candidates: the nearest earlier keyposes in descriptor space, within the query's segment.

SPVSoAP3D's constraint: a loop candidate is retrieved only among database keyposes in the same
segment (row or headland) as the query, filtering first and ranking after, so a look-alike in
another row never displaces the true match. With ``same_segment`` off it is the plain global
top-k, for measuring what the constraint buys.

Distances: the exact backend computes Euclidean distances in float64, or calls the model's own
``distance_fn(query, database) -> (M,)`` (e.g. Scan Context's yaw-shift distance); it may also
return (1, M), so ``model.distance`` of a :mod:`pr_model` model can be passed as it is. The
faiss backend (``IndexFlatL2``, Euclidean only) finds a short list that is then re-ranked with
the same float64 Euclidean distance, so both backends return the same candidates and distances.
Distances are not squared: ``max_distance`` is in the descriptor's own units.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field

from pr_model.horto import OUTSIDE
from slam_pr.config_io import StrictModel

DistanceFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
FAISS_SHORTLIST = 8  # extra entries faiss returns for the exact re-ranking to choose among


class CandidateParams(StrictModel):
    top_k: int = Field(3, ge=1, le=1000, description="candidates per query")
    exclude_recent: float = Field(
        30.0, ge=0.0, le=1e6, description="m of path: database keyposes nearer than this before the query are skipped"
    )
    max_distance: float | None = Field(
        None, ge=0.0, description="descriptor distance above which a candidate is dropped; None = no threshold"
    )
    same_segment: bool = Field(True, description="retrieve only within the query's segment (off: global top-k)")
    backend: Literal["exact", "faiss"] = Field(
        "exact", description="exact: numpy or the model's distance; faiss: IndexFlatL2 (Euclidean descriptors only)"
    )


@dataclass
class Candidate:
    query: int  # keypose index of the query
    match: int  # keypose index of the database entry
    distance: float  # descriptor distance
    rank: int  # 0 = nearest
    query_segment: int  # segment label of the query (OUTSIDE = -1)
    match_segment: int  # segment label of the match


class CandidateIndex:
    """Descriptors of the keyposes so far, one per keypose in order, with their path lengths.

    A keypose without a descriptor (``None``: too few points) keeps its place and is never
    returned, nor does it query."""

    def __init__(self) -> None:
        self._desc: np.ndarray | None = None
        self._path = np.zeros(64)
        self._valid = np.zeros(64, dtype=bool)
        self._n = 0
        self._faiss = None  # IndexFlatL2 over the first _faiss.ntotal entries, built on demand

    def __len__(self) -> int:
        return self._n

    @property
    def descriptors(self) -> np.ndarray:
        """(K, ...) float32 descriptors (zeros where a keypose has none)."""
        return self._desc[: self._n] if self._desc is not None else np.zeros((0, 0), np.float32)

    @property
    def path_lengths(self) -> np.ndarray:
        return self._path[: self._n]

    def add(self, descriptor: np.ndarray | None, path_length: float) -> int:
        """Add the next keypose's descriptor and cumulative path length (m); returns its index."""
        path_length = float(path_length)
        if not np.isfinite(path_length):
            raise ValueError("path length is not finite")
        if self._n and path_length < self._path[self._n - 1]:
            raise ValueError(f"path length {path_length} is less than the previous {self._path[self._n - 1]}")
        if descriptor is not None:
            descriptor = np.asarray(descriptor, dtype=np.float32)
            if not np.isfinite(descriptor).all():
                raise ValueError("descriptor is not finite")
            if self._desc is None:
                self._desc = np.zeros((len(self._path), *descriptor.shape), np.float32)
            elif descriptor.shape != self._desc.shape[1:]:
                raise ValueError(f"descriptor shape {descriptor.shape}, the index holds {self._desc.shape[1:]}")
        if self._n == len(self._path):
            self._path = np.concatenate([self._path, np.zeros_like(self._path)])
            self._valid = np.concatenate([self._valid, np.zeros_like(self._valid)])
            if self._desc is not None:
                self._desc = np.concatenate([self._desc, np.zeros_like(self._desc)])
        k = self._n
        self._path[k] = path_length
        self._valid[k] = descriptor is not None
        if descriptor is not None:
            self._desc[k] = descriptor
        self._n += 1
        return k

    def withdraw(self, k: int) -> None:
        """Keypose ``k`` keeps its place but is no longer returned, nor does it query."""
        if not 0 <= k < self._n:
            raise IndexError(f"keypose {k} is not in the index ({self._n} keyposes)")
        self._valid[k] = False

    def eligible(self, k: int, labels: np.ndarray | None, params: CandidateParams) -> np.ndarray:
        """Indices of the database entries query ``k`` may retrieve: with a descriptor, at least
        ``exclude_recent`` m of path before ``k``, and (``same_segment``) in ``k``'s segment."""
        self._check_query(k, labels, params)
        if not self._valid[k]:
            return np.zeros(0, dtype=np.int64)
        earlier = np.flatnonzero(self._valid[:k] & (self._path[k] - self._path[:k] >= params.exclude_recent))
        if not params.same_segment:
            return earlier
        segment = labels[k]
        if segment == OUTSIDE:
            return earlier[:0]
        return earlier[labels[earlier] == segment]

    def query(self, k: int, labels: np.ndarray | None, params: CandidateParams,
              distance_fn: DistanceFn | None = None) -> list[Candidate]:
        """The ``top_k`` loop candidates of keypose ``k``, nearest first (see the module docstring)."""
        return self._rank(k, self.eligible(k, labels, params), labels, params, distance_fn)

    def query_with_stats(self, k: int, labels: np.ndarray | None, params: CandidateParams,
                         distance_fn: DistanceFn | None = None) -> tuple[list[Candidate], int]:
        """:meth:`query`, and how many of the plain global top-k (same recency and distance
        filters) the segment constraint removed: those not in ``k``'s segment (all of them when
        ``k`` is OUTSIDE); 0 with ``same_segment`` off."""
        found = self.query(k, labels, params, distance_fn)
        if not params.same_segment:
            return found, 0
        unconstrained = params.model_copy(update={"same_segment": False})
        plain = self._rank(k, self.eligible(k, labels, unconstrained), labels, unconstrained, distance_fn)
        segment = labels[k]
        removed = sum(1 for c in plain if segment == OUTSIDE or c.match_segment != segment)
        return found, removed

    # -- internals -------------------------------------------------------------------------
    def _check_query(self, k: int, labels: np.ndarray | None, params: CandidateParams) -> None:
        if not 0 <= k < self._n:
            raise IndexError(f"query {k} is not in the index (0..{self._n - 1})")
        if labels is None:
            if params.same_segment:
                raise ValueError("same_segment needs the segment labels")
        elif len(labels) <= k:
            raise ValueError(f"{len(labels)} labels for query {k}")

    def _rank(self, k: int, ids: np.ndarray, labels: np.ndarray | None, params: CandidateParams,
              distance_fn: DistanceFn | None) -> list[Candidate]:
        if params.backend == "faiss" and distance_fn is not None:
            raise ValueError("the faiss backend is Euclidean only; use backend 'exact' with a distance_fn")
        if len(ids) == 0:
            return []
        query = self._desc[k]
        if params.backend == "faiss":
            ids = self._faiss_shortlist(query, ids, params.top_k + FAISS_SHORTLIST)
        if distance_fn is None:
            dist = _euclidean(query, self._desc[ids])
        else:
            dist = np.asarray(distance_fn(query, self._desc[ids]), dtype=np.float64).reshape(-1)
            if len(dist) != len(ids):
                raise ValueError(f"distance_fn returned {len(dist)} distances for {len(ids)} entries")
        order = np.lexsort((ids, dist))[: params.top_k]  # by distance, ties by index
        if params.max_distance is not None:
            order = order[dist[order] <= params.max_distance]
        seg = (lambda i: int(labels[i])) if labels is not None else (lambda i: OUTSIDE)
        return [Candidate(k, int(ids[o]), float(dist[o]), r, seg(k), seg(int(ids[o]))) for r, o in enumerate(order)]

    def _faiss_shortlist(self, query: np.ndarray, ids: np.ndarray, count: int) -> np.ndarray:
        import faiss

        if query.ndim != 1:
            raise ValueError("the faiss backend needs vector descriptors")
        if self._faiss is None:
            self._faiss = faiss.IndexFlatL2(query.shape[0])
        if self._faiss.ntotal < self._n:
            self._faiss.add(np.ascontiguousarray(self._desc[self._faiss.ntotal : self._n]))
        count = min(count, len(ids))
        selector = faiss.IDSelectorBatch(np.ascontiguousarray(ids, dtype=np.int64))
        _, found = self._faiss.search(query[None], count, params=faiss.SearchParameters(sel=selector))
        found = found[0]
        return found[found >= 0].astype(np.int64)


def _euclidean(query: np.ndarray, database: np.ndarray) -> np.ndarray:
    diff = database.reshape(len(database), -1).astype(np.float64) - query.reshape(-1).astype(np.float64)
    return np.sqrt(np.einsum("ij,ij->i", diff, diff))


__all__ = ["Candidate", "CandidateIndex", "CandidateParams", "DistanceFn"]
