"""Salvage: read a damaged ROS 1 ``.bag`` or ``.mcap`` file record by record, up to the damage.

Why
    rosbags opens a ROS 1 bag or an MCAP file through the index at its end (ROS 1: the records
    that the header's ``index_pos`` points to; MCAP: the footer and summary). A recording that
    was killed, or a file cut short in a copy, has no valid index, so rosbags refuses the whole
    file although every record before the cut is intact. These scanners walk the records from
    the start instead, as the recorder wrote them, and stop at the first one that is cut short
    or makes no sense.

What comes back
    :class:`ScannedSource` lists the connections (channels) and messages found before the
    damage, serves their raw messages in file order, and deserializes them with the message
    definitions embedded in the file (falling back to ROS 1 Noetic / ROS 2 Humble types).
    Messages after the damage are lost and cannot be counted. :attr:`ScannedSource.summary`
    says how far the file was read. A damaged sqlite3 database cannot be salvaged this way.

Whether a file is salvaged or its damage is an error is decided by :mod:`slam_pr.io.bag`.
"""

from __future__ import annotations

import bz2
import mmap
import struct
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NamedTuple

from lz4.frame import decompress as lz4_decompress  # type: ignore[import-untyped]
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.msg import normalize_msgtype

try:  # rosbags depends on it below Python 3.14
    from backports.zstd import decompress as zstd_decompress  # type: ignore[import-not-found]
except ImportError:  # pragma: no cover
    from compression.zstd import decompress as zstd_decompress  # type: ignore[import-not-found]

_ROS1_MAGIC = b"#ROSBAG V2.0\n"
_MCAP_MAGIC = b"\x89MCAP0\r\n"
_ROS1_DECOMPRESS = {"bz2": bz2.decompress, "lz4": lz4_decompress}


class Damage(Exception):
    """A sequential scan hit a cut or malformed record at byte ``offset``."""

    def __init__(self, offset: int, reason: str) -> None:
        super().__init__(f"{reason} at byte {offset}")
        self.offset = offset
        self.reason = reason


class _Conn(NamedTuple):
    topic: str
    msgtype: str
    msgdef: str
    fmt: str  # "msg" (ROS 1 / ros2msg text) or "idl"


# A scanner yields ``(key, _Conn)`` for a connection / channel and ``(key, log_time_ns, raw)``
# for a message, and raises :class:`Damage` where the file stops making sense.
_Event = tuple[int, _Conn] | tuple[int, int, bytes]


class ScannedSource:
    """A ROS 1 (``kind="ros1"``) or MCAP (``kind="mcap"``) file read up to its first damage.

    ``why`` is rosbags' reason for refusing the file; it opens :attr:`summary`.

    Attributes:
        path, kind. topics: topic name -> message type. counts: topic name -> intact messages.
        start_ns, end_ns: log time of the first and last intact message (None if none).
        damage: where the scan stopped, or None if it reached the end of the file.
        summary: one line: why rosbags refused the file and how much of it was read.
    """

    def __init__(self, path: Path, kind: str, why: str) -> None:
        self.path = path
        self.kind = kind
        self._scan = _scan_ros1 if kind == "ros1" else _scan_mcap
        conns: dict[int, _Conn] = {}
        self.counts: dict[str, int] = {}
        times: list[int] = []
        self.damage: Damage | None = None
        try:
            for event in self._scan(path):
                if len(event) == 2:
                    conns.setdefault(event[0], event[1])
                elif event[0] in conns:
                    topic = conns[event[0]].topic
                    self.counts[topic] = self.counts.get(topic, 0) + 1
                    times.append(event[1])
        except Damage as damage:
            self.damage = damage
        self._conns = conns
        self.topics = {c.topic: c.msgtype for c in conns.values()}
        for topic in self.topics:
            self.counts.setdefault(topic, 0)
        self.start_ns = min(times) if times else None
        self.end_ns = max(times) if times else None
        size = path.stat().st_size
        why = why.rstrip(".")
        if self.damage is None:
            self.summary = f"{why}; read by scanning all {size} bytes"
        else:
            self.summary = (
                f"{why}; intact up to byte {self.damage.offset} of {size} "
                f"({self.damage.reason}), the rest is lost"
            )
        self._typestore = _typestore_for(conns.values(), kind)

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    def raw(self, topic: str) -> Iterator[tuple[int, Any, str]]:
        """(log_time_ns, serialized bytes, message type) of one topic, in file order."""
        keys = {k for k, c in self._conns.items() if c.topic == topic}
        try:
            for event in self._scan(self.path):
                if len(event) == 3 and event[0] in keys:
                    yield event[1], event[2], self._conns[event[0]].msgtype
        except Damage:
            return  # reported once, in summary

    def deserialize(self, raw: Any, msgtype: str) -> Any:
        if self.kind == "ros1":
            return self._typestore.deserialize_ros1(raw, msgtype)
        return self._typestore.deserialize_cdr(raw, msgtype)

    def close(self) -> None:
        """Nothing to release: each scan maps the file only while it runs."""


