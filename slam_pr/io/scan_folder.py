"""Folders of LiDAR scans, one file per sweep: KITTI ``.bin``, ``.ply`` and ``.pcd``.

Small numpy parsers, because Open3D's readers drop intensity:

* ``.bin``: float32 little-endian ``x y z intensity`` records (KITTI, HORTO-3DLM).
* ``.ply``: ``ascii``, ``binary_little_endian`` and ``binary_big_endian``; any scalar vertex
  properties of any PLY type, with ``x y z`` required and ``intensity`` or ``scalar_intensity``
  (CloudCompare's name) optional. Other elements (faces...) are skipped.
* ``.pcd``: ``DATA ascii``, ``binary`` and ``binary_compressed`` (LZF); fields of any SIZE/TYPE
  and COUNT, with ``x y z`` required and ``intensity`` optional.

Points are in the sensor frame, metres. Non-finite points and points at exactly (0, 0, 0), which
drivers emit for beams with no return, are dropped; a NaN or infinite intensity of a kept point
becomes 0. Files carry no per-point time, so ``Scan.times`` is None.

Stamps: a file alone has none, so :func:`read_scan_file` takes one. :class:`ScanFolder` reads
them from a timestamps file, one stamp per scan in name order (seconds with a decimal point, or
integer nanoseconds): the ``timestamps`` argument, else ``<folder>/timestamps.txt``, else HORTO's
``<folder>/../point_cloud_timestamp.txt`` for a folder named ``point_cloud``. Without one,
scan ``i`` is stamped ``i * period_ns`` (10 Hz by default).
"""

from __future__ import annotations

import re
import struct
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pr_model.horto import parse_stamps
from slam_pr.errors import InputError
from slam_pr.scan import Scan, finite_intensity

EXTENSIONS = (".bin", ".ply", ".pcd")
INTENSITY_NAMES = ("intensity", "scalar_intensity")
DEFAULT_PERIOD_NS = 100_000_000

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _split_header(data: bytes, end: bytes, path: Path) -> tuple[list[str], int]:
    """Header lines (decoded) and the offset of the body, which starts after the ``end`` line."""
    match = re.search(rb"^" + end + rb"[^\n]*\n", data, flags=re.MULTILINE)
    if match is None:
        raise InputError(f"malformed header: no {end.decode()} line", file=path)
    try:
        lines = data[: match.end()].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise InputError("malformed header: not ASCII", file=path) from None
    return [ln.strip() for ln in lines], match.end()


def _unique_names(names: list[str]) -> list[str]:
    # numpy structured dtypes need unique names; PCD pads with repeated "_" fields.
    seen: dict[str, int] = {}
    out = []
    for name in names:
        seen[name] = seen.get(name, 0) + 1
        out.append(name if seen[name] == 1 else f"{name}#{seen[name]}")
    return out


def read_ply(path: Path, data: bytes) -> dict[str, np.ndarray]:
    """Vertex properties of a PLY file, by name (each (N,) in its file type)."""
    lines, body = _split_header(data, b"end_header", path)
    if not lines or lines[0] != "ply":
        raise InputError("malformed header: does not start with 'ply'", file=path)
    fmt = None
    # Each element: (name, record count, [(property, numpy type, list-count type or None)]).
    elements: list[tuple[str, int, list[tuple[str, str, str | None]]]] = []
    for number, line in enumerate(lines[1:-1], start=2):
        tokens = line.split()
        try:
            if not tokens or tokens[0] in ("comment", "obj_info"):
                continue
            if tokens[0] == "format":
                fmt = tokens[1]
            elif tokens[0] == "element":
                elements.append((tokens[1], int(tokens[2]), []))
            elif tokens[0] == "property" and tokens[1] == "list":
                elements[-1][2].append((tokens[4], _PLY_TYPES[tokens[3]], _PLY_TYPES[tokens[2]]))
            elif tokens[0] == "property":
                elements[-1][2].append((tokens[2], _PLY_TYPES[tokens[1]], None))
            else:
                raise ValueError(f"unknown keyword {tokens[0]!r}")
        except (IndexError, KeyError, ValueError) as e:
            raise InputError(f"malformed header, line {number} {line!r}: {e}", file=path) from None
    endian = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
    if fmt not in endian:
        raise InputError(f"malformed header: unknown PLY format {fmt!r}", file=path)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise InputError("malformed header: no vertex element", file=path)
    vertex = names.index("vertex")
    _, count, props = elements[vertex]
    if any(p[2] is not None for p in props):
        raise InputError("unsupported: list property in the vertex element", file=path)
    prop_names = _unique_names([p[0] for p in props])

    if fmt == "ascii":
        rows = data[body:].decode("ascii", errors="replace").splitlines()
        skip = sum(e[1] for e in elements[:vertex])
        if len(rows) < skip + count:
            raise InputError(f"truncated: {count} vertices declared, {max(len(rows) - skip, 0)} present", file=path)
        try:
            table = np.array(" ".join(rows[skip : skip + count]).split(), dtype=np.float64)
            table = table.reshape(count, len(props))
        except ValueError:
            raise InputError(f"malformed vertex data: expected {len(props)} numbers per line", file=path) from None
        return {n: table[:, i].astype(p[1]) for i, (n, p) in enumerate(zip(prop_names, props))}

    order = endian[fmt]
    offset = body
    for _, n_records, eprops in elements[:vertex]:
        offset = _skip_binary_element(data, offset, n_records, eprops, order, path)
    dtype = np.dtype([(n, order + p[1]) for n, p in zip(prop_names, props)])
    if len(data) < offset + count * dtype.itemsize:
        present = (len(data) - offset) // dtype.itemsize
        raise InputError(f"truncated: {count} vertices declared, {present} present", file=path)
    table = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
    return {n: table[n] for n in prop_names}


