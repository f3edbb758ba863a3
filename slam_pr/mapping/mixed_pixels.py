"""Mixed pixels: returns that hang in the air between a leaf's edge and what lies behind it.

A beam whose footprint straddles a leaf's edge reports a range anywhere between the leaf and the
background. In foliage such points form a fog along the beams, drawn from the sensor rather than
fixed in the world, and KISS-ICP's correspondences with it hold the estimate back: with 60 % of
the leaf returns mixed (the simulator's ``sensor.mixed_pixels``), plain odometry of the default
orchard ends 7 % of its path off and its ATE is 3.4 m over one lap.

A mixed pixel differs in range from its neighbours in the scan: the beams beside it hit the leaf
or the background, not a point in between. So a return is flagged when every neighbour it has
along its scan line (the returns beside it in azimuth at the same elevation) lies farther from it
in range than ``odometry.mixed_pixel_gap`` times its range (and at least
``odometry.mixed_pixel_min_gap`` metres): the shadow-point test (a neighbour seen almost along
the beam) put as a range ratio. Scan lines are found from the points alone (the gaps in their
elevations, ``LINE_GAP_DEG``; each line sorted by azimuth), so no ring field is needed. A
neighbour more than ``MAX_AZIMUTH_GAP_DEG`` away in azimuth is no neighbour, and a return with
none is kept. The flagged returns are left out of KISS-ICP's registration and its local map, and
so of the clouds loops are verified on and ``map.ply`` (``submaps.py``); the descriptors keep
every return. Canopy returns scattered in depth are flagged too (22-34 % of all returns in the
simulated worlds without mixed pixels), which is why the odometry does not use this by default
(docs/mapping.md, stage 1).
"""

from __future__ import annotations

import numpy as np

# Elevations binned this finely: a run of occupied bins is one scan line, an empty bin separates
# two. A beam's returns share its elevation (to 0.01 deg in the real HDL-32E scans of
# shared/realdata), and beams are 0.33 deg or more apart on the sensors simulated.
LINE_GAP_DEG = 0.05
MAX_AZIMUTH_GAP_DEG = 1.0  # farther apart in azimuth than this, two returns are not neighbours


def mixed_pixels(points: np.ndarray, range_gap: float, min_gap: float) -> np.ndarray:
    """(N,) bool: which of ``points`` ((N, 3), sensor frame as measured) are isolated in range
    from every scan-line neighbour they have: farther from each than ``range_gap`` times their
    range and ``min_gap`` metres (see the module docstring)."""
    n = len(points)
    if n < 2:
        return np.zeros(n, dtype=bool)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    horizontal = np.hypot(x, y)
    ranges = np.hypot(horizontal, z)
    azimuth = np.arctan2(y, x)
    # Elevation in bins of LINE_GAP_DEG; a run of occupied bins is one scan line.
    cell = np.floor(np.arctan2(z, horizontal) / np.radians(LINE_GAP_DEG)).astype(np.int64)
    cell -= cell.min()
    occupied = np.bincount(cell) > 0
    line = np.cumsum(occupied & ~np.r_[False, occupied[:-1]])[cell]
    order = np.argsort(line * 8.0 + azimuth)  # by scan line, then azimuth (a span under 8 rad)
    r, a, b = ranges[order], azimuth[order], line[order]
    adjacent = (b[1:] == b[:-1]) & (a[1:] - a[:-1] <= np.radians(MAX_AZIMUTH_GAP_DEG))
    step = np.abs(r[1:] - r[:-1])
    tolerance = np.maximum(min_gap, range_gap * r)
    # Per return: whether its left / right neighbour exists, and whether it is near in range.
    has_left, has_right = np.r_[False, adjacent], np.r_[adjacent, False]
    near_left = has_left & (np.r_[np.inf, step] <= tolerance)
    near_right = has_right & (np.r_[step, np.inf] <= tolerance)
    flagged = (has_left | has_right) & ~near_left & ~near_right
    out = np.empty(n, dtype=bool)
    out[order] = flagged
    return out