def _typestore_for(conns: Iterable[_Conn], kind: str) -> Any:
    """Types from the definitions embedded in the file, falling back to the default store."""
    default = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for conn in conns:
        try:
            if conn.fmt == "idl":
                types.update(get_types_from_idl(conn.msgdef))
            elif conn.msgdef:
                types.update(get_types_from_msg(conn.msgdef, conn.msgtype))
        except Exception:  # an unparsable definition: the default store may still know it
            continue
    store = get_typestore(Stores.EMPTY)
    store.register({**default.fielddefs, **types})
    return store


@contextmanager
def _mapped(path: Path) -> Iterator[Any]:
    """The file's bytes, memory-mapped (b"" for an empty file, which mmap refuses)."""
    with path.open("rb") as f:
        if path.stat().st_size == 0:
            yield b""
            return
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            yield buf


# --- ROS 1 -------------------------------------------------------------------------------------


def _scan_ros1(path: Path) -> Iterator[_Event]:
    with _mapped(path) as buf:
        if buf[: len(_ROS1_MAGIC)] != _ROS1_MAGIC:
            raise Damage(0, "not a ROS 1 bag (no '#ROSBAG V2.0' line)")
        for op, header, start, end, cut in _ros1_records(buf, len(_ROS1_MAGIC), len(buf), 0):
            if op == 0x05:  # chunk
                compression = header.get("compression", b"none").decode()
                if compression == "none":
                    inner, lo, hi, base = buf, start, end, 0
                elif cut:
                    raise Damage(start, f"file ends inside a {compression} chunk")
                else:
                    try:
                        inner = _ROS1_DECOMPRESS[compression](buf[start:end])
                    except Exception as err:
                        raise Damage(start, f"cannot decompress {compression} chunk: {err}") from None
                    lo, hi, base = 0, len(inner), start
                for op2, h2, s2, e2, cut2 in _ros1_records(inner, lo, hi, base):
                    if cut2:
                        raise Damage(base + s2, "record cut short")
                    yield from _ros1_event(op2, h2, inner[s2:e2], base + s2)
                if cut:
                    raise Damage(end, "file ends inside a chunk")
            elif cut:
                raise Damage(start, "record cut short")
            else:
                yield from _ros1_event(op, header, buf[start:end], start)


def _ros1_event(op: int, header: dict[str, bytes], data: bytes, at: int) -> Iterator[_Event]:
    try:
        if op == 0x07:  # connection
            fields = _ros1_fields(data, 0, len(data), at)
            (key,) = struct.unpack("<I", header["conn"])
            yield key, _Conn(
                header["topic"].decode(),
                normalize_msgtype(fields["type"].decode()),
                fields.get("message_definition", b"").decode(),
                "msg",
            )
        elif op == 0x02:  # message data
            (key,) = struct.unpack("<I", header["conn"])
            sec, nsec = struct.unpack("<II", header["time"])
            yield key, sec * 1_000_000_000 + nsec, bytes(data)
    except (KeyError, struct.error, UnicodeDecodeError) as err:
        raise Damage(at, f"malformed record ({err})") from None


