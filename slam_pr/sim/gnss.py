"""Simulated GNSS (sensor_msgs/NavSatFix): RTK-like (cm) or standalone (m) noise with a
time-correlated error, honest diagonal covariances in ENU, and the fix status a receiver reports.

A fix measures the antenna, at ``lever_arm`` in the LiDAR frame (default its origin), and is
stamped on a receiver clock ``clock_offset_s`` ahead of the LiDAR's (default 0): the two mounting
and timing errors that ``slam-pr map`` must be told of (``gnss.lever_arm_m``,
``gnss.time_offset_s``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_pr.sim.trajectory import Trajectory

# sensor_msgs/NavSatStatus
STATUS_FIX, STATUS_GBAS_FIX = 0, 2


@dataclass
class GnssFixes:
    """Fixes at ``stamps_ns`` (relative to the sequence start) in the world (ENU) frame."""

    stamps_ns: np.ndarray  # (M,) int64, as the receiver stamps them, relative to the sequence start
    enu: np.ndarray  # (M, 3) measured antenna position, m
    covariance: np.ndarray  # (M, 3, 3) reported, ENU, m^2
    status: np.ndarray  # (M,) int8


def _gauss_markov(rng: np.random.Generator, n: int, dt: float, sigma: float, tau: float) -> np.ndarray:
    """First-order Gauss-Markov process (3 axes), stationary std ``sigma``, correlation time ``tau``."""
    phi = np.exp(-dt / tau)
    out = np.empty((n, 3))
    out[0] = rng.normal(0, sigma, 3)
    drive = rng.normal(0, sigma * np.sqrt(1 - phi**2), (n, 3))
    for i in range(1, n):
        out[i] = phi * out[i - 1] + drive[i]
    return out


def simulate(trajectory: Trajectory, mode: str, rate_hz: float, rng: np.random.Generator,
             lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.0), clock_offset_s: float = 0.0) -> GnssFixes:
    """Fixes at ``rate_hz`` over the trajectory. ``mode``: 'rtk' or 'standalone'.

    RTK: 1.5 cm horizontal / 3 cm vertical white noise plus a 1 cm slow error, and short
    "float" episodes (a canopy hiding satellites) with decimetre errors and a larger reported
    covariance. Standalone: a metre-level error wandering over about a minute.
    """
    period_ns = int(round(1e9 / rate_hz))
    stamps = np.arange(0, int(trajectory.duration * 1e9), period_ns, dtype=np.int64)
    poses = trajectory.poses(stamps * 1e-9)
    truth = poses[:, :3, :3] @ np.asarray(lever_arm, dtype=np.float64) + poses[:, :3, 3]
    n, dt = len(stamps), period_ns * 1e-9
    if mode == "rtk":
        white = np.array([0.015, 0.015, 0.03])
        error = rng.normal(0, 1, (n, 3)) * white + _gauss_markov(rng, n, dt, 0.01, 30.0)
        sigma = np.tile(white * 1.5, (n, 1))
        status = np.full(n, STATUS_GBAS_FIX, dtype=np.int8)
        # Float episodes: about one 5-15 s episode per two minutes.
        t = 0.0
        while True:
            t += rng.exponential(120.0)
            if t >= trajectory.duration:
                break
            span = (stamps * 1e-9 >= t) & (stamps * 1e-9 < t + rng.uniform(5, 15))
            error[span] += _gauss_markov(rng, int(span.sum()) or 1, dt, 0.15, 5.0)[: span.sum()]
            sigma[span] = [0.25, 0.25, 0.5]
            status[span] = STATUS_FIX
    elif mode == "standalone":
        error = _gauss_markov(rng, n, dt, 1.2, 60.0) * [1, 1, 1.8] + rng.normal(0, 0.3, (n, 3))
        sigma = np.tile([1.5, 1.5, 3.0], (n, 1))
        status = np.full(n, STATUS_FIX, dtype=np.int8)
    else:
        raise ValueError(f"unknown GNSS mode {mode!r}")
    cov = np.zeros((n, 3, 3))
    cov[:, [0, 1, 2], [0, 1, 2]] = sigma**2
    reported = stamps + round(clock_offset_s * 1e9)
    return GnssFixes(stamps_ns=reported, enu=truth + error, covariance=cov, status=status)
