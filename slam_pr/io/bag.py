"""Reading bags: ROS 1 ``.bag`` (one or several split files), ROS 2 directories (sqlite3 or MCAP
storage) and bare ``.mcap`` / ``.db3`` storage files, through rosbags' ``AnyReader``.

Paths
    A ``.bag`` file is ROS 1; a directory with ``metadata.yaml`` is ROS 2; a bare ``.mcap`` or
    ``.db3`` file is read directly (rosbags 0.11.9 supports that; a ``.db3`` needs embedded type
    definitions or falls back to ROS 2 Humble types). A directory without ``metadata.yaml``
    holding exactly one ``.mcap`` or ``.db3`` (a recording that was killed) is read through that
    file. ROS 1 and ROS 2 paths cannot be mixed. Several paths are merged in log-time order.

Message indices
    ``index`` in errors and in :attr:`BagReader.skipped` counts the messages on one topic from 0,
    in the order they are read.

Damage
    Every problem becomes an :class:`~slam_pr.errors.InputError` naming file, topic and message
    index where known. With ``skip_bad=True`` a bad message (undeserializable, undecodable, or a
    header stamp not after the previous scan's) is skipped and recorded in
    :attr:`BagReader.skipped`, and a ROS 1 or MCAP file that rosbags cannot open (cut short, or
    missing its index because the recorder was killed) is scanned record by record up to the
    damage (:mod:`slam_pr.io.salvage`); the messages lost after the damage cannot be counted
    and the file is listed in ``skipped.damaged`` instead. When a bag that opened fails part
    way (a garbled chunk), its remaining messages on the topic are counted as skipped. A
    damaged sqlite3 database cannot be salvaged.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple, Protocol

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from slam_pr.errors import InputError
from slam_pr.io.pointcloud2 import TIME_FIELDS, decode
from slam_pr.io.salvage import ScannedSource
from slam_pr.scan import Scan

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"

PathsLike = str | Path | Sequence[str | Path]


class SkippedMessage(NamedTuple):
    """One message passed over with ``skip_bad=True``."""

    topic: str
    index: int
    reason: str


@dataclass
class SkipLog:
    """What ``skip_bad=True`` passed over.

    Attributes:
        messages: skipped messages, each (topic, index, reason), in the order met.
        damaged: one line per file read only up to damage; what followed is not counted.
    """

    messages: list[SkippedMessage] = field(default_factory=list)
    damaged: list[str] = field(default_factory=list)
    _seen: set[tuple[str, int]] = field(default_factory=set, repr=False)

    @property
    def count(self) -> int:
        """Number of skipped messages (not counting the unknown loss in damaged files)."""
        return len(self.messages)

    def add(self, topic: str, index: int, reason: str) -> None:
        """Record a skipped message once, however often the topic is read."""
        if (topic, index) not in self._seen:
            self._seen.add((topic, index))
            self.messages.append(SkippedMessage(topic, index, reason))


@dataclass(frozen=True)
class TopicSummary:
    """One topic: name, ROS 2 style message type (``pkg/msg/Name``) and message count."""

    name: str
    msgtype: str
    count: int


@dataclass
class BagInfo:
    """Summary of a bag, for ``slam-pr info``. Times in nanoseconds since the epoch (log time)."""

    paths: tuple[Path, ...]
    storage: str
    topics: list[TopicSummary]
    start_ns: int | None
    end_ns: int | None
    pointcloud_topic: str | None
    pointcloud_candidates: list[str]
    damaged: list[str]
    pointcloud_fields: list[str] | None = None  # of the point-cloud topic's first message
    pointcloud_fields_error: str | None = None  # why that message could not be read
    pointcloud_frame: str | None = None  # header.frame_id of that message: the LiDAR's frame

    @property
    def duration(self) -> float:
        """Seconds from the first to the last message (0 for an empty bag)."""
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) * 1e-9

    def format(self) -> str:
        """Plain-text table of the summary; a bag without messages reads as empty, duration 0 s."""
        lines = [f"bag:      {', '.join(str(p) for p in self.paths)}", f"storage:  {self.storage}"]
        if self.start_ns is not None and self.end_ns is not None:
            lines.append(
                f"time:     {self.start_ns * 1e-9:.3f} .. {self.end_ns * 1e-9:.3f} s "
                f"({self.duration:.3f} s)"
            )
        else:
            lines.append("time:     empty (no messages, duration 0 s)")
        if self.topics:
            name_w = max([len("topic")] + [len(t.name) for t in self.topics])
            type_w = max([len("type")] + [len(t.msgtype) for t in self.topics])
            lines.append(f"{'topic':<{name_w}}  {'type':<{type_w}}  {'count':>7}")
            lines += [f"{t.name:<{name_w}}  {t.msgtype:<{type_w}}  {t.count:>7}" for t in self.topics]
        else:
            lines.append("topics:   none")
        if self.pointcloud_topic is not None:
            empty = any(t.name == self.pointcloud_topic and t.count == 0 for t in self.topics)
            lines.append(f"point cloud topic: {self.pointcloud_topic}{' (no messages)' if empty else ''}")
            if self.pointcloud_fields is not None:
                time_name = next((n for n in TIME_FIELDS if n in self.pointcloud_fields), None)
                deskew = (f"per-point time: {time_name}" if time_name else
                          f"no per-point time ({', '.join(TIME_FIELDS)}): the scans cannot be deskewed")
                lines.append(f"point fields: {' '.join(self.pointcloud_fields)} ({deskew})")
                lines.append(f"point frame: {self.pointcloud_frame or '(empty frame_id)'} (the LiDAR's: what "
                             "slam-pr map's poses are of)")
            elif self.pointcloud_fields_error is not None:
                lines.append(f"point fields: unknown, the first message is unreadable ({self.pointcloud_fields_error})")
        elif self.pointcloud_candidates:
            lines.append(f"point cloud topic: choose one of {', '.join(self.pointcloud_candidates)}")
        else:
            lines.append("point cloud topic: none")
        lines += [f"damaged: {d}" for d in self.damaged]
        return "\n".join(lines)

    __str__ = format


def open_bag(paths: PathsLike, *, topic: str | None = None, skip_bad: bool = False) -> BagReader:
    """Open a bag for reading; see :class:`BagReader`. Use it as a context manager."""
    return BagReader(paths, topic=topic, skip_bad=skip_bad)


def bag_info(paths: PathsLike, *, skip_bad: bool = False) -> BagInfo:
    """Summarise the topics, counts and time span of a bag, and the fields of its point clouds
    (from the first message of the point-cloud topic, the only message read)."""
    with BagReader(paths, skip_bad=skip_bad) as reader:
        candidates = _pointcloud_topics(reader.topics)
        fields = error = frame = None
        if len(candidates) == 1 and reader.counts[candidates[0]]:
            try:
                first = next(reader.messages(candidates[0]), None)
                fields = None if first is None else [f.name for f in first[2].fields]
                frame = None if first is None else str(first[2].header.frame_id)
            except InputError as e:  # a summary of a damaged bag is what info is for
                error = str(e)
        return BagInfo(
            paths=reader.paths,
            storage=reader.storage,
            topics=[TopicSummary(n, t, reader.counts[n]) for n, t in reader.topics.items()],
            start_ns=reader.start_ns,
            end_ns=reader.end_ns,
            pointcloud_topic=candidates[0] if len(candidates) == 1 else None,
            pointcloud_candidates=candidates,
            damaged=list(reader.skipped.damaged),
            pointcloud_fields=fields,
            pointcloud_fields_error=error,
            pointcloud_frame=frame,
        )


class BagReader:
    """An open bag: its topics, the scans on its point-cloud topic, and raw access to any topic.

    Args:
        paths: one path or several (split ROS 1 bags); see the module docstring.
        topic: the ``sensor_msgs/PointCloud2`` topic to read scans from; by default the only
            one in the bag. Not needed when only :meth:`messages` is used.
        skip_bad: skip bad messages and salvage damaged files instead of raising.

    Attributes:
        paths: the paths given. storage: ``"ros1"``, ``"ros2 sqlite3"`` or ``"ros2 mcap"``.
        topics: topic name -> message type (``pkg/msg/Name``), sorted by name.
        counts: topic name -> number of messages (intact ones, in a salvaged file).
        start_ns, end_ns: log time of the first and last message (None if there are none).
        skipped: what ``skip_bad`` passed over.

    Raises:
        InputError: a missing path, something that is not a bag, a damaged bag (without
            ``skip_bad``), or a ``topic`` that is not a PointCloud2 topic of the bag.
    """

    def __init__(self, paths: PathsLike, *, topic: str | None = None, skip_bad: bool = False):
        self.paths = _as_paths(paths)
        self.skip_bad = skip_bad
        self.skipped = SkipLog()
        self.storage, resolved = _resolve(self.paths)
        self._sources: list[_Source] = []
        try:
            for path in resolved:
                self._sources.extend(_open_source(path, self.storage, skip_bad, self.skipped))
        except BaseException:
            self.close()
            raise
        self.topics, self.counts = _merge_topics(self._sources)
        starts = [s.start_ns for s in self._sources if s.start_ns is not None]
        ends = [s.end_ns for s in self._sources if s.end_ns is not None]
        self.start_ns: int | None = min(starts) if starts else None
        self.end_ns: int | None = max(ends) if ends else None
        self._topic = topic
        if topic is not None:
            try:
                self.require_topic(topic, [POINTCLOUD2])
            except InputError:
                self.close()
                raise

    @property
    def name(self) -> str:
        """The bag's name in messages: its path, or the first path and how many more."""
        more = f" (+{len(self.paths) - 1} more)" if len(self.paths) > 1 else ""
        return f"{self.paths[0]}{more}"

    @property
    def pointcloud_topic(self) -> str:
        """The PointCloud2 topic scans are read from (given, or the only one in the bag).

        Raises:
            InputError: the bag has no PointCloud2 topic, or several and none was chosen.
        """
        if self._topic is not None:
            return self._topic
        candidates = _pointcloud_topics(self.topics)
        if len(candidates) == 1:
            return candidates[0]
        if candidates:
            raise InputError(
                f"several {POINTCLOUD2} topics ({', '.join(candidates)}); choose one with --topic (API: topic=...)",
                file=self.name,
            )
        raise InputError(
            f"no {POINTCLOUD2} topic (topics: {_listing(self.topics)})", file=self.name
        )

    def __len__(self) -> int:
        """Number of messages on the point-cloud topic (scans, before any is skipped)."""
        return self.counts[self.pointcloud_topic]

    def __iter__(self) -> Iterator[Scan]:
        """Scans of the point-cloud topic in log-time order, each stamped after the last.

        A stamp that is not after the last scan's is an error naming both messages. With
        ``skip_bad`` a scan is yielded only once the next one is decoded, so that when two scans
        are out of order the one whose stamp is off is skipped: the one whose header stamp
        strays further from its log time (when the recorder received it) than the last good
        scan's did. A single scan stamped an hour ahead is then skipped, not every good scan
        after it; a scan stamped back in time, or a duplicate, likewise."""
        topic = self.pointcloud_topic
        previous: tuple[Scan, int, int] | None = None  # (scan, index, log time) of the last scan yielded
        pending: tuple[Scan, int, int] | None = None  # with skip_bad: decoded, not yet yielded

        for index, log_time, msg, path, file_index in self._messages(topic):
            try:
                scan = decode(msg, file=str(path), topic=topic, index=index)
                last = pending or previous
                if last is not None and scan.stamp_ns <= last[0].stamp_ns:
                    if self.skip_bad and pending and _pending_is_off(pending, (scan, index, log_time), previous):
                        self.skipped.add(topic, pending[1], f"header stamp {pending[0].stamp_ns} ns is not before "
                                                            f"the next scan's {scan.stamp_ns} ns, and further from "
                                                            "its log time (a stamp out of order)")
                        pending = (scan, index, log_time)
                        continue
                    raise InputError(_not_after(scan.stamp_ns, last[0].stamp_ns, f"message {last[1]}'s"),
                                     file=str(path), topic=topic, index=index)
            except InputError as err:
                if not self.skip_bad:
                    raise InputError(err.reason, file=err.file, topic=topic, index=index, file_index=file_index) from err
                self.skipped.add(topic, index, err.reason)
                continue
            if not self.skip_bad:
                previous = (scan, index, log_time)
                yield scan
                continue
            if pending is not None:
                previous = pending
                yield pending[0]
            pending = (scan, index, log_time)
        if pending is not None:
            yield pending[0]

    def messages(self, topic: str) -> Iterator[tuple[int, int, Any]]:
        """``(index, log_time_ns, message)`` for every message on ``topic``, in log-time order.

        The log time is when the recorder received the message; header stamps are read by the
        caller (see :mod:`slam_pr.io.reference`).
        """
        for index, log_time, msg, _, _ in self._messages(topic):
            yield index, log_time, msg

    def close(self) -> None:
        """Close the underlying readers (also done on leaving a ``with`` block)."""
        sources, self._sources = self._sources, []
        for source in sources:
            source.close()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def require_topic(self, topic: str, msgtypes: Iterable[str] = ()) -> str:
        """Check that ``topic`` exists, with one of ``msgtypes`` if any are given; return its type.

        Raises:
            InputError: naming the available topics, or the type the topic carries.
        """
        allowed = tuple(msgtypes)
        if topic not in self.topics:
            raise InputError(
                f"no topic {topic} in the bag (topics: {_listing(self.topics)})", file=self.name
            )
        if allowed and self.topics[topic] not in allowed:
            raise InputError(
                f"carries {self.topics[topic]}, expected {' or '.join(allowed)}",
                file=self.name, topic=topic,
            )
        return self.topics[topic]

    def _messages(self, topic: str) -> Iterator[tuple[int, int, Any, Path, int]]:
        """Merged, deserialized messages of one topic: ``(index, log_time, message, source path,
        index within that source)``."""
        self.require_topic(topic)
        streams = [_guarded(i, s.raw(topic)) for i, s in enumerate(self._sources)]
        delivered = [0] * len(self._sources)
        index = 0
        for log_time, i, raw, msgtype in heapq.merge(*streams, key=lambda item: item[0]):
            source = self._sources[i]
            if isinstance(raw, Exception):
                expected = source.counts.get(topic, 0)
                lost = max(expected - delivered[i], 1)
                reason = f"bag unreadable from here on: {raw}"
                if not self.skip_bad:
                    raise InputError(reason, file=str(source.path), topic=topic, index=index,
                                     file_index=delivered[i]) from raw
                for k in range(lost):
                    self.skipped.add(topic, index + k, reason)
                index += lost
                continue
            delivered[i] += 1
            try:
                msg = source.deserialize(raw, msgtype)
            except Exception as err:  # rosbags raises several types on malformed bytes
                if not self.skip_bad:
                    raise InputError(
                        f"cannot deserialize {msgtype}: {err}",
                        file=str(source.path), topic=topic, index=index, file_index=delivered[i] - 1,
                    ) from err
                self.skipped.add(topic, index, f"cannot deserialize {msgtype}: {err}")
                index += 1
                continue
            yield index, log_time, msg, source.path, delivered[i] - 1
            index += 1


