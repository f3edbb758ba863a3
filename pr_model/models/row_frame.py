"""The row frame of a cloud, and the fixed per-point features SPVSoAP3D pools in it beside its
learned ones (``positional=True``; not in the paper).

The row frame: x along the principal horizontal axis of the cloud (the eigenvector of the
largest eigenvalue of the mean of (x, y)(x, y)^T about the sensor), y across it, z as given. In
a row the principal axis runs along the row, so a revisit driven the other way finds the same
axis, turned by 180 degrees. The model turns each cloud into this frame (:func:`to_row_frame`)
before its backbone sees it, and gives each point Gaussian bumps (each 0.53 x its spacing wide)
on:

- x and y, ``AXIS_BINS`` centres each from -max_range to +max_range;
- the height z, ``HEIGHT_BINS`` centres over ``heights``;
- the 2-D range, ``RANGE_BINS`` centres from 0 to max_range.

Their mean outer product holds three projections of the cloud in that frame: from above
(x by y), from the side (x by z) and along the row (y by z), with a radial profile of heights.
An eigenvector's sign is arbitrary, and a revisit the other way turns the frame by 180 degrees;
both send (x, y) to (-x, -y). The model therefore describes each cloud together with its own
half-turned copy, backbone included (:class:`pr_model.models.spvsoap3d.SPVSoAP3D`), so F-bar does
not change when the cloud turns about z, by any angle. A mirror image (y to -y alone) is not such
a turn, so rows on either side of the site stay apart. Where the two horizontal eigenvalues are
close (turns in the headland, an open field) the axis is ill-defined, and descriptors of the same
place can differ.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

AXIS_BINS = 24
"""Bumps on each of x and y (2 x 24: one every 3.5 m over +-40 m)."""
HEIGHT_BINS = 8
RANGE_BINS = 8
WIDTH = 2 * AXIS_BINS + HEIGHT_BINS + RANGE_BINS
"""Fixed features per point (64)."""


def row_axis(points: np.ndarray) -> np.ndarray:
    """(2,) unit vector along the principal horizontal axis of ``points`` (sign arbitrary)."""
    xy = np.asarray(points, np.float64)[:, :2]
    _, vectors = np.linalg.eigh(xy.T @ xy / max(len(xy), 1))
    return vectors[:, 1]


def _bumps(value: np.ndarray, lo: float, hi: float, bins: int) -> np.ndarray:
    centres = np.linspace(lo, hi, bins)
    sigma = 0.53 * (hi - lo) / (bins - 1)
    out = np.exp(-0.5 * ((value[:, None] - centres) / sigma) ** 2)
    # Far tails as exact zeros: in float32 they would be subnormal numbers, which made pooling
    # them (F^T F) 40 times slower than the backbone's own features.
    out[out < 1e-6] = 0.0
    return out


def to_row_frame(points: np.ndarray) -> np.ndarray:
    """``points`` (N, >=3, float32) turned about z into their row frame: x along
    :func:`row_axis`, y across it; other columns kept."""
    out = np.array(points, np.float32)
    ax = row_axis(out)
    xy = out[:, :2].astype(np.float64)
    out[:, 0] = xy @ ax
    out[:, 1] = xy @ np.array([-ax[1], ax[0]])
    return out


def row_frame_features(points: np.ndarray, max_range: float, heights: Sequence[float]) -> np.ndarray:
    """(N, WIDTH) float32 features of ``points`` (N, >=3, already in the row frame: see
    :func:`to_row_frame`): bumps on x and y, on z over ``heights`` (low, high) and on the 2-D
    range, in that order."""
    pts = np.asarray(points, np.float64)
    return np.concatenate([
        _bumps(pts[:, 0], -max_range, max_range, AXIS_BINS),
        _bumps(pts[:, 1], -max_range, max_range, AXIS_BINS),
        _bumps(pts[:, 2], heights[0], heights[1], HEIGHT_BINS),
        _bumps(np.hypot(pts[:, 0], pts[:, 1]), 0.0, max_range, RANGE_BINS),
    ], axis=1).astype(np.float32)