def _ros1_records(buf: Any, pos: int, end: int, base: int) -> Iterator[tuple]:
    """``(op, header, data_start, data_end, cut)`` per record; ``cut`` if data runs past ``end``."""
    while pos < end:
        if pos + 4 > end:
            raise Damage(base + pos, "record cut short")
        (hlen,) = struct.unpack_from("<I", buf, pos)
        hend = pos + 4 + hlen
        if hend + 4 > end:
            raise Damage(base + pos, "record header cut short")
        header = _ros1_fields(buf, pos + 4, hend, base)
        (dlen,) = struct.unpack_from("<I", buf, hend)
        if "op" not in header or len(header["op"]) != 1:
            raise Damage(base + pos, "record without an op code")
        dstart, dend = hend + 4, hend + 4 + dlen
        yield header["op"][0], header, dstart, min(dend, end), dend > end
        pos = dend


def _ros1_fields(buf: Any, pos: int, end: int, base: int) -> dict[str, bytes]:
    fields: dict[str, bytes] = {}
    while pos < end:
        if pos + 4 > end:
            raise Damage(base + pos, "header field cut short")
        (n,) = struct.unpack_from("<I", buf, pos)
        item = bytes(buf[pos + 4 : pos + 4 + n])
        name, sep, value = item.partition(b"=")
        if not sep or pos + 4 + n > end:
            raise Damage(base + pos, "malformed header field")
        fields[name.decode(errors="replace")] = value
        pos += 4 + n
    return fields


# --- MCAP --------------------------------------------------------------------------------------


def _scan_mcap(path: Path) -> Iterator[_Event]:
    with _mapped(path) as buf:
        if buf[: len(_MCAP_MAGIC)] != _MCAP_MAGIC:
            raise Damage(0, "not an MCAP file (bad magic)")
        yield from _mcap_records(buf, len(_MCAP_MAGIC), len(buf), 0, {})


def _mcap_records(buf: Any, pos: int, end: int, base: int, schemas: dict) -> Iterator[_Event]:
    while pos < end:
        if pos + 9 > end:
            raise Damage(base + pos, "record cut short")
        op = buf[pos]
        (n,) = struct.unpack_from("<Q", buf, pos + 1)
        start, stop = pos + 9, pos + 9 + n
        cut = stop > end
        if cut and op != 0x06:
            raise Damage(base + pos, "record cut short")
        try:
            if op in (0x02, 0x0F):  # footer, data end: the summary that follows repeats the data
                return
            if op == 0x03:  # schema
                (sid,) = struct.unpack_from("<H", buf, start)
                name, p = _mcap_str(buf, start + 2)
                encoding, p = _mcap_str(buf, p)
                (dlen,) = struct.unpack_from("<I", buf, p)
                schemas[sid] = (name, encoding, bytes(buf[p + 4 : p + 4 + dlen]).decode())
            elif op == 0x04:  # channel
                cid, sid = struct.unpack_from("<HH", buf, start)
                topic, p = _mcap_str(buf, start + 4)
                name, encoding, text = schemas[sid]
                yield cid, _Conn(topic, name, text, "idl" if encoding == "ros2idl" else "msg")
            elif op == 0x05:  # message
                cid, _, log_time = struct.unpack_from("<HIQ", buf, start)
                yield cid, log_time, bytes(buf[start + 22 : stop])
            elif op == 0x06:  # chunk
                (size,) = struct.unpack_from("<Q", buf, start + 16)
                compression, p = _mcap_str(buf, start + 28)
                (clen,) = struct.unpack_from("<Q", buf, p)
                records = buf[p + 8 : min(p + 8 + clen, end)]
                if cut and compression:
                    raise Damage(base + pos, f"file ends inside a {compression} chunk")
                if compression == "zstd":
                    records = zstd_decompress(records)
                elif compression == "lz4":
                    records = lz4_decompress(records)
                elif compression:
                    raise ValueError(f"unknown chunk compression {compression!r}")
                inner = memoryview(records) if isinstance(records, bytes) else records
                yield from _mcap_records(inner, 0, len(inner), base + p + 8, schemas)
                if cut:  # an uncompressed chunk was read up to the cut
                    raise Damage(base + end, "file ends inside a chunk")
        except Damage:
            raise
        except Exception as err:  # struct, key, decode or decompression errors
            raise Damage(base + pos, f"malformed record ({err})") from None
        pos = stop


def _mcap_str(buf: Any, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    return bytes(buf[pos + 4 : pos + 4 + n]).decode(), pos + 4 + n
