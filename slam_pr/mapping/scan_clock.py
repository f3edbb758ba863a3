"""The scan period of a stream of stamps, and the gaps in it.

Recorders drop messages under load (a LiDAR at 10 Hz writes 20-100 MB/s), ``--skip-bad`` skips
damaged ones, and drivers lose sweeps. A missing sweep matters twice: KISS-ICP predicts each
pose with the motion of one scan period, so after a gap its guess lags the robot by the distance
driven during it; and the odometry across a gap is an extrapolation, less certain than scan
matching. :class:`ScanClock` tells the mapping pipeline how many periods each scan follows its
predecessor by, so that odometry bridges the gap and the pose graph weighs it (see
``odometry.py`` and ``pose_graph.py``).
"""

from __future__ import annotations

from collections import deque
from typing import NamedTuple

import numpy as np


class Step(NamedTuple):
    """What :meth:`ScanClock.step` found before a scan."""

    periods: float  # scan periods since the previous scan: 1.0 unless a gap (about k + 1 after k missing)
    gap_s: float  # seconds missing beyond one period: 0.0 unless a gap


class ScanClock:
    """``step(stamp_ns)`` tells how many scan periods lie between this stamp and the last when
    that is more than ``gap_factor``, and the seconds missing; otherwise, and while the period is
    not yet known (the first ``min_steps`` steps), 1 period and 0 s. The period is the median of
    the last ``window`` steps, so stamp jitter and the gaps themselves do not move it."""

    def __init__(self, gap_factor: float = 1.5, window: int = 50, min_steps: int = 3) -> None:
        if gap_factor <= 1.0:
            raise ValueError(f"gap_factor must be > 1 (a step of more periods is a gap), got {gap_factor}")
        self.gap_factor, self.min_steps = gap_factor, min_steps
        self._steps: deque[int] = deque(maxlen=window)
        self._last: int | None = None
        self.gaps = 0  # steps longer than gap_factor periods
        self.missing_s = 0.0  # time in gaps beyond one period, summed
        self.longest_gap_s = 0.0

    @property
    def period_s(self) -> float | None:
        """The median step so far, seconds; None before ``min_steps`` steps."""
        return float(np.median(self._steps)) * 1e-9 if len(self._steps) >= self.min_steps else None

    def step(self, stamp_ns: int) -> Step:
        stamp_ns = int(stamp_ns)
        last, self._last = self._last, stamp_ns
        if last is None:
            return Step(1.0, 0.0)
        dt = stamp_ns - last
        period = self.period_s
        self._steps.append(dt)
        if period is None or period <= 0.0:
            return Step(1.0, 0.0)
        periods = dt * 1e-9 / period
        if periods <= self.gap_factor:
            return Step(1.0, 0.0)
        gap_s = dt * 1e-9 - period
        self.gaps += 1
        self.missing_s += gap_s
        self.longest_gap_s = max(self.longest_gap_s, dt * 1e-9)
        return Step(periods, gap_s)
