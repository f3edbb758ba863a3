"""Atomic bag output in ROS 1, ROS 2 (sqlite3) or ROS 2 MCAP format, via rosbags.

The caller names the final path: a ``.bag`` file for ``ros1``, a directory for ``ros2`` and
``mcap`` (holding ``metadata.yaml`` and ``<name>.db3`` / ``<name>.mcap`` as rosbags names
them). Nothing appears under that name until the ``with`` block has finished without an error;
an existing bag there is replaced only then.

Messages use ``Stores.ROS1_NOETIC`` for ``ros1`` and ``Stores.ROS2_HUMBLE`` for ``ros2`` and
``mcap`` (ROS 2 metadata version 8, the oldest rosbags writes). A message's log time is its
header stamp unless ``log_time_ns`` says otherwise.

Compression is off by default: zstd made ROS 2 and MCAP writing of 40k-point clouds 1.3 to 4
times slower in our measurements, and reading slower too; ``compress=True`` roughly halves the
size of padded layouts such as Ouster's.
"""

from __future__ import annotations

import contextlib
import errno
import os
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from pr_model.atomic import atomic_path
from slam_pr.geometry import matrix_to_quat
from slam_pr.io.pointcloud2 import encode

BagFormat = Literal["ros1", "ros2", "mcap"]

_TFMESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms\n"


