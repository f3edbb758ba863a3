"""The ground as a height constraint: a sweep's height, roll and pitch from all its ground returns.

Point-to-point ICP on the ground pulls a sweep along the ground as well as onto it (the rings a
spinning sensor draws move with it, ``ground.py``), so a sparse sensor's registration keeps only
a few ground returns, and with them it holds its height, roll and pitch loosely. Here the ground
constrains only what it observes. The map keeps the ground's height cell by cell (``cell``
metres, odometry frame), averaged over the sweeps registered so far; after ICP, the sweep's
ground returns (``ground.ground_returns``) are compared with the heights of their cells, and the
pose is turned about the sensor's x and y and moved along z by the small correction that best
levels them (least squares, Huber-weighted). Its x, y and yaw are ICP's. A return more than
``OUTLIER`` off its cell's height is not that ground, and is left out of both. In a VLP-32
polytunnel, levelling without that rule made the odometry worse (ATE 0.029 -> 0.035 m; 137 of
2857 sweeps had a correction too large to apply), with it better (0.025 m): probably the table
tops, a metre up, where they hide the floor of a far square (not checked return by return).

A cell's height is the mean over the sweeps that saw it, the earlier ones weighing ``MEMORY``
sweeps at most, so that the map follows a revisit rather than holding the first visit's height
for ever (as the local map forgets after ``odometry.local_map_scans``, 1000). Cells beyond
``max_range`` of the sensor are dropped.
"""

from __future__ import annotations

import numpy as np

from slam_pr.geometry import pose_matrix, rpy_to_matrix
from slam_pr.mapping.ground import square_keys

MIN_RETURNS = 30  # ground returns in cells already mapped, below which a sweep is not corrected
HUBER = 0.05  # m; residuals above it count linearly
MAX_TILT_DEG = 2.0  # a correction larger than this (or MAX_LIFT) is not trusted and not applied
MAX_LIFT = 0.3  # m
# m; a return this far above or below its mapped cell's height is not that ground (a table top,
# a pipe or a bin that hid the floor from one sweep): it neither corrects the sweep nor joins the map
OUTLIER = 0.3
MEMORY = 1000  # sweeps: the most weight a cell's earlier height has against one new sweep


class GroundHeights:
    """Ground heights on a grid of ``cell`` metre squares in the odometry frame."""

    def __init__(self, cell: float, max_range: float) -> None:
        self.cell, self.max_range = cell, max_range
        self._keys = np.zeros(0, dtype=np.int64)  # sorted
        self._xy = np.zeros((0, 2))
        self._z = np.zeros(0)
        self._weight = np.zeros(0)
        self.corrected = 0  # sweeps whose pose was corrected
        self.skipped = 0  # sweeps with too few ground returns in mapped cells, or an implausible correction

    def correction(self, ground: np.ndarray, sensor: np.ndarray) -> np.ndarray:
        """The (4, 4) correction, applied on the left of the pose, that best puts ``ground``
        ((N, 3) returns in the odometry frame) on the mapped heights, turning about ``sensor``
        (its position); the identity when too few returns fall in mapped cells."""
        hit, r = self._residuals(ground)
        inlier = np.abs(r) < OUTLIER
        hit, r = hit[inlier], r[inlier]
        if len(hit) < MIN_RETURNS:
            self.skipped += 1
            return np.eye(4)
        p = ground[hit] - sensor
        # z' = z + dz + a * y - b * x for a small turn a about x and b about y (through the sensor)
        a = np.column_stack([np.ones(len(p)), p[:, 1], -p[:, 0]])
        x = np.zeros(3)
        for _ in range(3):
            e = np.abs(r + a @ x)
            w = np.where(e > HUBER, HUBER / np.maximum(e, 1e-12), 1.0)
            x = np.linalg.solve(a.T @ (a * w[:, None]) + 1e-6 * np.eye(3), -(a.T @ (w * r)))
        dz, roll, pitch = x
        if abs(dz) > MAX_LIFT or np.degrees(max(abs(roll), abs(pitch))) > MAX_TILT_DEG:
            self.skipped += 1
            return np.eye(4)
        self.corrected += 1
        turn = rpy_to_matrix(roll, 0.0, 0.0) @ rpy_to_matrix(0.0, pitch, 0.0)  # about x, then y: as linearised above
        return pose_matrix(sensor - turn @ sensor + np.array([0.0, 0.0, dz]), turn)

    def _residuals(self, ground: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which of ``ground`` ((N, 3), odometry frame) fall in mapped cells, and their heights
        above those cells'."""
        if not len(self._keys):
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        keys = square_keys(ground[:, :2], self.cell)
        i = np.minimum(np.searchsorted(self._keys, keys), len(self._keys) - 1)
        hit = np.flatnonzero(self._keys[i] == keys)
        return hit, ground[hit, 2] - self._z[i[hit]]

    def add(self, ground: np.ndarray, sensor: np.ndarray) -> None:
        """Fold a registered sweep's ground returns ((N, 3), odometry frame) into the map, but for
        those more than ``OUTLIER`` off their mapped cell's height, and drop the cells beyond
        ``max_range`` of ``sensor``."""
        hit, r = self._residuals(ground)
        ground = np.delete(ground, hit[np.abs(r) >= OUTLIER], axis=0)
        if len(ground):
            new, inv = np.unique(square_keys(ground[:, :2], self.cell), return_inverse=True)
            count = np.bincount(inv).astype(float)
            mean = np.column_stack([np.bincount(inv, ground[:, k]) for k in range(3)]) / count[:, None]
            # one new sweep against the cell's earlier ones, which weigh MEMORY sweeps at most
            keys, inv = np.unique(np.concatenate([self._keys, new]), return_inverse=True)
            w = np.concatenate([np.minimum(self._weight, MEMORY), np.ones(len(new))])
            xyz = np.concatenate([np.column_stack([self._xy, self._z]), mean])
            total = np.bincount(inv, w)
            xyz = np.column_stack([np.bincount(inv, w * xyz[:, k]) for k in range(3)]) / total[:, None]
            self._keys, self._xy, self._z, self._weight = keys, xyz[:, :2], xyz[:, 2], total
        near = np.sum((self._xy - sensor[:2]) ** 2, axis=1) < self.max_range ** 2
        if not near.all():
            self._keys, self._xy, self._z, self._weight = (
                self._keys[near], self._xy[near], self._z[near], self._weight[near])
