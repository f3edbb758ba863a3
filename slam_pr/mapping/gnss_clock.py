"""How far the GNSS clock is off the scans': the shift of the fixes' stamps that best fits the
odometry's path onto them.

A receiver stamping on its own clock (GPS time, a driver that stamps on arrival) can run seconds
off the LiDAR's. Every fix then lands on the keypose that was there ``speed x offset`` earlier or
later, and at a row end that is the next segment. Such an offset cannot be seen fix by fix. On a
straight row driven at constant speed a planar rigid fit absorbs it too, but not where the path
turns or the speed changes (a U-turn, a start from rest): there the shifted fixes leave the
odometry's shape. So the shift that minimises the residual of planar fits of the odometry onto
the fixes, window by window (so that drift over the run does not count), is the clock offset.

An antenna ahead of or behind the LiDAR whose lever arm is not set (``gnss.lever_arm_m``) looks
the same along the rows (a shift of its distance over the speed); only the turns tell the two
apart, so the warning names both.

Sign: ``gnss.time_offset_s`` is how far the GNSS clock runs **ahead** of the scans': a fix
stamped ``t`` was taken when the scans' clock read ``t - time_offset_s``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_pr.geometry import fit_yaw_translation

SEARCH_S = 30.0  # shifts tried, either side of the one applied (GPS time runs 18 s ahead of UTC)
STEP_S = 0.05
WINDOW_S = 60.0  # each window of fixes gets its own fit, so drift over the run does not count
MIN_WINDOW_FIXES = 10
MIN_WINDOW_SPREAD_M = 10.0  # a window whose fixes spread less fits any shift
MAX_SCAN_GAP_S = 0.5  # no odometry position is interpolated across a gap in the scans
# A shift is reported as disagreeing with the one applied when it lowers the residual this much:
MIN_SHIFT_S = 0.2
MIN_GAIN_RATIO = 1.5
MIN_GAIN_M = 0.05


@dataclass(frozen=True)
class ClockCheck:
    """The fit residual of the fixes shifted as applied, and at the best shift found."""

    applied_s: float  # gnss.time_offset_s the fixes were used with
    estimated_s: float  # the offset whose shift fits best (within applied_s +- SEARCH_S)
    rms_applied_m: float  # residual of the fits with the fixes as applied
    rms_estimated_m: float  # and shifted by the estimate
    fixes: int  # fixes in the fits
    at_search_edge: bool  # the best shift is the widest tried: the offset may be larger

    @property
    def disagrees(self) -> bool:
        """The fixes fit the odometry clearly better shifted than as applied."""
        return (abs(self.estimated_s - self.applied_s) >= MIN_SHIFT_S
                and self.rms_applied_m >= MIN_GAIN_RATIO * self.rms_estimated_m
                and self.rms_applied_m - self.rms_estimated_m >= MIN_GAIN_M)

    def warning(self, consequence: str) -> str | None:
        """What to tell the user when :attr:`disagrees` (``consequence``: what used the fixes as
        they were, and how), else None."""
        if not self.disagrees:
            return None
        beyond = f" (or more: the widest shift tried is {SEARCH_S:.0f} s)" if self.at_search_edge else ""
        used = "as stamped" if self.applied_s == 0 else f"with gnss.time_offset_s = {self.applied_s:g}"
        return (f"the GNSS stamps look {self.estimated_s:+.2f} s off the scans'{beyond}: the odometry fits the fixes "
                f"to {self.rms_estimated_m:.2f} m shifted so, {self.rms_applied_m:.2f} m {used}. {consequence}. Check "
                f"the clocks, and gnss.lever_arm_m (an antenna ahead of or behind the LiDAR, left out, looks like a "
                f"shift of its distance over the speed), or set gnss.time_offset_s: {self.estimated_s:.2f}")

    def to_dict(self) -> dict:
        return {"applied_s": self.applied_s, "estimated_s": round(self.estimated_s, 3),
                "rms_applied_m": round(self.rms_applied_m, 4), "rms_estimated_m": round(self.rms_estimated_m, 4),
                "fixes": self.fixes, "at_search_edge": self.at_search_edge, "disagrees": self.disagrees}


def check_clock(scan_ns: np.ndarray, antenna_xy: np.ndarray, fix_ns: np.ndarray, fix_xy: np.ndarray,
                applied_s: float = 0.0) -> ClockCheck | None:
    """Compare the GNSS clock with the scans': ``antenna_xy`` (N, 2) is the odometry's antenna
    position at each scan stamp ``scan_ns`` (N,, ascending), ``fix_xy`` (M, 2) the fixes (ENU)
    stamped ``fix_ns`` (M,) on the GNSS clock, used shifted by ``applied_s``.

    Each shift is scored on the fixes it finds odometry for (not past either end, nor across a
    gap in the scans); the best is then compared with the one applied on the fixes both find it
    for. None where no window of fixes has enough that spread enough to tell (a short run, an
    outage), at the applied shift."""
    t = (np.asarray(scan_ns, dtype=np.int64) - scan_ns[0]) / 1e9
    tf = (np.asarray(fix_ns, dtype=np.int64) - scan_ns[0]) / 1e9 - applied_s
    fix_xy = np.asarray(fix_xy, dtype=np.float64)[:, :2]
    finite = np.isfinite(fix_xy).all(axis=1)
    if not finite.any():
        return None
    tf, fix_xy = tf[finite], fix_xy[finite]
    windows = [w for w in _windows(tf) if _spread(fix_xy[w]) >= MIN_WINDOW_SPREAD_M]
    gaps = np.flatnonzero(np.diff(t) > MAX_SCAN_GAP_S)
    shifts = np.arange(-SEARCH_S, SEARCH_S + STEP_S / 2, STEP_S)
    zero = int(np.argmin(np.abs(shifts)))
    squared, used = _residuals(shifts, tf, fix_xy, windows, t, antenna_xy, gaps)
    if used[zero] == 0:
        return None
    rms = np.where(used >= 0.5 * used[zero], np.sqrt(squared / np.maximum(used, 1)), np.inf)
    best = int(np.argmin(rms))
    shift = shifts[best]
    if 0 < best < len(shifts) - 1 and np.isfinite(rms[best - 1:best + 2]).all():  # parabola through 3
        a, b, c = rms[best - 1:best + 2] ** 2
        if a - 2 * b + c > 0:
            shift += STEP_S * 0.5 * (a - c) / (a - 2 * b + c)
    # The two shifts compared on the fixes both find odometry for.
    pair = np.array([0.0, shifts[best]])
    squared, used = _residuals(pair, tf, fix_xy, windows, t, antenna_xy, gaps, common=True)
    rms_pair = np.sqrt(squared / np.maximum(used, 1))
    return ClockCheck(applied_s=float(applied_s), estimated_s=float(applied_s + shift),
                      rms_applied_m=float(rms_pair[0]), rms_estimated_m=float(rms_pair[1]), fixes=int(used[0]),
                      at_search_edge=best in (0, len(shifts) - 1))


def _residuals(shifts: np.ndarray, tf: np.ndarray, fix_xy: np.ndarray, windows: list[np.ndarray], t: np.ndarray,
               antenna_xy: np.ndarray, gaps: np.ndarray, common: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Per shift, the summed squared residual of the windows' planar fits of the odometry at
    each fix's time (its stamp less the shift) onto the fixes, and the fixes used: those with
    odometry around them (all shifts' at once with ``common``), in windows keeping enough."""
    squared, used = np.zeros(len(shifts)), np.zeros(len(shifts), dtype=np.int64)
    for idx in windows:
        q = tf[idx][None, :] - shifts[:, None]  # (shifts, fixes): when each fix was taken, per shift
        ok = (q >= t[0]) & (q <= t[-1])
        for g in gaps:
            ok &= (q <= t[g]) | (q >= t[g + 1])
        if common:
            ok &= ok.all(axis=0)
        ok &= ok.sum(axis=1, keepdims=True) >= MIN_WINDOW_FIXES
        src = np.stack([np.interp(q, t, antenna_xy[:, 0]), np.interp(q, t, antenna_xy[:, 1])], axis=-1)
        dst = np.broadcast_to(fix_xy[idx], src.shape)
        r, trans = fit_yaw_translation(src, dst, ok)
        moved = (src @ np.swapaxes(r, -1, -2)) + trans[:, None, :]
        squared += np.sum(ok * np.sum((moved - dst) ** 2, axis=-1), axis=-1)
        used += ok.sum(axis=1)
    return squared, used


def _spread(xy: np.ndarray) -> float:
    return float(np.linalg.norm(xy - xy[0], axis=1).max()) if len(xy) else 0.0


def _windows(tf: np.ndarray) -> list[np.ndarray]:
    """Indices of the fixes in consecutive windows of ``WINDOW_S`` (by stamp), those with at
    least ``MIN_WINDOW_FIXES``."""
    which = np.floor((tf - tf.min()) / WINDOW_S).astype(np.int64)
    return [sel for w in np.unique(which) if len(sel := np.flatnonzero(which == w)) >= MIN_WINDOW_FIXES]