class BagWriter:
    """Context manager that writes one bag atomically.

    Example::

        with BagWriter("out/orchard.bag", "ros1") as bag:
            bag.write_pointcloud("/points", records, stamp_ns, "os_sensor")

    Args:
        path: final output path (``.bag`` file for ``ros1``; directory for ``ros2``/``mcap``).
        fmt: ``"ros1"``, ``"ros2"`` (sqlite3 storage) or ``"mcap"``.
        compress: lz4 chunks (ros1), zstd per message (ros2) or zstd chunks (mcap).

    Attributes:
        typestore: the rosbags typestore that messages must come from (for
            :meth:`write_message`); ROS 1 stores also get ``tf2_msgs/msg/TFMessage``.
    """

    def __init__(self, path: str | Path, fmt: BagFormat, *, compress: bool = False) -> None:
        if fmt not in ("ros1", "ros2", "mcap"):
            raise ValueError(f"unknown bag format {fmt!r}; expected ros1, ros2 or mcap")
        self.path = Path(path)
        if fmt == "ros1" and self.path.suffix != ".bag":
            raise ValueError(f"a ROS 1 bag must be named *.bag, got {self.path}")
        self.fmt: BagFormat = fmt
        self.compress = compress
        self.typestore = get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.typestore.types:
            self.typestore.register(get_types_from_msg(_TFMESSAGE_MSG, "tf2_msgs/msg/TFMessage"))
        self._serialize = (
            self.typestore.serialize_ros1 if fmt == "ros1" else self.typestore.serialize_cdr
        )
        self._stack: contextlib.ExitStack | None = None
        self._writer: Any = None
        self._connections: dict[str, Any] = {}
        self._seq: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def __enter__(self) -> BagWriter:
        if self.fmt != "ros1" and self.path.is_dir() and not (self.path / "metadata.yaml").is_file() \
                and any(self.path.iterdir()):
            raise FileExistsError(errno.EEXIST, "is a folder that holds no ROS 2 bag (no metadata.yaml); "
                                                "refusing to replace it with the bag", str(self.path))
        stack = contextlib.ExitStack()
        try:
            tmp = stack.enter_context(atomic_path(self.path, directory=self.fmt != "ros1"))
            if self.fmt == "ros1":
                tmp.unlink()  # rosbags creates the file itself and refuses an existing one
                writer: Any = Writer1(tmp)
                if self.compress:
                    writer.set_compression(Writer1.CompressionFormat.LZ4)
            else:
                os.chmod(tmp, 0o755)  # mkdtemp makes it private; a bag directory is not
                # rosbags refuses an existing directory and names storage files after it, so the
                # bag is written one level down under the final name, then lifted into ``tmp``.
                inner = tmp / self.path.name
                plugin = StoragePlugin.MCAP if self.fmt == "mcap" else StoragePlugin.SQLITE3
                writer = Writer2(inner, version=8, storage_plugin=plugin)
                if self.compress:
                    mode = CompressionMode.STORAGE if self.fmt == "mcap" else CompressionMode.MESSAGE
                    writer.set_compression(mode, CompressionFormat.ZSTD)
                stack.push(_lift_on_success(inner))
            self._writer = stack.enter_context(writer)
        except BaseException:
            stack.close()
            raise
        self._stack = stack
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> bool:
        stack, self._stack, self._writer = self._stack, None, None
        assert stack is not None
        return bool(stack.__exit__(exc_type, exc, tb))

    def write_message(self, topic: str, msg: Any, log_time_ns: int) -> None:
        """Write any message of :attr:`typestore`; its type fixes the topic's type."""
        if self._writer is None:
            raise RuntimeError("BagWriter is not open; use it as a context manager")
        msgtype = msg.__msgtype__
        conn = self._connections.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore)
            self._connections[topic] = conn
            self.counts[topic] = 0
        elif conn.msgtype != msgtype:
            raise ValueError(f"topic {topic} carries {conn.msgtype}, not {msgtype}")
        self._writer.write(conn, int(log_time_ns), self._serialize(msg, msgtype))
        self.counts[topic] += 1

    def write_pointcloud(
        self,
        topic: str,
        records: np.ndarray,
        stamp_ns: int,
        frame_id: str,
        *,
        log_time_ns: int | None = None,
    ) -> None:
        """Write a PointCloud2 built from a structured array (see ``pointcloud2.encode``).

        ``log_time_ns`` (all writers): the bag's receive time; ``stamp_ns`` when None.
        """
        msg_type = self.typestore.types["sensor_msgs/msg/PointCloud2"]
        msg = encode(records, stamp_ns=stamp_ns, frame_id=frame_id, msg_type=msg_type,
                     seq=self._next_seq(topic))
        self.write_message(topic, msg, stamp_ns if log_time_ns is None else log_time_ns)

    def write_navsatfix(
        self,
        topic: str,
        stamp_ns: int,
        frame_id: str,
        lat: float,
        lon: float,
        alt: float,
        covariance: np.ndarray,
        status: int,
        service: int = 1,
        covariance_type: int = 2,
        *,
        log_time_ns: int | None = None,
    ) -> None:
        """Write a ``sensor_msgs/NavSatFix``.

        Args:
            lat, lon: degrees (WGS 84); alt: metres above the ellipsoid.
            covariance: (3, 3) m^2 in east, north, up order (ROS convention), stored row-major.
            status: NavSatStatus.status (-1 no fix, 0 fix, 1 SBAS, 2 GBAS/RTK).
            service: NavSatStatus.service bit mask (1 = GPS).
            covariance_type: 0 unknown, 1 approximated, 2 diagonal known, 3 known.
        """
        t = self.typestore.types
        cov = np.asarray(covariance, dtype=np.float64)
        if cov.shape != (3, 3):
            raise ValueError(f"covariance must be (3, 3), got {cov.shape}")
        msg = t["sensor_msgs/msg/NavSatFix"](
            header=self._header(topic, stamp_ns, frame_id),
            status=t["sensor_msgs/msg/NavSatStatus"](status=int(status), service=int(service)),
            latitude=float(lat),
            longitude=float(lon),
            altitude=float(alt),
            position_covariance=cov.reshape(9).copy(),
            position_covariance_type=int(covariance_type),
        )
        self.write_message(topic, msg, stamp_ns if log_time_ns is None else log_time_ns)

    def write_odometry(
        self,
        topic: str,
        stamp_ns: int,
        frame_id: str,
        child_frame_id: str,
        pose: np.ndarray,
        twist: np.ndarray | None = None,
        pose_covariance: np.ndarray | None = None,
        *,
        log_time_ns: int | None = None,
    ) -> None:
        """Write a ``nav_msgs/Odometry``.

        Args:
            pose: (4, 4) pose of ``child_frame_id`` in ``frame_id`` (metres).
            twist: (6,) linear (m/s) then angular (rad/s) velocity in ``child_frame_id``;
                zeros when None.
            pose_covariance: (6, 6) over x, y, z, roll, pitch, yaw; zeros when None.
        """
        t = self.typestore.types
        tw = np.zeros(6) if twist is None else np.asarray(twist, dtype=np.float64).reshape(6)
        pcov = np.zeros(36) if pose_covariance is None else np.asarray(
            pose_covariance, dtype=np.float64).reshape(36).copy()
        vec = t["geometry_msgs/msg/Vector3"]
        msg = t["nav_msgs/msg/Odometry"](
            header=self._header(topic, stamp_ns, frame_id),
            child_frame_id=child_frame_id,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=self._pose(pose), covariance=pcov),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](linear=vec(*tw[:3]), angular=vec(*tw[3:])),
                covariance=np.zeros(36),
            ),
        )
        self.write_message(topic, msg, stamp_ns if log_time_ns is None else log_time_ns)

    def write_tf(
        self,
        topic: str,
        stamp_ns: int,
        parent: str,
        child: str,
        pose: np.ndarray,
        *,
        log_time_ns: int | None = None,
    ) -> None:
        """Write a ``tf2_msgs/TFMessage`` with one transform: (4, 4) pose of child in parent."""
        t = self.typestore.types
        p = np.asarray(pose, dtype=np.float64)
        q = matrix_to_quat(p[:3, :3])
        transform = t["geometry_msgs/msg/Transform"](
            translation=t["geometry_msgs/msg/Vector3"](*p[:3, 3]),
            rotation=t["geometry_msgs/msg/Quaternion"](*q),
        )
        stamped = t["geometry_msgs/msg/TransformStamped"](
            header=self._header(topic, stamp_ns, parent), child_frame_id=child, transform=transform
        )
        self.write_message(topic, t["tf2_msgs/msg/TFMessage"](transforms=[stamped]),
                           stamp_ns if log_time_ns is None else log_time_ns)

    def _next_seq(self, topic: str) -> int:
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        return seq

    def _header(self, topic: str, stamp_ns: int, frame_id: str) -> Any:
        t = self.typestore.types
        stamp = t["builtin_interfaces/msg/Time"](
            sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)
        )
        header_cls = t["std_msgs/msg/Header"]
        if "seq" in header_cls.__dataclass_fields__:
            return header_cls(seq=self._next_seq(topic), stamp=stamp, frame_id=frame_id)
        return header_cls(stamp=stamp, frame_id=frame_id)

    def _pose(self, pose: np.ndarray) -> Any:
        t = self.typestore.types
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (4, 4):
            raise ValueError(f"pose must be (4, 4), got {p.shape}")
        q = matrix_to_quat(p[:3, :3])
        return t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](*p[:3, 3]),
            orientation=t["geometry_msgs/msg/Quaternion"](*q),
        )


def _lift_on_success(inner: Path) -> Any:
    """Exit callback: after a clean close, move the bag's files from ``inner`` up one level."""

    def lift(exc_type: type[BaseException] | None, *_: object) -> bool:
        if exc_type is None:
            for child in inner.iterdir():
                os.replace(child, inner.parent / child.name)
            inner.rmdir()
        return False

    return lift
