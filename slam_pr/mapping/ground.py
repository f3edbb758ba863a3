"""Ground returns in registration: a few per patch of ground, not one per voxel.

A spinning LiDAR samples level ground in rings around itself, and the rings move with the
sensor. Point-to-point ICP pairs each ring point of a new sweep with the nearest point of the
local map, which lies on a ring an earlier sweep drew: behind the new one by the motion since,
ahead of the robot and behind it alike. So every ground correspondence pulls the estimate back
towards the poses of the sweeps already in the map, and along a row, whose structure looks
alike every few metres, that pull can win. With a 16-beam sensor the rings are far apart and
the ground is 36-40 % of the points KISS-ICP registers: in a simulated polytunnel (OS-16, two
15 m rows) the odometry barely registered the robot moving off, and 6 s later it was 0.6-1.6 m
behind (seeds 0-5); loops onto the sub-maps built meanwhile were false.

The ground of a sweep is found without knowing the sensor's height: in each ``cell`` metre
square of a grid over the sensor's xy plane, the returns below the sensor within
``GROUND_BAND`` of the square's lowest (:func:`ground_returns`). Registration keeps the first of
them in each square, so the ground still holds the sensor's height, roll and pitch, with a
ninth of its points or so, and loosely: the largest height error of an OS-16 orchard's
odometry was 0.34-0.81 m. ``ground_height.py`` then levels each sweep on all its ground returns
(``odometry.ground_height``), which holds it to 0.13-0.17 m. Left out altogether, the ground
no longer holds the height where little else does: an OS-16 orchard's odometry rose and fell
by 0.63 m. Thinned and levelled, the OS-16 polytunnels' odometry kept within 0.15 m of the
robot moving off and its ATE fell 4-7x. A VLP-32's rings lie closer; thinned (before the
levelling existed) it lost 15-37 % of its ATE in the orchard and greenhouse, so only a sparse
sensor's ground is thinned by default (``odometry.ground_thinning: auto``,
``slam_pr.scan.SPARSE_SCAN_POINTS``). Measured in ``docs/benchmarks.md``, "Ground rings" and
"Ground heights".
"""

from __future__ import annotations

import numpy as np

GROUND_BAND = 0.3  # m above the lowest return of its square that a return still counts as ground


def square_keys(xy: np.ndarray, size: float) -> np.ndarray:
    """(N,) int64: one key per ``size`` metre square of a grid over the xy plane, ordered as the
    squares' (x, y) indices are (x first), for the (N, 2) ``xy``."""
    k = np.floor(xy / size).astype(np.int64)
    return (k[:, 0] << 32) + k[:, 1]


def ground_returns(points: np.ndarray, cell: float, band: float) -> tuple[np.ndarray, np.ndarray]:
    """The ground of ``points`` ((N, 3), sensor frame): the indices of the returns below the
    sensor within ``band`` metres of the lowest return of their ``cell`` metre square, and the
    index of each one's square."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    _, square = np.unique(square_keys(points[:, :2], cell), return_inverse=True)  # 1-D: sorts 10x faster than rows
    square = square.reshape(-1)
    lowest = np.full(int(square.max()) + 1, np.inf)
    np.minimum.at(lowest, square, points[:, 2])
    ground = np.flatnonzero((points[:, 2] < lowest[square] + band) & (points[:, 2] < 0.0))
    return ground, square[ground]


def thinned_ground(points: np.ndarray, cell: float, band: float) -> np.ndarray:
    """(N,) bool: which of ``points`` ((N, 3), sensor frame) registration keeps. Every return
    but the ground is kept, and of the ground the first return in each ``cell`` metre square
    (:func:`ground_returns`)."""
    ground, square = ground_returns(points, cell, band)
    keep = np.ones(len(points), dtype=bool)
    keep[ground] = False
    _, first = np.unique(square, return_index=True)
    keep[ground[first]] = True
    return keep
