"""Whether the GNSS fixes fit the odometry as configured: the receiver's clock offset and the
antenna's horizontal lever arm that fit the odometry's path best onto the fixes.

A receiver stamping on its own clock (GPS time, a driver that stamps on arrival) can run seconds
off the LiDAR's, and an antenna is rarely at the LiDAR's origin. Either makes every fix land
beside its keypose (``speed x offset`` along the path, or the lever arm turned with the robot),
which at a row end is the next segment, and neither shows fix by fix. Along a straight row at
constant speed a planar rigid fit absorbs an offset, and a forward lever arm looks like an offset
of its length over the speed; the turns and the speed changes (a U-turn, a start from rest) tell
all three apart. So:

1. The fixes' stamps are shifted by -30 to +30 s (GPS time runs 18 s ahead of UTC) around
   ``gnss.time_offset_s``, with the lever arm as configured; each shift is scored by the
   residual of planar (yaw-plus-translation) fits of the antenna's odometry path onto the
   fixes, one fit per 60 s window so that drift over the run does not count.
2. Around the best shift (+-5 s), the horizontal lever arm is estimated with each shift as well:
   for a shift, the windows' fits and the lever arm (least squares given the fits' rotations)
   alternate a few times.
3. The best shift and lever arm are compared with the configured ones on the fixes both find
   odometry for. Where they fit clearly better, the check :attr:`GnssCheck.disagrees`.

Sign: ``gnss.time_offset_s`` is how far the GNSS clock runs **ahead** of the scans': a fix
stamped ``t`` was taken when the scans' clock read ``t - time_offset_s``. The lever arm is the
antenna's position in the LiDAR frame; its height cannot be told from planar fits and is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_pr.geometry import fit_yaw_translation, spread

SEARCH_S = 30.0  # shifts tried, either side of the one applied (GPS time runs 18 s ahead of UTC)
LEVER_SEARCH_S = 5.0  # shifts tried with a free lever arm, either side of the best with the configured one
STEP_S = 0.05
LEVER_ITERATIONS = 5  # alternations of the windows' fits and the lever arm
WINDOW_S = 60.0  # each window of fixes gets its own fit, so drift over the run does not count
MIN_WINDOW_FIXES = 10
MIN_WINDOW_SPREAD_M = 10.0  # a window whose fixes spread less fits any shift
MAX_SCAN_GAP_S = 0.5  # no odometry position is interpolated across a gap in the scans
# The estimate disagrees with the configuration when it differs by this much and fits this much better:
MIN_SHIFT_S = 0.2
MIN_LEVER_M = 0.2
MIN_GAIN_RATIO = 1.5
MIN_GAIN_M = 0.05


@dataclass(frozen=True)
class GnssCheck:
    """The fit residual of the fixes as configured, and with the best clock offset and lever arm."""

    applied_s: float  # gnss.time_offset_s the fixes were used with
    applied_lever_m: tuple[float, float, float]  # gnss.lever_arm_m
    estimated_s: float  # the offset that fits best
    estimated_lever_m: tuple[float, float, float]  # the lever arm that fits best (height as configured)
    rms_applied_m: float  # residual of the fits as configured
    rms_estimated_m: float  # and as estimated
    fixes: int  # fixes in the comparison
    at_search_edge: bool  # the best shift is the widest tried: the offset may be larger

    @property
    def clock_differs(self) -> bool:
        return abs(self.estimated_s - self.applied_s) >= MIN_SHIFT_S

    @property
    def lever_differs(self) -> bool:
        return float(np.hypot(*np.subtract(self.estimated_lever_m[:2], self.applied_lever_m[:2]))) >= MIN_LEVER_M

    @property
    def disagrees(self) -> bool:
        """The fixes fit the odometry clearly better with another clock offset or lever arm."""
        return ((self.clock_differs or self.lever_differs)
                and self.rms_applied_m >= MIN_GAIN_RATIO * self.rms_estimated_m
                and self.rms_applied_m - self.rms_estimated_m >= MIN_GAIN_M)

    def warning(self, consequence: str) -> str | None:
        """What to tell the user when :attr:`disagrees` (``consequence``: what used the fixes as
        they were, and how), else None."""
        if not self.disagrees:
            return None
        found, settings = [], []
        if self.clock_differs:
            beyond = f" (or more: the widest shift tried is {SEARCH_S:.0f} s)" if self.at_search_edge else ""
            found.append(f"stamps {self.estimated_s:+.2f} s off the scans'{beyond}")
            settings.append(f"gnss.time_offset_s: {self.estimated_s:.2f}")
        if self.lever_differs:
            x, y, z = self.estimated_lever_m
            found.append(f"the antenna at x {x:+.2f} m, y {y:+.2f} m from the LiDAR (its frame, horizontally)")
            settings.append(f"gnss.lever_arm_m: [{x:.2f}, {y:.2f}, {z:g}]")
        return (f"the odometry fits the GNSS fixes to {self.rms_estimated_m:.2f} m with their {' and '.join(found)}, "
                f"against {self.rms_applied_m:.2f} m as configured (gnss.time_offset_s {self.applied_s:g}, "
                f"gnss.lever_arm_m {list(self.applied_lever_m)}). {consequence}. Check the clocks and the antenna's "
                f"mounting, or set {' and '.join(settings)}")

    def to_dict(self) -> dict:
        return {"applied_s": self.applied_s, "applied_lever_m": list(self.applied_lever_m),
                "estimated_s": round(self.estimated_s, 3),
                "estimated_lever_m": [round(v, 3) for v in self.estimated_lever_m],
                "rms_applied_m": round(self.rms_applied_m, 4), "rms_estimated_m": round(self.rms_estimated_m, 4),
                "fixes": self.fixes, "at_search_edge": self.at_search_edge, "disagrees": self.disagrees}


@dataclass
class _Problem:
    """The odometry (time from the first scan, xy, unwrapped yaw) and the fixes (time on the
    scans' clock as applied, ENU xy) in the windows that spread enough."""

    t: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    gaps: np.ndarray
    tf: np.ndarray
    fix_xy: np.ndarray
    windows: list[np.ndarray]

    def at(self, idx: np.ndarray, shifts: np.ndarray):
        """For the fixes ``idx`` and each of ``shifts``: which have odometry around them
        (shifts, m), and its position (shifts, m, 2) and heading rotation (shifts, m, 2, 2)."""
        q = self.tf[idx][None, :] - shifts[:, None]  # when each fix was taken, per shift
        ok = (q >= self.t[0]) & (q <= self.t[-1])
        for g in self.gaps:
            ok &= (q <= self.t[g]) | (q >= self.t[g + 1])
        p = np.stack([np.interp(q, self.t, self.xy[:, 0]), np.interp(q, self.t, self.xy[:, 1])], axis=-1)
        a = np.interp(q, self.t, self.yaw)
        c, s = np.cos(a), np.sin(a)
        return ok, p, np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)

    def fit(self, shifts: np.ndarray, levers: np.ndarray, free: bool = False, common: bool = False):
        """Per shift (with its lever arm, (shifts, 2)): the summed squared residual of the
        windows' fits, the fixes used, and the lever arms (estimated where ``free``). Fixes are
        used where they have odometry around them (at every shift at once with ``common``), in
        windows keeping ``MIN_WINDOW_FIXES``."""
        levers = np.array(levers, dtype=np.float64)
        for last in [False] * (LEVER_ITERATIONS if free else 0) + [True]:
            squared, used = np.zeros(len(shifts)), np.zeros(len(shifts), dtype=np.int64)
            lever_sum = np.zeros((len(shifts), 2))
            for idx in self.windows:
                ok, p, turn = self.at(idx, shifts)
                if common:
                    ok &= ok.all(axis=0)
                ok &= ok.sum(axis=1, keepdims=True) >= MIN_WINDOW_FIXES
                src = p + (turn @ levers[:, None, :, None])[..., 0]  # the antenna
                dst = np.broadcast_to(self.fix_xy[idx], src.shape)
                r, trans = fit_yaw_translation(src, dst, ok)
                moved = (src @ np.swapaxes(r, -1, -2)) + trans[:, None, :]
                squared += np.sum(ok * np.sum((moved - dst) ** 2, axis=-1), axis=-1)
                used += ok.sum(axis=1)
                if not last:  # the lever arm that fits these rotations: mean of turn^T (r^T (dst - trans) - p)
                    back = ((dst - trans[:, None, :]) @ r) - p
                    lever_sum += np.sum(ok[..., None] * (np.swapaxes(turn, -1, -2) @ back[..., None])[..., 0], axis=1)
            if not last:
                levers = np.where(used[:, None] > 0, lever_sum / np.maximum(used, 1)[:, None], levers)
        return squared, used, levers


