"""Reference data from a bag: poses from ``nav_msgs/Odometry`` or ``tf2_msgs/TFMessage`` topics,
and GNSS fixes from ``sensor_msgs/NavSatFix``.

Times are ``header.stamp`` in nanoseconds since the epoch and must increase strictly from one
record to the next; a record that does not is an :class:`~slam_pr.errors.InputError` (skipped
and logged in ``reader.skipped`` when the reader was opened with ``skip_bad=True``).

Conversion of fixes to a local ENU frame is not done here (see ``slam_pr.io.gnss``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from slam_pr.errors import InputError
from slam_pr.geometry import pose_matrix, quat_to_matrix
from slam_pr.io.bag import BagReader
from slam_pr.io.pointcloud2 import stamp_of

ODOMETRY = "nav_msgs/msg/Odometry"
TFMESSAGE = "tf2_msgs/msg/TFMessage"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
MAX_LISTED = 8  # transforms named in the error for a missing one; a TF tree can have hundreds


@dataclass
class GnssRecords:
    """GNSS fixes, one row per accepted fix.

    Attributes:
        stamps_ns: (N,) int64 ``header.stamp`` in nanoseconds since the epoch.
        lat, lon: (N,) float64 degrees (WGS 84). alt: (N,) float64 metres above the ellipsoid.
        covariance: (N, 3, 3) float64 m^2 in east, north, up order (ROS convention).
        covariance_type: (N,) uint8, 0 unknown .. 3 known (NavSatFix constants).
        status: (N,) int8 NavSatStatus: 0 fix, 1 SBAS, 2 GBAS (RTK).
        frame_id: ``header.frame_id`` of the first fix (the antenna frame), "" when none.
        dropped: fixes left out for having no fix (status < 0) or a non-finite lat/lon.
    """

    stamps_ns: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray
    covariance: np.ndarray
    covariance_type: np.ndarray
    status: np.ndarray
    frame_id: str = ""
    dropped: int = 0

    def __len__(self) -> int:
        return len(self.stamps_ns)

    @property
    def has_altitude(self) -> np.ndarray:
        """(N,) bool: the fix reports an altitude."""
        return np.isfinite(self.alt)

    def enu(self, datum=None):
        """``(enu, datum)``: (N, 3) metres in the local ENU frame at ``datum`` (a
        :class:`~slam_pr.io.gnss.GeodeticDatum`), and that datum. By default it is the first fix,
        at the first reported altitude (0 when none is). A fix without altitude has NaN for up."""
        from slam_pr.io.gnss import GeodeticDatum, geodetic_to_enu

        if len(self) == 0:
            raise ValueError("no GNSS fixes")
        if datum is None:
            known = np.flatnonzero(self.has_altitude)
            datum = GeodeticDatum(float(self.lat[0]), float(self.lon[0]),
                                  float(self.alt[known[0]]) if len(known) else 0.0)
        enu = geodetic_to_enu(self.lat, self.lon, np.where(self.has_altitude, self.alt, datum.alt), datum)
        enu[~self.has_altitude, 2] = np.nan
        return enu, datum


def read_odometry(reader: BagReader, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Poses of ``child_frame_id`` in ``header.frame_id`` from a ``nav_msgs/Odometry`` topic.

    Returns:
        ``(stamps_ns, poses)``: (N,) int64 header stamps and (N, 4, 4) float64 poses (metres).

    Raises:
        InputError: unknown topic, wrong message type, a degenerate quaternion or a stamp that
            does not increase (unless skipped).
    """
    reader.require_topic(topic, [ODOMETRY])

    def records() -> Iterator[tuple[int, int, Any]]:
        for index, _, msg in reader.messages(topic):
            yield index, stamp_of(msg), msg.pose.pose

    return _poses(reader, topic, records())


def read_tf(
    reader: BagReader, parent: str, child: str, topic: str = "/tf"
) -> tuple[np.ndarray, np.ndarray]:
    """Poses of ``child`` in ``parent`` from a ``tf2_msgs/TFMessage`` topic.

    Only transforms published directly from ``parent`` to ``child`` count: the tree is not
    chained and an inverse (``child`` -> ``parent``) transform is not inverted. Frame names
    are compared without a leading ``/`` (ROS 1 tf allowed one). The stamp of each pose is the
    transform's own ``header.stamp``.

    Returns:
        ``(stamps_ns, poses)`` as :func:`read_odometry`.

    Raises:
        InputError: as :func:`read_odometry`, and no transform from ``parent`` to ``child`` on
            the topic (the message lists the transforms it does carry).
    """
    reader.require_topic(topic, [TFMESSAGE])
    want = (parent.lstrip("/"), child.lstrip("/"))
    seen: set[tuple[str, str]] = set()

    def records() -> Iterator[tuple[int, int, Any]]:
        for index, _, msg in reader.messages(topic):
            for tf in msg.transforms:
                edge = (tf.header.frame_id.lstrip("/"), tf.child_frame_id.lstrip("/"))
                seen.add(edge)
                if edge == want:
                    yield index, stamp_of(tf), tf.transform

    stamps, poses = _poses(reader, topic, records(), position="translation", orientation="rotation")
    if want not in seen:
        edges = sorted(f"{p} -> {c}" for p, c in seen)
        more = f" and {len(edges) - MAX_LISTED} more" if len(edges) > MAX_LISTED else ""
        raise InputError(f"no transform from {parent} to {child} (transforms on the topic: "
                         f"{', '.join(edges[:MAX_LISTED]) or 'none'}{more})", file=reader.name, topic=topic)
    return stamps, poses


