"""The scan: one LiDAR sweep as the rest of slam-pr sees it, whatever file it came from."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# A sweep with fewer points within range than this is a sparse sensor's (a 16-beam one's: about
# 15 000; 32 beams and more give 40 000-60 000). Sub-maps then describe merged scans
# (``submaps.sparse_scan_points``), and the odometry thins the ground (``odometry.ground_thinning``).
SPARSE_SCAN_POINTS = 30_000


@dataclass
class Scan:
    """One LiDAR sweep.

    Attributes:
        points: (N, 3) float64, metres, in the sensor frame at the instant each point was
            measured (that is, not deskewed).
        times: (N,) float64 seconds relative to ``stamp_ns`` (may be negative when the stamp is
            the end of the sweep), or None when the cloud carries no per-point time.
        intensity: (N,) float32 in the sensor's own units, or None; the readers make it finite
            (:func:`finite_intensity`).
        stamp_ns: ``header.stamp`` in nanoseconds since the epoch; the scan's time.
        frame_id: ``header.frame_id``.
    """

    points: np.ndarray
    times: np.ndarray | None
    intensity: np.ndarray | None
    stamp_ns: int
    frame_id: str = ""

    def __post_init__(self) -> None:
        n = len(self.points)
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {self.points.shape}")
        for name in ("times", "intensity"):
            value = getattr(self, name)
            if value is not None and len(value) != n:
                raise ValueError(f"{name} has {len(value)} values for {n} points")

    def __len__(self) -> int:
        return len(self.points)

    @property
    def stamp(self) -> float:
        """``header.stamp`` in seconds (float; use ``stamp_ns`` for exact arithmetic)."""
        return self.stamp_ns * 1e-9


def finite_intensity(values: np.ndarray) -> np.ndarray:
    """``values`` as float32 intensities, with a NaN or infinite one set to 0.

    The point keeps its place: its geometry does not depend on its intensity, and 0 is what a
    scan without intensity is described with."""
    return np.nan_to_num(np.asarray(values).astype(np.float32), copy=False, nan=0.0, posinf=0.0, neginf=0.0)