def check_gnss(scan_ns: np.ndarray, odometry: np.ndarray, fix_ns: np.ndarray, fix_xy: np.ndarray,
               applied_s: float = 0.0, lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> GnssCheck | None:
    """Compare the GNSS fixes with the odometry: ``odometry`` (N, 4, 4) are the LiDAR's poses at
    the scan stamps ``scan_ns`` (N,, ascending), ``fix_xy`` (M, 2) the fixes (ENU) stamped
    ``fix_ns`` (M,) on the GNSS clock, configured with ``applied_s`` (``gnss.time_offset_s``)
    and ``lever_arm`` (``gnss.lever_arm_m``). None where no window of fixes has enough that
    spread enough to tell (a short run, an outage)."""
    scan_ns = np.asarray(scan_ns, dtype=np.int64)
    fix_xy = np.asarray(fix_xy, dtype=np.float64)[:, :2]
    finite = np.isfinite(fix_xy).all(axis=1)
    if len(scan_ns) < 2 or not finite.any():
        return None
    t = (scan_ns - scan_ns[0]) / 1e9
    tf = ((np.asarray(fix_ns, dtype=np.int64) - scan_ns[0]) / 1e9 - applied_s)[finite]
    fix_xy = fix_xy[finite]
    windows = [w for w in _windows(tf) if spread(fix_xy[w]) >= MIN_WINDOW_SPREAD_M]
    odometry = np.asarray(odometry, dtype=np.float64)
    problem = _Problem(t, odometry[:, :2, 3], np.unwrap(np.arctan2(odometry[:, 1, 0], odometry[:, 0, 0])),
                       np.flatnonzero(np.diff(t) > MAX_SCAN_GAP_S), tf, fix_xy, windows)
    configured = np.array(lever_arm, dtype=np.float64)[:2]

    shifts = np.arange(-SEARCH_S, SEARCH_S + STEP_S / 2, STEP_S)
    squared, used, _ = problem.fit(shifts, np.tile(configured, (len(shifts), 1)))
    zero = int(np.argmin(np.abs(shifts)))
    if used[zero] == 0:
        return None
    best = _best(squared, used, used[zero])
    at_edge = best in (0, len(shifts) - 1)

    near = shifts[best] + np.arange(-LEVER_SEARCH_S, LEVER_SEARCH_S + STEP_S / 2, STEP_S)
    near = near[np.abs(near) <= SEARCH_S + 1e-9]
    squared, used, levers = problem.fit(near, np.tile(configured, (len(near), 1)), free=True)
    best = _best(squared, used, used.max())
    shift, lever = _refined(near, squared / np.maximum(used, 1), best), levers[best]

    pair = np.array([0.0, shift])
    squared, used, _ = problem.fit(pair, np.stack([configured, lever]), common=True)
    rms = np.sqrt(squared / np.maximum(used, 1))
    lever_m = (float(lever[0]), float(lever[1]), float(lever_arm[2]))
    return GnssCheck(applied_s=float(applied_s), applied_lever_m=tuple(float(v) for v in lever_arm),
                     estimated_s=float(applied_s + shift), estimated_lever_m=lever_m, rms_applied_m=float(rms[0]),
                     rms_estimated_m=float(rms[1]), fixes=int(used[0]), at_search_edge=at_edge)


def _best(squared: np.ndarray, used: np.ndarray, reference: int) -> int:
    """The shift of least mean squared residual among those that use at least half the fixes
    ``reference`` uses (one that pushes most fixes out of the run must not win on the rest)."""
    return int(np.argmin(np.where(used >= 0.5 * reference, squared / np.maximum(used, 1), np.inf)))


def _refined(shifts: np.ndarray, mean_squared: np.ndarray, best: int) -> float:
    """The best shift refined by the parabola through it and its neighbours."""
    if 0 < best < len(shifts) - 1:
        a, b, c = mean_squared[best - 1:best + 2]
        if np.isfinite([a, b, c]).all() and a - 2 * b + c > 0:
            return float(shifts[best] + STEP_S * 0.5 * (a - c) / (a - 2 * b + c))
    return float(shifts[best])


def _windows(tf: np.ndarray) -> list[np.ndarray]:
    """Indices of the fixes in consecutive windows of ``WINDOW_S`` (by stamp), those with at
    least ``MIN_WINDOW_FIXES``."""
    which = np.floor((tf - tf.min()) / WINDOW_S).astype(np.int64)
    return [sel for w in np.unique(which) if len(sel := np.flatnonzero(which == w)) >= MIN_WINDOW_FIXES]