def read_navsatfix(reader: BagReader, topic: str) -> GnssRecords:
    """GNSS fixes from a ``sensor_msgs/NavSatFix`` topic.

    Fixes with ``status.status < 0`` (STATUS_NO_FIX) or a non-finite latitude or longitude are
    left out and counted in ``dropped``; they are normal while a receiver acquires, not errors.
    A NaN altitude is kept (see :class:`GnssRecords`). A covariance that cannot be used (an
    unknown ``position_covariance_type``, or a non-finite or negative variance under a known
    type) is an :class:`~slam_pr.errors.InputError` naming the message, skipped under ``skip_bad``.
    """
    reader.require_topic(topic, [NAVSATFIX])
    rows: list[tuple[int, float, float, float, np.ndarray, int, int]] = []
    frame_id, dropped = "", 0
    check = _Monotonic(reader, topic)
    for index, _, msg in reader.messages(topic):
        if int(msg.status.status) < 0 or not np.isfinite([msg.latitude, msg.longitude]).all():
            dropped += 1
            continue
        stamp = stamp_of(msg)
        cov = np.asarray(msg.position_covariance, dtype=np.float64)
        if cov.size != 9:
            _fail(reader, topic, index, f"position_covariance has {cov.size} values, not 9")
            continue
        problem = _covariance_problem(cov, int(msg.position_covariance_type))
        if problem:
            _fail(reader, topic, index, problem)
            continue
        if not check(index, stamp):
            continue
        frame_id = frame_id or str(msg.header.frame_id)
        rows.append((stamp, float(msg.latitude), float(msg.longitude), float(msg.altitude),
                     cov.reshape(3, 3), int(msg.position_covariance_type), int(msg.status.status)))
    return GnssRecords(
        stamps_ns=np.array([r[0] for r in rows], dtype=np.int64),
        lat=np.array([r[1] for r in rows], dtype=np.float64),
        lon=np.array([r[2] for r in rows], dtype=np.float64),
        alt=np.array([r[3] for r in rows], dtype=np.float64),
        covariance=np.array([r[4] for r in rows], dtype=np.float64).reshape(-1, 3, 3),
        covariance_type=np.array([r[5] for r in rows], dtype=np.uint8),
        status=np.array([r[6] for r in rows], dtype=np.int8),
        frame_id=frame_id,
        dropped=dropped,
    )


def _covariance_problem(cov: np.ndarray, kind: int) -> str | None:
    """Why a NavSatFix covariance of type ``kind`` cannot be used, or None."""
    from slam_pr.io.gnss import navsatfix_covariance_enu

    try:
        navsatfix_covariance_enu(cov, kind)
    except ValueError as e:
        return f"{e} (position_covariance {np.asarray(cov).ravel().tolist()})"
    return None


class _Monotonic:
    """Checks that stamps increase strictly; raises or logs (``skip_bad``) when one does not."""

    def __init__(self, reader: BagReader, topic: str) -> None:
        self.reader, self.topic = reader, topic
        self.previous: int | None = None

    def __call__(self, index: int, stamp: int) -> bool:
        if self.previous is not None and stamp <= self.previous:
            what = "repeats" if stamp == self.previous else "is before"
            _fail(self.reader, self.topic, index,
                  f"header stamp {stamp} ns {what} the previous one, {self.previous} ns")
            return False
        self.previous = stamp
        return True


def _fail(reader: BagReader, topic: str, index: int, reason: str) -> bool:
    """Raise an InputError, or with ``skip_bad`` log the message as skipped; returns False."""
    if not reader.skip_bad:
        raise InputError(reason, file=reader.name, topic=topic, index=index)
    reader.skipped.add(topic, index, reason)
    return False


def _poses(
    reader: BagReader,
    topic: str,
    records: Iterator[tuple[int, int, Any]],
    position: str = "position",
    orientation: str = "orientation",
) -> tuple[np.ndarray, np.ndarray]:
    """Stack (index, stamp, pose-like) records into stamps and 4x4 poses, checking each."""
    stamps: list[int] = []
    values: list[list[float]] = []
    check: Callable[[int, int], bool] = _Monotonic(reader, topic)
    for index, stamp, pose in records:
        p, q = getattr(pose, position), getattr(pose, orientation)
        row = [p.x, p.y, p.z, q.x, q.y, q.z, q.w]
        if not np.isfinite(row).all():
            _fail(reader, topic, index, "pose has non-finite values")
            continue
        if np.linalg.norm(row[3:]) < 1e-6:
            _fail(reader, topic, index, "orientation quaternion is zero")
            continue
        if not check(index, stamp):
            continue
        stamps.append(stamp)
        values.append(row)
    arr = np.array(values, dtype=np.float64).reshape(-1, 7)
    poses = pose_matrix(arr[:, :3], quat_to_matrix(arr[:, 3:])) if len(arr) else np.zeros((0, 4, 4))
    return np.array(stamps, dtype=np.int64), poses
