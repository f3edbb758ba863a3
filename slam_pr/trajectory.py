"""Poses along a trajectory between its stamps, and sweeps deskewed along it: for ``slam-pr
export`` (the loop-closed trajectory) and ``slam-pr map --odometry`` (another odometry's); and a
trajectory smoothed in time (``slam-pr map``'s last stage, and refinement's deskew)."""

from __future__ import annotations

import numpy as np

from slam_pr.geometry import invert, matrix_to_quat, quat_to_matrix, rotation_exp, rotation_log


class PoseInterpolator:
    """Poses between the stamps of a trajectory: slerp of the rotation, lerp of the translation.

    Times are float seconds relative to the first stamp (``stamps_ns[0]``); outside the stamps
    the first or last pair is extrapolated at its own rate. A single pose is held constant.
    """

    def __init__(self, stamps_ns: np.ndarray, poses: np.ndarray) -> None:
        self.stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
        self.poses = np.asarray(poses, dtype=np.float64)
        self.t = (self.stamps_ns - self.stamps_ns[0]) * 1e-9
        self.quats = matrix_to_quat(self.poses[:, :3, :3])

    def relative_time(self, stamp_ns: int, times: np.ndarray) -> np.ndarray:
        """Seconds since the first stamp of points at ``times`` s relative to ``stamp_ns``."""
        return (int(stamp_ns) - int(self.stamps_ns[0])) * 1e-9 + np.asarray(times, dtype=np.float64)

    def at_stamp(self, stamp_ns: int) -> np.ndarray:
        """(4, 4) pose at ``stamp_ns`` (integer nanoseconds)."""
        return self.at(self.relative_time(stamp_ns, np.zeros(1)))[0]

    def at(self, t: np.ndarray) -> np.ndarray:
        """(M, 4, 4) poses at the (M,) times ``t`` (seconds since the first stamp)."""
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        if len(self.t) == 1:
            return np.broadcast_to(self.poses[0], (len(t), 4, 4)).copy()
        hi = np.searchsorted(self.t, t, side="right").clip(1, len(self.t) - 1)
        lo = hi - 1
        s = (t - self.t[lo]) / (self.t[hi] - self.t[lo])
        q0, q1 = self.quats[lo], self.quats[hi].copy()
        dot = np.sum(q0 * q1, axis=1)
        q1[dot < 0] *= -1  # the shorter way round
        theta = np.arccos(np.clip(np.abs(dot), -1.0, 1.0))
        small = theta < 1e-6
        sin = np.where(small, 1.0, np.sin(theta))
        w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / sin)
        w1 = np.where(small, s, np.sin(s * theta) / sin)
        q = w0[:, None] * q0 + w1[:, None] * q1
        out = np.zeros((len(t), 4, 4))
        out[:, :3, :3] = quat_to_matrix(q)  # normalises
        p0, p1 = self.poses[lo, :3, 3], self.poses[hi, :3, 3]
        out[:, :3, 3] = p0 + s[:, None] * (p1 - p0)
        out[:, 3, 3] = 1.0
        return out


def deskew(points: np.ndarray, times: np.ndarray | None, stamp_ns: int, pose: np.ndarray,
           trajectory: PoseInterpolator) -> np.ndarray:
    """(N, 3) ``points`` measured at ``times`` (s relative to ``stamp_ns``) moved into the sensor
    frame at ``stamp_ns``, whose pose is ``pose``, along ``trajectory``. No times: unchanged."""
    points = np.asarray(points, dtype=np.float64)
    if times is None or len(points) == 0:
        return points.copy()
    unique, inverse = np.unique(np.asarray(times, dtype=np.float64), return_inverse=True)
    rel = invert(pose) @ trajectory.at(trajectory.relative_time(stamp_ns, unique))  # (M, 4, 4)
    r, t = rel[inverse, :3, :3], rel[inverse, :3, 3]
    return np.einsum("nij,nj->ni", r, points) + t


def deskew_scan(scan, pose: np.ndarray, trajectory: PoseInterpolator) -> np.ndarray:
    """(N, 4) float32 x y z intensity of a :class:`slam_pr.scan.Scan`'s finite points, deskewed
    into the frame at its stamp (whose pose is ``pose``) along ``trajectory``; a point whose time
    is not finite is taken at the stamp, and a scan without intensity gets 0."""
    finite = np.isfinite(scan.points).all(axis=1)
    times = None if scan.times is None else np.asarray(scan.times)[finite]
    if times is not None and not np.isfinite(times).all():
        times = np.where(np.isfinite(times), times, 0.0)
    xyz = deskew(scan.points[finite], times, scan.stamp_ns, pose, trajectory)
    intensity = np.zeros(len(xyz)) if scan.intensity is None else np.asarray(scan.intensity)[finite]
    return np.column_stack([xyz, intensity]).astype(np.float32)


def smoothed(stamps_ns: np.ndarray, poses: np.ndarray, half_width_s: float) -> np.ndarray:
    """Each pose replaced by a local quadratic fit in time (Savitzky-Golay) of the poses within
    ``half_width_s`` of it: positions, and rotations as rotation vectors about its own. A
    quadratic keeps the robot's rocking (below 2 Hz) that a moving average of that width would
    flatten, and removes jitter from one scan to the next."""
    if half_width_s <= 0.0 or len(poses) < 4:
        return poses.copy()
    t = (np.asarray(stamps_ns, dtype=np.int64) - int(stamps_ns[0])) * 1e-9
    lo = np.searchsorted(t, t - half_width_s, side="left")
    hi = np.searchsorted(t, t + half_width_s, side="right")
    out = poses.copy()
    for k in range(len(poses)):
        a, b = lo[k], hi[k]
        if b - a < 4:
            continue
        dt = t[a:b] - t[k]
        basis = np.stack([np.ones_like(dt), dt, dt * dt], axis=1)
        rotvec = rotation_log(np.einsum("ji,njk->nik", poses[k, :3, :3], poses[a:b, :3, :3]))
        values = np.concatenate([poses[a:b, :3, 3], rotvec], axis=1)
        coef, *_ = np.linalg.lstsq(basis, values, rcond=None)
        out[k, :3, 3] = coef[0, :3]
        out[k, :3, :3] = poses[k, :3, :3] @ rotation_exp(coef[0, 3:])
    return out
