"""GNSS fixes in a local East-North-Up frame, through pymap3d (WGS84).

The local frame is ENU at a :class:`GeodeticDatum`: origin at the datum, x east, y north, z up
along the ellipsoid normal, metres. It is what the rest of slam-pr calls the ``enu`` frame.

No UTM: pymap3d 3.2 has no UTM projection and no other installed dependency provides one, so
HORTO-style ``gps.txt`` files written by slam-pr hold ENU metres of a datum the writer records,
not UTM as the published dataset does. Over an orchard (a few hundred metres) ENU and UTM differ
by a rotation (meridian convergence) and a scale below 0.1 %, so neither frame is better for SLAM.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d

# sensor_msgs/NavSatFix position_covariance_type
COVARIANCE_TYPE_UNKNOWN = 0
COVARIANCE_TYPE_APPROXIMATED = 1
COVARIANCE_TYPE_DIAGONAL_KNOWN = 2
COVARIANCE_TYPE_KNOWN = 3

GPS_TXT_GAP_NS = 500_000_000  # a scan's position in a gps.txt is from fixes at most this far from it in time


@dataclass(frozen=True)
class GeodeticDatum:
    """Origin of the local ENU frame: latitude and longitude in degrees, WGS84 altitude in metres."""

    lat: float
    lon: float
    alt: float = 0.0

    def to_dict(self) -> dict[str, float]:
        return {"lat": self.lat, "lon": self.lon, "alt": self.alt}


def geodetic_to_enu(
    lat: np.ndarray | float, lon: np.ndarray | float, alt: np.ndarray | float, datum: GeodeticDatum
) -> np.ndarray:
    """(N, 3) ENU metres of WGS84 fixes (degrees, degrees, metres) relative to ``datum``."""
    lat, lon, alt = (np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (lat, lon, alt))
    e, n, u = pymap3d.geodetic2enu(lat, lon, alt, datum.lat, datum.lon, datum.alt, deg=True)
    return np.stack(np.broadcast_arrays(e, n, u), axis=-1).reshape(-1, 3)


def enu_to_geodetic(enu: np.ndarray, datum: GeodeticDatum) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """WGS84 (lat deg, lon deg, alt m), each (N,), of (N, 3) ENU metres relative to ``datum``."""
    enu = np.asarray(enu, dtype=np.float64).reshape(-1, 3)
    lat, lon, alt = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2], datum.lat, datum.lon, datum.alt, deg=True)
    return np.asarray(lat), np.asarray(lon), np.asarray(alt)


def navsatfix_covariance_enu(position_covariance: np.ndarray, covariance_type: int) -> np.ndarray | None:
    """(3, 3) ENU covariance (m^2) of a ``sensor_msgs/NavSatFix``, or None when unknown.

    ROS defines ``position_covariance`` "relative to a tangential plane through the reported
    position. The components are East, North, and Up (ENU), in row-major order", so it is
    returned unchanged rather than rotated into the datum's ENU. The two tangent planes differ by
    the angle the fix subtends at the Earth's centre, 0.009 degrees per km, which is far below
    what the receiver's covariance can express. For ``DIAGONAL_KNOWN`` only the diagonal is kept,
    as the type promises nothing about the rest.
    """
    if covariance_type == COVARIANCE_TYPE_UNKNOWN:
        return None
    cov = np.asarray(position_covariance, dtype=np.float64).reshape(3, 3)
    if covariance_type == COVARIANCE_TYPE_DIAGONAL_KNOWN:
        cov = np.diag(np.diag(cov))
    elif covariance_type not in (COVARIANCE_TYPE_APPROXIMATED, COVARIANCE_TYPE_KNOWN):
        raise ValueError(f"unknown NavSatFix position_covariance_type {covariance_type} (NavSatFix defines 0-3)")
    if not np.all(np.isfinite(cov)) or np.any(np.diag(cov) < 0):
        raise ValueError("NavSatFix covariance has a non-finite or negative variance")
    return 0.5 * (cov + cov.T)  # receivers print rounded values; keep the matrix symmetric


def horizontal_sigma(covariance: np.ndarray | None) -> float | None:
    """A fix's horizontal standard deviation (m): the square root of the largest eigenvalue of
    its east-north covariance block, the sigma along the worst horizontal direction; None for
    an unknown covariance."""
    if covariance is None:
        return None
    return float(np.sqrt(max(np.linalg.eigvalsh(np.asarray(covariance, dtype=np.float64)[:2, :2])[-1], 0.0)))


def nearest_stamp(sorted_ns: np.ndarray, stamps_ns: np.ndarray) -> np.ndarray:
    """Index into ``sorted_ns`` (ascending, not empty) of the stamp nearest each of
    ``stamps_ns``; of two equally near, the earlier."""
    after = np.searchsorted(sorted_ns, stamps_ns).clip(0, len(sorted_ns) - 1)
    before = (after - 1).clip(0)
    return np.where(np.abs(sorted_ns[before] - stamps_ns) <= np.abs(sorted_ns[after] - stamps_ns), before, after)


def positions_at(fix_ns: np.ndarray, enu: np.ndarray, stamps_ns: np.ndarray, max_gap_ns: int) -> np.ndarray:
    """(M, 3) positions of fixes ((N,) ascending stamps, (N, 3) ``enu``) at each of ``stamps_ns``:
    interpolated between the two fixes around a stamp where they are at most ``max_gap_ns``
    apart (the nearest of 5 Hz fixes may be 0.1 s, 13 cm at 1.3 m/s, from a 10 Hz scan), else the
    nearest fix; NaN where no fix is within ``max_gap_ns`` (an outage), not a stale one."""
    fix_ns, stamps_ns = np.asarray(fix_ns, dtype=np.int64), np.asarray(stamps_ns, dtype=np.int64)
    idx = nearest_stamp(fix_ns, stamps_ns)
    out = np.asarray(enu, dtype=np.float64)[idx].copy()
    if len(fix_ns) > 1:
        after = np.searchsorted(fix_ns, stamps_ns, side="right").clip(1, len(fix_ns) - 1)
        before = after - 1
        span = fix_ns[after] - fix_ns[before]
        inside = (fix_ns[before] <= stamps_ns) & (stamps_ns <= fix_ns[after]) & (span > 0) & (span <= max_gap_ns)
        w = ((stamps_ns[inside] - fix_ns[before[inside]]) / span[inside])[:, None]
        out[inside] = (1.0 - w) * enu[before[inside]] + w * enu[after[inside]]
    out[np.abs(fix_ns[idx] - stamps_ns) > max_gap_ns] = np.nan
    return out
