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
``GROUND_BAND`` of the square's lowest. Registration keeps the first of them in each square,
so the ground still holds the sensor's height, roll and pitch with a ninth of its points or so.
Left out altogether, the odometry of an OS-16 orchard (trunks and canopies hold little of the
height) rose and fell by 0.63 m. Thinned so, the OS-16 polytunnel's odometry kept within
0.15 m of the robot moving off and its ATE fell 4-6x; a VLP-32's, whose rings lie closer,
lost 15-37 % of its ATE in the orchard and greenhouse, so only a sparse sensor's ground is
thinned by default (``odometry.ground_thinning: auto``, ``slam_pr.scan.SPARSE_SCAN_POINTS``). On OS-16
orchards it is not always a gain: one lost 14 % of its ATE (0.043 -> 0.049 m) and 6 of 28 loops.
Measured in ``docs/benchmarks.md``, "Ground rings".
"""

from __future__ import annotations

import numpy as np

GROUND_BAND = 0.3  # m above the lowest return of its square that a return still counts as ground


def thinned_ground(points: np.ndarray, cell: float, band: float) -> np.ndarray:
    """(N,) bool: which of ``points`` ((N, 3), sensor frame) registration keeps. Every return
    but the ground is kept, and of the ground the first return in each ``cell`` metre square;
    the ground is the returns below the sensor within ``band`` metres of the lowest return of
    their square."""
    n = len(points)
    if n == 0:
        return np.ones(0, dtype=bool)
    keys = np.floor(points[:, :2] / cell).astype(np.int64)
    _, square = np.unique(keys, axis=0, return_inverse=True)
    square = square.reshape(-1)
    lowest = np.full(int(square.max()) + 1, np.inf)
    np.minimum.at(lowest, square, points[:, 2])
    ground = np.flatnonzero((points[:, 2] < lowest[square] + band) & (points[:, 2] < 0.0))
    keep = np.ones(n, dtype=bool)
    keep[ground] = False
    _, first = np.unique(square[ground], return_index=True)
    keep[ground[first]] = True
    return keep
