"""Rigid-body helpers on 4x4 homogeneous matrices and (x, y, z, w) quaternions."""

from __future__ import annotations

import numpy as np


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w) -> (..., 3, 3) rotation matrices. Normalises q."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (x, y, z, w) with w >= 0."""
    r = np.asarray(r, dtype=np.float64)
    m = r.reshape(-1, 3, 3)
    q = np.empty((len(m), 4))
    tr = np.trace(m, axis1=1, axis2=2)
    # Shepperd's method: pick the largest of w, x, y, z to divide by, for stability.
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    best = np.argmax(cand, axis=1)
    for i in range(len(m)):
        a = m[i]
        if best[i] == 0:
            s = 2.0 * np.sqrt(1.0 + tr[i])
            q[i] = [(a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s, s / 4]
        elif best[i] == 1:
            s = 2.0 * np.sqrt(1.0 + a[0, 0] - a[1, 1] - a[2, 2])
            q[i] = [s / 4, (a[0, 1] + a[1, 0]) / s, (a[0, 2] + a[2, 0]) / s, (a[2, 1] - a[1, 2]) / s]
        elif best[i] == 2:
            s = 2.0 * np.sqrt(1.0 + a[1, 1] - a[0, 0] - a[2, 2])
            q[i] = [(a[0, 1] + a[1, 0]) / s, s / 4, (a[1, 2] + a[2, 1]) / s, (a[0, 2] - a[2, 0]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + a[2, 2] - a[0, 0] - a[1, 1])
            q[i] = [(a[0, 2] + a[2, 0]) / s, (a[1, 2] + a[2, 1]) / s, s / 4, (a[1, 0] - a[0, 1]) / s]
    q[q[:, 3] < 0] *= -1
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(r.shape[:-2] + (4,))


def pose_matrix(translation: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(..., 3) translations and (..., 3, 3) rotations -> (..., 4, 4) poses."""
    translation = np.asarray(translation, dtype=np.float64)
    out = np.zeros(translation.shape[:-1] + (4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def turn_z(angle: float) -> np.ndarray:
    """(4, 4) rotation by ``angle`` radians about z, no translation."""
    c, s = np.cos(angle), np.sin(angle)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    return out


def rpy_to_matrix(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Z-Y-X (yaw, then pitch, then roll) Euler angles in radians -> (..., 3, 3) rotations."""
    roll, pitch, yaw = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (roll, pitch, yaw)))
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    r = np.empty(roll.shape + (3, 3))
    r[..., 0, 0] = cy * cp
    r[..., 0, 1] = cy * sp * sr - sy * cr
    r[..., 0, 2] = cy * sp * cr + sy * sr
    r[..., 1, 0] = sy * cp
    r[..., 1, 1] = sy * sp * sr + cy * cr
    r[..., 1, 2] = sy * sp * cr - cy * sr
    r[..., 2, 0] = -sp
    r[..., 2, 1] = cp * sr
    r[..., 2, 2] = cp * cr
    return r


def invert(pose: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms."""
    pose = np.asarray(pose, dtype=np.float64)
    rt = np.swapaxes(pose[..., :3, :3], -1, -2)
    return pose_matrix(-(rt @ pose[..., :3, 3, None])[..., 0], rt)


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 pose to (N, 3) points."""
    return points @ pose[:3, :3].T + pose[:3, 3]


def rotation_angle_deg(r: np.ndarray) -> float:
    """Angle in degrees of the 3x3 rotation ``r`` (0 to 180)."""
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


def rotation_log(r: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors (axis times angle) of the (..., 3, 3) rotations ``r``, angles
    below 180 degrees."""
    r = np.asarray(r, dtype=np.float64)
    skew = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], axis=-1)
    angle = np.arccos(np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0))
    sin = np.sin(angle)
    scale = np.where(sin > 1e-9, angle / (2.0 * np.where(sin > 1e-9, sin, 1.0)), 0.5)  # 0.5: the small-angle limit
    return skew * scale[..., None]


def rotation_exp(v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations of the (..., 3) rotation vectors ``v`` (Rodrigues)."""
    v = np.asarray(v, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1)
    k = np.zeros(v.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    small = angle < 1e-9
    safe = np.where(small, 1.0, angle)
    a = np.where(small, 1.0, np.sin(safe) / safe)[..., None, None]
    b = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe**2)[..., None, None]
    return np.eye(3) + a * k + b * (k @ k)


def fit_yaw_translation(src: np.ndarray, dst: np.ndarray,
                        weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The planar rigid fit (a turn about z and a shift) of points ``src`` onto ``dst``, both
    (..., M, 2): rotations (..., 2, 2) and translations (..., 2) minimising
    ``sum w |R src + t - dst|^2`` over the M points (``weights`` (..., M), default 1), batched
    over the leading axes."""
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    w = np.ones(src.shape[:-1]) if weights is None else np.broadcast_to(np.asarray(weights, np.float64), src.shape[:-1])
    total = np.maximum(w.sum(axis=-1, keepdims=True), 1e-300)
    src_mean, dst_mean = (np.sum(w[..., None] * p, axis=-2) / total for p in (src, dst))
    sc, dc = src - src_mean[..., None, :], dst - dst_mean[..., None, :]
    cross = np.sum(w * (sc[..., 0] * dc[..., 1] - sc[..., 1] * dc[..., 0]), axis=-1)
    yaw = np.arctan2(cross, np.sum(w[..., None] * sc * dc, axis=(-1, -2)))
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)
    return r, dst_mean - (r @ src_mean[..., None])[..., 0]


def spread(xy: np.ndarray) -> float:
    """How far the (M, D) points reach from the first, metres (0 for none)."""
    xy = np.asarray(xy, dtype=np.float64)
    return float(np.linalg.norm(xy - xy[0], axis=1).max()) if len(xy) else 0.0