def _pending_is_off(pending: tuple, new: tuple, previous: tuple | None) -> bool:
    """Of two scans out of order, ``(scan, index, log_time)`` each, whether the earlier-read one
    is the scan to skip: its header stamp strays further from its log time than the new one's,
    measured against the last good scan's offset, and the new one still follows that scan."""
    if previous is None or new[0].stamp_ns <= previous[0].stamp_ns:
        return False
    pending_off, new_off, previous_off = (scan.stamp_ns - log_time for scan, _, log_time in (pending, new, previous))
    return abs(pending_off - previous_off) > abs(new_off - previous_off)


def _not_after(stamp: int, before: int, whose: str) -> str:
    return f"header stamp {stamp} ns is not after {whose} {before} ns" + (" (duplicate)" if stamp == before else "")


# --- sources: one opened file or directory ---------------------------------------------------


class _Source(Protocol):
    """One bag file or ROS 2 directory: its topics and raw messages (or a salvaged file)."""

    path: Path
    topics: dict[str, str]
    counts: dict[str, int]
    start_ns: int | None
    end_ns: int | None

    def raw(self, topic: str) -> Iterator[tuple[int, Any, str]]:
        """(log_time_ns, serialized bytes, message type) of one topic, in log-time order."""

    def deserialize(self, raw: Any, msgtype: str) -> Any:
        """The message that ``raw`` holds."""

    def close(self) -> None:
        """Release the file."""


