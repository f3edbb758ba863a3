"""The scan period of a stream of stamps, and the gaps in it.

Recorders drop messages under load (a LiDAR at 10 Hz writes 20-100 MB/s), ``--skip-bad`` skips
damaged ones, and drivers lose sweeps. A missing sweep matters twice: KISS-ICP predicts each
pose with the motion of one scan period, so after a gap its guess lags the robot by the distance
driven during it; and the odometry across a gap is an extrapolation, less certain than scan
matching. :class:`ScanClock` tells the mapping pipeline how many periods each scan follows its
predecessor by, so that odometry bridges the gap and the pose graph weighs it (see
``odometry.py`` and ``pose_graph.py``).

The rate may change within a bag: a driver reconfigured from 20 to 10 Hz, bags of two sessions
merged, or a recorder that keeps dropping every other message. ``rate_change_steps`` steps in a
row that agree with each other (within 10 %) but not with the period are a new period, not that
many gaps: the clock restarts from them, and the gaps it had counted among them are taken back.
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
    the last ``window`` steps, so stamp jitter and the gaps themselves do not move it; a run of
    ``rate_change_steps`` alike steps off the period replaces it (see the module docstring)."""

    def __init__(self, gap_factor: float = 1.5, window: int = 50, min_steps: int = 3,
                 rate_change_steps: int = 5) -> None:
        if gap_factor <= 1.0:
            raise ValueError(f"gap_factor must be > 1 (a step of more periods is a gap), got {gap_factor}")
        if rate_change_steps < 2:
            raise ValueError(f"rate_change_steps must be >= 2, got {rate_change_steps}")
        self.gap_factor, self.min_steps = gap_factor, min_steps
        self._steps: deque[int] = deque(maxlen=window)
        self._off: deque[tuple[int, float]] = deque(maxlen=rate_change_steps)  # (step ns, gap s) off the period
        self._last: int | None = None
        self._gaps: list[tuple[int, float]] = []  # (step ns, gap s) of every gap counted
        self.rate_changes = 0

    @property
    def gaps(self) -> int:
        """Steps longer than ``gap_factor`` periods."""
        return len(self._gaps)

    @property
    def missing_s(self) -> float:
        """Time in gaps beyond one period, summed."""
        return sum(gap_s for _, gap_s in self._gaps)

    @property
    def longest_gap_s(self) -> float:
        return max((dt for dt, _ in self._gaps), default=0) * 1e-9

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
        if 1.0 / self.gap_factor <= periods <= self.gap_factor:
            self._off.clear()
            return Step(1.0, 0.0)
        gap_s = dt * 1e-9 - period if periods > self.gap_factor else 0.0
        self._off.append((dt, gap_s))
        if self._rate_changed():
            return Step(1.0, 0.0)
        if not gap_s:
            return Step(1.0, 0.0)  # a short step (a faster rate starting, or a stray stamp)
        self._gaps.append((dt, gap_s))
        return Step(periods, gap_s)

    def _rate_changed(self) -> bool:
        """If the last steps off the period are a new period: restart from them, take back the
        gaps counted among them, and say so."""
        if len(self._off) < self._off.maxlen:
            return False
        steps = [dt for dt, _ in self._off]
        if max(steps) > 1.1 * min(steps):
            return False
        counted = sum(1 for _, gap_s in list(self._off)[:-1] if gap_s)  # the newest was not counted yet
        del self._gaps[len(self._gaps) - counted:]
        self._steps.clear()
        self._steps.extend(steps)
        self._off.clear()
        self.rate_changes += 1
        return True