def _skip_binary_element(data: bytes, offset: int, count: int, props: list, order: str, path: Path) -> int:
    """Offset just past ``count`` records of a binary element that comes before the vertices."""
    if all(p[2] is None for p in props):
        return offset + count * sum(np.dtype(p[1]).itemsize for p in props)
    try:  # variable-length records: walk them (rare before the vertex element)
        for _ in range(count):
            for _, value_type, count_type in props:
                if count_type is None:
                    offset += np.dtype(value_type).itemsize
                    continue
                n = int(np.frombuffer(data, order + count_type, 1, offset)[0])
                offset += np.dtype(count_type).itemsize + n * np.dtype(value_type).itemsize
    except ValueError:
        raise InputError("truncated element before the vertices", file=path) from None
    return offset


def _lzf_decompress(src: bytes, size: int, path: Path) -> bytes:
    """LZF (as PCL writes ``binary_compressed``): literal runs and back-references."""
    out = bytearray(size)
    i = o = 0
    try:
        while i < len(src):
            ctrl = src[i]
            i += 1
            if ctrl < 32:
                run = ctrl + 1
                if o + run > size or i + run > len(src):
                    raise IndexError
                out[o : o + run] = src[i : i + run]
                i, o = i + run, o + run
                continue
            length = ctrl >> 5
            if length == 7:
                length += src[i]
                i += 1
            ref = o - ((ctrl & 0x1F) << 8) - src[i] - 1
            i += 1
            length += 2
            if ref < 0 or o + length > size:
                raise IndexError
            dist = o - ref
            chunk = out[ref:o] if dist < length else out[ref : ref + length]
            out[o : o + length] = (chunk * (length // len(chunk) + 1))[:length]
            o += length
    except IndexError:
        raise InputError("corrupt binary_compressed data", file=path) from None
    if o != size:
        raise InputError(f"corrupt binary_compressed data: {o} of {size} bytes", file=path)
    return bytes(out)


def read_pcd(path: Path, data: bytes) -> dict[str, np.ndarray]:
    """Fields of a PCD file, by name (each (N,) or (N, COUNT) in its file type)."""
    lines, body = _split_header(data, b"DATA", path)
    header: dict[str, list[str]] = {}
    for line in lines:
        tokens = line.split()
        if tokens and not tokens[0].startswith("#"):
            header[tokens[0].upper()] = tokens[1:]
    try:
        names = _unique_names(header["FIELDS"])
        sizes = [int(s) for s in header["SIZE"]]
        types = [t.upper() for t in header["TYPE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
        points = int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
        mode = header["DATA"][0].lower()
        if not len(names) == len(sizes) == len(types) == len(counts):
            raise ValueError("FIELDS, SIZE, TYPE and COUNT differ in length")
        kinds = [{"F": "f", "I": "i", "U": "u"}[t] + str(s) for t, s in zip(types, sizes)]
        fields = [(n, np.dtype("<" + k), c) for n, k, c in zip(names, kinds, counts)]
    except (KeyError, IndexError, ValueError, TypeError) as e:
        raise InputError(f"malformed header: {type(e).__name__} {e}", file=path) from None

    def shaped(a: np.ndarray, c: int) -> np.ndarray:
        return a.reshape(points, c) if c > 1 else a.reshape(points)

    if mode == "ascii":
        width = sum(counts)
        try:
            table = np.array(data[body:].decode("ascii").split(), dtype=np.float64)
            if table.size != points * width:
                raise ValueError
            table = table.reshape(points, width)
        except (UnicodeDecodeError, ValueError):
            raise InputError(f"malformed ascii data: expected {points} lines of {width} numbers", file=path) from None
        starts = np.cumsum([0, *counts])
        return {n: shaped(table[:, s : s + c].astype(dt), c) for (n, dt, c), s in zip(fields, starts)}
    if mode == "binary":
        dtype = np.dtype([(n, dt, (c,)) if c > 1 else (n, dt) for n, dt, c in fields])
        if len(data) < body + points * dtype.itemsize:
            present = (len(data) - body) // dtype.itemsize
            raise InputError(f"truncated: {points} points declared, {present} present", file=path)
        table = np.frombuffer(data, dtype=dtype, count=points, offset=body)
        return {n: table[n] for n, _, _ in fields}
    if mode == "binary_compressed":
        if len(data) < body + 8:
            raise InputError("truncated binary_compressed data", file=path)
        packed, size = struct.unpack_from("<II", data, body)
        raw = _lzf_decompress(data[body + 8 : body + 8 + packed], size, path)
        out, offset = {}, 0
        for n, dt, c in fields:  # column-major: all of one field, then the next
            nbytes = points * c * dt.itemsize
            if offset + nbytes > len(raw):
                raise InputError("truncated binary_compressed data", file=path)
            out[n] = shaped(np.frombuffer(raw, dtype=dt, count=points * c, offset=offset), c)
            offset += nbytes
        return out
    raise InputError(f"malformed header: unknown DATA {mode!r}", file=path)


def read_bin(path: Path, data: bytes) -> dict[str, np.ndarray]:
    """KITTI ``.bin``: float32 little-endian x y z intensity records."""
    if len(data) % 16:
        raise InputError(f"{len(data)} bytes is not a whole number of 16-byte points (truncated?)", file=path)
    table = np.frombuffer(data, dtype="<f4").reshape(-1, 4)
    return {"x": table[:, 0], "y": table[:, 1], "z": table[:, 2], "intensity": table[:, 3]}


_READERS = {".bin": read_bin, ".ply": read_ply, ".pcd": read_pcd}


def read_scan_file(path: str | Path, stamp_ns: int = 0, frame_id: str = "") -> Scan:
    """One scan file as a :class:`Scan` stamped ``stamp_ns``, without no-return points."""
    path = Path(path)
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        raise InputError(f"unknown scan file extension {path.suffix!r} (expected {', '.join(EXTENSIONS)})", file=path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(f"cannot read scan ({e.strerror})", file=path) from e
    fields = {name.lower(): values for name, values in reader(path, data).items()}
    missing = [a for a in "xyz" if a not in fields]
    if missing:
        raise InputError(f"no {'/'.join(missing)} field (has {', '.join(fields)})", file=path)
    several = [a for a in "xyz" if fields[a].ndim != 1]
    if several:
        raise InputError(f"field {'/'.join(several)} has {fields[several[0]].shape[1]} values per point, not 1",
                         file=path)
    points = np.stack([fields[a].astype(np.float64).reshape(-1) for a in "xyz"], axis=1)
    name = next((n for n in INTENSITY_NAMES if n in fields and fields[n].ndim == 1), None)
    intensity = None if name is None else finite_intensity(fields[name])
    keep = np.all(np.isfinite(points), axis=1) & np.any(points != 0.0, axis=1)
    if not keep.any():
        raise InputError(f"no points: {'empty' if not len(points) else f'all {len(points)} are NaN or at the origin'}",
                         file=path)
    return Scan(points[keep], None, None if intensity is None else intensity[keep], int(stamp_ns), frame_id)


def _natural_key(path: Path) -> list[object]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


class ScanFolder:
    """The scan files of a folder in natural name order (``2.ply`` before ``10.ply``).

    Scans are read on access. See the module docstring for how stamps are chosen.
    """

    def __init__(
        self,
        path: str | Path,
        timestamps: str | Path | None = None,
        period_ns: int = DEFAULT_PERIOD_NS,
        frame_id: str = "",
    ) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise InputError("not a folder of scans", file=self.path)
        self.files = sorted(
            (p for p in self.path.iterdir() if p.is_file() and p.suffix.lower() in EXTENSIONS), key=_natural_key
        )
        self.frame_id = frame_id
        self.timestamps_file = Path(timestamps) if timestamps is not None else self._find_timestamps()
        if self.timestamps_file is not None:
            self.stamps_ns = self._read_stamps(self.timestamps_file)
        else:
            self.stamps_ns = np.arange(len(self.files), dtype=np.int64) * int(period_ns)

    def _find_timestamps(self) -> Path | None:
        candidates = [self.path / "timestamps.txt"]
        if self.path.name == "point_cloud":
            candidates.append(self.path.parent / "point_cloud_timestamp.txt")
        return next((c for c in candidates if c.is_file()), None)

    def _read_stamps(self, path: Path) -> np.ndarray:
        try:
            stamps = parse_stamps(path.read_text(encoding="utf-8"), increasing=True)
        except (OSError, UnicodeDecodeError) as e:
            raise InputError(f"cannot read timestamps ({e})", file=path) from e
        except ValueError as e:
            raise InputError(str(e), file=path) from None
        if len(stamps) != len(self.files):
            raise InputError(f"{len(stamps)} stamps for {len(self.files)} scans in {self.path}", file=path)
        return stamps

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> Scan:
        return read_scan_file(self.files[index], int(self.stamps_ns[index]), self.frame_id)

    def __iter__(self) -> Iterator[Scan]:
        for i in range(len(self)):
            yield self[i]


def folder_info(path: str | Path) -> str:
    """``slam-pr info`` of a folder of scans: how many of each kind, where the stamps come from, the
    time span, and the first scan's points (a scan file has no per-point time: no deskewing)."""
    folder = ScanFolder(path)
    if not len(folder):
        raise InputError(f"no scan files ({', '.join(EXTENSIONS)})", file=path)
    kinds = {}
    for f in folder.files:
        kinds[f.suffix.lower()] = kinds.get(f.suffix.lower(), 0) + 1
    stamps = (f"from {folder.timestamps_file}" if folder.timestamps_file is not None else
              f"none (no timestamps.txt): scan i at i x {DEFAULT_PERIOD_NS / 1e9:g} s")
    first = folder[0]
    span = (folder.stamps_ns[-1] - folder.stamps_ns[0]) * 1e-9
    return "\n".join([
        f"folder:   {folder.path}",
        f"scans:    {len(folder)} ({', '.join(f'{n} {k}' for k, n in sorted(kinds.items()))})",
        f"stamps:   {stamps}",
        f"time:     {folder.stamps_ns[0] * 1e-9:.3f} .. {folder.stamps_ns[-1] * 1e-9:.3f} s ({span:.3f} s)",
        f"first scan: {folder.files[0].name}, {len(first.points)} points, "
        f"{'x y z intensity' if first.intensity is not None else 'x y z (no intensity)'} "
        "(no per-point time: the scans are not deskewed)",
    ])


def is_scan_folder(paths) -> bool:
    """``paths`` is one folder of scan files (not a ROS 2 bag folder)."""
    if isinstance(paths, (list, tuple)):
        if len(paths) != 1:
            return False
        paths = paths[0]
    path = Path(paths)
    if not path.is_dir() or (path / "metadata.yaml").exists():
        return False
    try:
        names = [p.suffix.lower() for p in path.iterdir() if p.is_file()]
    except OSError:
        return False
    return any(s in EXTENSIONS for s in names) and not any(s in (".mcap", ".db3") for s in names)


class ScanFolderReader:
    """A :class:`ScanFolder` read the way ``slam-pr map`` reads a bag (:class:`~slam_pr.io.bag.BagReader`'s
    interface: ``paths``, ``name``, ``pointcloud_topic``, ``topics``, ``counts``, ``skipped``,
    ``len`` and iteration). A folder has no other topics (no GNSS, no ground truth) and its scans
    no per-point times, so they are registered without deskewing. With ``skip_bad`` an
    unreadable file is skipped and logged (its index is its place in name order)."""

    TOPIC = "(scan files)"

    def __init__(self, path: str | Path, *, skip_bad: bool = False) -> None:
        from slam_pr.io.bag import SkipLog

        self.folder = ScanFolder(path)
        if not len(self.folder):
            raise InputError(f"no scan files ({', '.join(EXTENSIONS)})", file=path)
        self.paths = (self.folder.path,)
        self.name = str(self.folder.path)
        self.pointcloud_topic = self.TOPIC
        self.topics: dict[str, str] = {}
        self.counts = {self.TOPIC: len(self.folder)}
        self.skip_bad = skip_bad
        self.skipped = SkipLog()

    def __len__(self) -> int:
        return len(self.folder)

    def __iter__(self) -> Iterator[Scan]:
        for index in range(len(self.folder)):
            try:
                yield self.folder[index]
            except InputError as err:
                if not self.skip_bad:
                    raise
                self.skipped.add(self.TOPIC, index, f"{self.folder.files[index].name}: {err.reason}")

    def __enter__(self) -> ScanFolderReader:
        return self

    def __exit__(self, *exc) -> None:
        return None