class _AnySource:
    """A bag that rosbags' AnyReader opens."""

    def __init__(self, path: Path, store: Stores) -> None:
        self.path = path
        self._reader = AnyReader([path], default_typestore=get_typestore(store))
        self._reader.open()
        self.topics = {n: t.msgtype or "(mixed types)" for n, t in self._reader.topics.items()}
        self.counts = {n: t.msgcount for n, t in self._reader.topics.items()}
        has = self._reader.message_count > 0
        self.start_ns = self._reader.start_time if has else None
        self.end_ns = self._reader.end_time - 1 if has else None  # rosbags: one past the last

    def raw(self, topic: str) -> Iterator[tuple[int, Any, str]]:
        conns = [c for c in self._reader.connections if c.topic == topic]
        if not conns:
            return
        for conn, log_time, raw in self._reader.messages(connections=conns):
            yield log_time, raw, conn.msgtype

    def deserialize(self, raw: Any, msgtype: str) -> Any:
        return self._reader.deserialize(raw, msgtype)

    def close(self) -> None:
        if self._reader.stack:
            self._reader.close()


def _as_paths(paths: PathsLike) -> tuple[Path, ...]:
    if isinstance(paths, (str, Path)):
        paths = [paths]
    out = tuple(Path(p) for p in paths)
    if not out:
        raise InputError("no bag path given")
    seen: set[Path] = set()
    for p in out:
        if p.resolve() in seen:
            raise InputError("given twice (split bags are each given once)", file=p)
        seen.add(p.resolve())
    return out


