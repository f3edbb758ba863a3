"""Scan Context (Kim & Kim, IROS 2018): a hand-crafted descriptor, no training.

Descriptor. The disc of radius ``max_radius`` (80 m) around the sensor is cut into ``rings`` (20)
rings of equal width and ``sectors`` (60) sectors of 6 degrees; sector j covers azimuth
atan2(y, x) in [j w, (j + 1) w), w = 2 pi / sectors, ring i covers ranges [i dr, (i + 1) dr).
Bin (i, j) holds the maximum height of its points, height = z + ``sensor_height`` with z in the
sensor frame (the original adds the LiDAR's mount height, 2 m, so that the ground is about 0),
clipped at 0 so that an empty bin (0) and a bin of points below the offset look the same, as in
the original. The descriptor is the flattened rings x sectors matrix, float32, d = 1200.

Ring key: the mean of each ring (row) over its sectors, a rotation-invariant (rings,) vector,
derived from the descriptor itself.

Distance between two matrices A, B: for each circular column shift s, the mean cosine
similarity of the columns that are non-empty in both, sim(s) = mean_j cos(A[:, j - s], B[:, j]);
distance = 1 - max_s sim(s), in [0, 1] (heights are non-negative, so cosines are too). A pair
without a common non-empty column has similarity 0 (distance 1). All ``sectors`` shifts are
searched at once as a circular cross-correlation (FFT over the sector axis), which gives the
original's explicit loop over shifts up to float32 rounding (about 1e-6).

Retrieval (``rank``): the ``num_candidates`` database entries nearest by ring key (exact
Euclidean top-N, not a kd-tree: same answer, no dependency) are re-ranked by the shift distance.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar

import numpy as np
import torch

from pr_model.models.base import PlaceRecognitionModel, as_cloud

# Upper bound on the elements of the pairwise arrays held at once by ``distance`` and ``rank``.
_CHUNK_ELEMENTS = 1 << 24


class ScanContext(PlaceRecognitionModel):
    """Scan Context descriptor with ring-key pre-filter and yaw-shift column distance.

    Args:
        rings, sectors: polar grid size (radial x azimuthal bins).
        max_radius: radius of the disc (m); farther points are ignored.
        sensor_height: offset (m) added to the sensor-frame z before the max per bin.
        num_candidates: ring-key candidates re-ranked by the shift distance in ``rank``.
    """

    name: ClassVar[str] = "scancontext"
    trainable: ClassVar[bool] = False

    def __init__(
        self,
        rings: int = 20,
        sectors: int = 60,
        max_radius: float = 80.0,
        sensor_height: float = 2.0,
        num_candidates: int = 10,
    ) -> None:
        if rings < 1 or sectors < 1 or max_radius <= 0 or num_candidates < 1:
            raise ValueError("rings, sectors, num_candidates must be >= 1 and max_radius > 0")
        super().__init__(
            rings=rings, sectors=sectors, max_radius=max_radius, sensor_height=sensor_height,
            num_candidates=num_candidates,
        )
        self.rings, self.sectors = rings, sectors
        self.max_radius, self.sensor_height = float(max_radius), float(sensor_height)
        self.num_candidates = num_candidates

    @property
    def descriptor_dim(self) -> int:
        return self.rings * self.sectors

    @property
    def sector_width(self) -> float:
        """Azimuth width of one sector (rad); the yaw resolution of the shift search."""
        return 2.0 * np.pi / self.sectors

    # -- descriptor -----------------------------------------------------------------------
    def scan_context(self, points: np.ndarray) -> np.ndarray:
        """(rings, sectors) float32 max-height matrix of one cloud (see the module docstring)."""
        pts = as_cloud(points).astype(np.float64)
        r = np.hypot(pts[:, 0], pts[:, 1])
        keep = r < self.max_radius
        pts, r = pts[keep], r[keep]
        azimuth = np.mod(np.arctan2(pts[:, 1], pts[:, 0]), 2.0 * np.pi)
        ring = np.minimum((r * (self.rings / self.max_radius)).astype(np.int64), self.rings - 1)
        sector = np.minimum((azimuth / self.sector_width).astype(np.int64), self.sectors - 1)
        sc = np.zeros(self.rings * self.sectors, np.float64)
        np.maximum.at(sc, ring * self.sectors + sector, np.maximum(pts[:, 2] + self.sensor_height, 0.0))
        return sc.reshape(self.rings, self.sectors).astype(np.float32)

    def preprocess(
        self, points: np.ndarray, *, train: bool = False, rng: np.random.Generator | None = None
    ) -> np.ndarray:
        """The (rings, sectors) matrix; ``train`` and ``rng`` are unused (nothing is random)."""
        return self.scan_context(points)

    def collate(self, items: Sequence[np.ndarray]) -> torch.Tensor:
        return torch.from_numpy(np.stack(list(items)))

    def forward(self, batch: torch.Tensor) -> torch.Tensor:
        """(B, rings, sectors) matrices -> (B, rings * sectors) descriptors (a reshape)."""
        return batch.flatten(1)

    def describe_batch(self, clouds: Sequence[np.ndarray], batch_size: int = 16) -> np.ndarray:
        """(B, rings * sectors) float32 descriptors, computed in numpy one cloud at a time."""
        if len(clouds) == 0:
            return np.zeros((0, self.descriptor_dim), np.float32)
        return np.stack([self.scan_context(c).ravel() for c in clouds])

    def matrices(self, descriptors: np.ndarray) -> np.ndarray:
        """(Q, d) descriptors -> (Q, rings, sectors) matrices."""
        d = np.atleast_2d(np.asarray(descriptors))
        if d.shape[1] != self.descriptor_dim:
            raise ValueError(f"Scan Context descriptors must have {self.descriptor_dim} values, got {d.shape[1]}")
        return d.reshape(len(d), self.rings, self.sectors)

    def ring_keys(self, descriptors: np.ndarray) -> np.ndarray:
        """(Q, rings) ring keys: the mean of each ring over its sectors."""
        return self.matrices(descriptors).astype(np.float64).mean(axis=2)

    # -- distance -------------------------------------------------------------------------
    # All shifts at once: with u the unit-norm columns (zero where empty) and m the non-empty
    # mask, sums[s] = sum_j <u_q[:, j], u_d[:, j + s]> is a circular cross-correlation over
    # sectors, computed as irfft(conj(rfft(u_q)) * rfft(u_d)) summed over rings, and
    # counts[s] = sum_j m_q[j] m_d[j + s] is a small exact matmul with shifted masks. float32
    # throughout: the distances agree with a float64 loop to about 1e-6.
    def _columns(self, descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Q, rings, F) rfft over sectors of the unit-norm columns, and (Q, sectors) float32
        masks of the non-empty columns."""
        m = self.matrices(descriptors).astype(np.float32)
        norm = np.linalg.norm(m, axis=1, keepdims=True)
        unit = np.divide(m, norm, out=np.zeros_like(m), where=norm > 0)
        return np.fft.rfft(unit, axis=2), (norm[:, 0] > 0).astype(np.float32)

    def _shifted_masks(self, masks: np.ndarray) -> np.ndarray:
        """(Q, shifts, sectors) with [q, s, j] = masks[q, j - s], so that
        shifted[q, s] . m_d = sum_j m_q[j] m_d[j + s]."""
        j = np.arange(self.sectors)
        return masks[:, (j[None, :] - j[:, None]) % self.sectors]

    @staticmethod
    def _distance_from(sums: np.ndarray, counts: np.ndarray, axis: int) -> np.ndarray:
        """1 - max over the shift ``axis`` of the mean cosine of the commonly non-empty columns.
        Where no column is common the sum is 0, so dividing by max(count, 1) gives similarity 0."""
        np.maximum(counts, 1.0, out=counts)
        np.divide(sums, counts, out=sums)
        return np.clip(1.0 - sums.max(axis=axis), 0.0, 1.0).astype(np.float64)

    def distance(self, queries: np.ndarray, database: np.ndarray) -> np.ndarray:
        """(Q, N) yaw-shift distances 1 - max_s mean column cosine similarity, in [0, 1]."""
        spec_q, mask_q = self._columns(queries)
        spec_d, mask_d = self._columns(database)
        n, s = len(spec_d), self.sectors
        # Per frequency a (Q, rings) x (rings, N) complex matmul; torch's is much faster than
        # numpy's stacked complex matmul on CPU.
        q_f = torch.from_numpy(np.ascontiguousarray(spec_q.conj().transpose(2, 0, 1)))  # (F, Q, rings)
        d_f = torch.from_numpy(np.ascontiguousarray(spec_d.transpose(2, 1, 0)))  # (F, rings, N)
        shifted_q = self._shifted_masks(mask_q)
        out = np.empty((len(spec_q), n), np.float64)
        step = max(1, _CHUNK_ELEMENTS // max(1, n * s))
        for i in range(0, len(spec_q), step):
            with torch.no_grad():
                cross = (q_f[:, i : i + step] @ d_f).numpy()
            sums = np.fft.irfft(cross, n=s, axis=0)  # (shifts, q, N)
            q = sums.shape[1]
            counts = (shifted_q[i : i + step].reshape(q * s, s) @ mask_d.T).reshape(q, s, n).transpose(1, 0, 2)
            out[i : i + step] = self._distance_from(sums, np.ascontiguousarray(counts), axis=0)
        return out

    def _paired_distance(self, spec_q, shifted_q, spec_c, mask_c) -> tuple[np.ndarray, np.ndarray]:
        """Distances (q, C) and best shifts between each query and its own C candidates
        (spec_c (q, C, rings, F), mask_c (q, C, sectors))."""
        sums = np.fft.irfft(np.einsum("qrf,qcrf->qcf", spec_q.conj(), spec_c), n=self.sectors, axis=-1)
        counts = np.einsum("qsj,qcj->qcs", shifted_q, mask_c)
        np.maximum(counts, 1.0, out=counts)
        sims = sums / counts
        best = sims.argmax(axis=-1)
        sim = np.take_along_axis(sims, best[..., None], axis=-1)[..., 0]
        return np.clip(1.0 - sim, 0.0, 1.0).astype(np.float64), best

    def align(self, query: np.ndarray, candidate: np.ndarray) -> tuple[float, float]:
        """(distance, yaw) for one pair of descriptors: yaw (rad, in [0, 2 pi)) is the rotation
        about z that best maps the candidate's cloud onto the query's, to a sector width."""
        spec_q, mask_q = self._columns(query)
        spec_c, mask_c = self._columns(candidate)
        dist, shift = self._paired_distance(spec_q, self._shifted_masks(mask_q), spec_c[None], mask_c[None])
        # The best shift s pairs query column j with candidate column j + s: the query is the
        # candidate turned by -s sectors.
        return float(dist[0, 0]), float(np.mod(-int(shift[0, 0]) * self.sector_width, 2.0 * np.pi))

    # -- retrieval ------------------------------------------------------------------------
    def ring_key_candidates(self, queries: np.ndarray, database: np.ndarray, n: int | None = None) -> np.ndarray:
        """(Q, n') indices of the ``n`` (default ``num_candidates``) database entries nearest by
        ring key (Euclidean), nearest first; n' = min(n, N)."""
        n = min(self.num_candidates if n is None else n, len(np.atleast_2d(database)))
        kq, kd = self.ring_keys(queries), self.ring_keys(database)
        sq = (kq * kq).sum(1)[:, None] + (kd * kd).sum(1)[None, :] - 2.0 * kq @ kd.T
        idx = np.argpartition(sq, n - 1, axis=1)[:, :n]
        order = np.argsort(np.take_along_axis(sq, idx, axis=1), axis=1, kind="stable")
        return np.take_along_axis(idx, order, axis=1)

    def rank(self, queries: np.ndarray, database: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Ring-key pre-filter to max(k, num_candidates) entries, then the exact shift distance;
        returns (Q, k') indices and distances, nearest first (k' = min(k, N))."""
        q, db = np.atleast_2d(queries), np.atleast_2d(database)
        k = min(k, len(db))
        if k == 0:
            return np.zeros((len(q), 0), np.int64), np.zeros((len(q), 0))
        candidates = self.ring_key_candidates(q, db, max(k, self.num_candidates))
        spec_q, mask_q = self._columns(q)
        spec_d, mask_d = self._columns(db)
        shifted_q = self._shifted_masks(mask_q)
        dist = np.empty(candidates.shape, np.float64)
        step = max(1, _CHUNK_ELEMENTS // (candidates.shape[1] * self.rings * spec_d.shape[2]))
        for i in range(0, len(q), step):
            cand = candidates[i : i + step]
            dist[i : i + step] = self._paired_distance(
                spec_q[i : i + step], shifted_q[i : i + step], spec_d[cand], mask_d[cand]
            )[0]
        order = np.argsort(dist, axis=1, kind="stable")[:, :k]
        return np.take_along_axis(candidates, order, axis=1), np.take_along_axis(dist, order, axis=1)