def _declared_storage(metadata: Path) -> str | None:
    """``storage_identifier`` (``sqlite3``, ``mcap``) of a ROS 2 ``metadata.yaml``, or None when
    it cannot be read (rosbags then reports the file itself)."""
    import yaml

    try:
        data = yaml.safe_load(metadata.read_text(encoding="utf-8"))
        value = data["rosbag2_bagfile_information"]["storage_identifier"]
    except (OSError, UnicodeDecodeError, yaml.YAMLError, KeyError, TypeError):
        return None
    return str(value) if value in ("sqlite3", "mcap") else None


def _resolve(paths: tuple[Path, ...]) -> tuple[str, list[Path]]:
    """Storage kind of the paths (``ros1``, ``ros2 sqlite3``, ``ros2 mcap``) and the paths to open."""
    kinds, resolved = [], []
    for path in paths:
        if not path.exists():
            raise InputError("no such file or directory", file=path)
        if not (path.is_dir() or path.is_file()):
            raise InputError("not a regular file or a directory", file=path)
        suffix = path.suffix
        if path.is_dir():
            try:
                storage = sorted(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
            except OSError as e:
                raise InputError(f"cannot read folder ({e.strerror or e})", file=path) from e
            declared = _declared_storage(path / "metadata.yaml")
            if not (path / "metadata.yaml").exists():
                if len(storage) != 1:
                    raise InputError(
                        "not a ROS 2 bag directory (no metadata.yaml and not exactly one "
                        ".mcap or .db3 file in it)", file=path,
                    )
                path = storage[0]
            if declared is not None:
                kind = "ros2 mcap" if declared == "mcap" else "ros2 sqlite3"
            else:
                kind = "ros2 mcap" if any(p.suffix == ".mcap" for p in storage) else "ros2 sqlite3"
        elif suffix == ".bag":
            kind = "ros1"
        elif suffix == ".mcap":
            kind = "ros2 mcap"
        elif suffix == ".db3":
            kind = "ros2 sqlite3"
        else:
            hint = (f" (rosbags reads only the lower-case suffix: rename it to {suffix.lower()})"
                    if suffix.lower() in (".bag", ".mcap", ".db3") else "")
            raise InputError(
                f"not a bag: expected a .bag file, a .mcap or .db3 file, or a ROS 2 bag directory{hint}",
                file=path,
            )
        kinds.append(kind)
        resolved.append(path)
    if len({k == "ros1" for k in kinds}) > 1:
        raise InputError(f"cannot mix ROS 1 and ROS 2 bags: {', '.join(map(str, paths))}")
    if len(set(kinds)) > 1:
        raise InputError(f"cannot mix storage formats: {', '.join(map(str, paths))}")
    return kinds[0], resolved


def _open_source(path: Path, storage: str, skip_bad: bool, log: SkipLog) -> list[_Source]:
    """Open one path with AnyReader, or scan its damaged ROS 1 / MCAP file(s)."""
    store = Stores.ROS1_NOETIC if storage == "ros1" else Stores.ROS2_HUMBLE
    try:
        return [_AnySource(path, store)]
    except Exception as err:  # rosbags' errors differ by format; all mean unreadable input
        why = f"{type(err).__name__}: {err}" if not str(err) else str(err)
        opened = err
    if storage == "ros2 sqlite3":
        raise InputError(f"cannot open bag: {why}", file=path) from opened
    kind = "ros1" if storage == "ros1" else "mcap"
    files = sorted(path.glob("*.mcap")) if path.is_dir() else [path]
    try:
        scanned = [ScannedSource(f, kind, why) for f in files]
    except OSError as e:  # unreadable (permissions): the salvage scan cannot read it either
        raise InputError(f"cannot open bag: {e.strerror or e}", file=e.filename or path) from e
    if not any(s.message_count for s in scanned):
        damage = next((s.damage for s in scanned if s.damage), None)
        detail = f" ({damage.reason})" if damage else ""
        raise InputError(f"cannot open bag: {why}{detail}", file=path) from opened
    if not skip_bad:
        worst = next((s for s in scanned if s.damage), scanned[0])
        topic, index = _first_loss(worst)
        raise InputError(
            f"bag is damaged: {worst.summary}; read it with --skip-bad (API: skip_bad=True) to recover the "
            f"{worst.message_count} intact messages", file=worst.path, topic=topic, index=index,
        ) from opened
    log.damaged.extend(f"{s.path}: {s.summary}" for s in scanned)
    return list(scanned)


def _first_loss(source: ScannedSource) -> tuple[str | None, int | None]:
    """Topic and index of the first lost message: the point-cloud topic if there is just one."""
    clouds = _pointcloud_topics(source.topics)
    if len(clouds) != 1 or source.damage is None:
        return None, None
    return clouds[0], source.counts[clouds[0]]


def _merge_topics(sources: list[_Source]) -> tuple[dict[str, str], dict[str, int]]:
    topics: dict[str, str] = {}
    counts: dict[str, int] = {}
    for source in sources:
        for name, msgtype in source.topics.items():
            if topics.setdefault(name, msgtype) != msgtype:
                topics[name] = "(mixed types)"
            counts[name] = counts.get(name, 0) + source.counts.get(name, 0)
    order = sorted(topics)
    return {n: topics[n] for n in order}, {n: counts[n] for n in order}


def _guarded(
    i: int, stream: Iterator[tuple[int, Any, str]]
) -> Iterator[tuple[int, int, Any, str]]:
    """Tag a source's messages with its number; turn a read failure into a final item."""
    last = -1
    try:
        for log_time, raw, msgtype in stream:
            last = log_time
            yield log_time, i, raw, msgtype
    except Exception as err:  # the storage failed mid-stream; the caller decides
        yield last, i, err, ""


def _pointcloud_topics(topics: dict[str, str]) -> list[str]:
    return [n for n, t in topics.items() if t == POINTCLOUD2]


def _listing(topics: dict[str, str]) -> str:
    return ", ".join(f"{n} [{t}]" for n, t in topics.items()) or "none"
