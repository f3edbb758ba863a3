"""HORTO-3DLM sequences: read and write the dataset's folder layout.

A sequence folder is either ``<seq>/extracted/`` (as the dataset ships) or ``<seq>/`` itself;
:func:`read_sequence` accepts both and uses ``extracted/`` when it holds ``point_cloud/``::

    point_cloud/0000000.bin      float32 x y z intensity, little-endian, 7-digit names; sensor frame, m
    positions.txt                "x y z" per line (m), one per scan in sorted order
    tf_poses.txt                 16 numbers per line: the row-major 4x4 pose of each scan (optional)
    point_cloud_timestamp.txt    one stamp per scan (optional; format below)
    gps.txt                      three numbers per scan (optional; frame below)
    static_tf.txt                a fixed 4x4 as 16 row-major numbers (optional, read on request)
    point_row_labels.pkl         one int segment id per scan, -1 outside all segments (optional)
    triplet/ground_truth_ar{a}m_nr{n}m_pr{p}m.pkl    {"anchors", "positives", "negatives"}
    eval/ground_truth_loop_range_{r}m.pkl            {"anchors", "positives"}

Decisions where the dataset leaves room:

* Timestamps are written as seconds since the epoch with exactly 9 decimals, formatted from
  integer nanoseconds, so ``1700000000.123456789`` survives exactly. On reading, a token with a
  decimal point or exponent is seconds and a bare integer is nanoseconds (integer seconds cannot
  be told apart, and a 10 Hz LiDAR never has them). :attr:`HortoSequence.timestamps` is int64 ns.
* ``gps.txt`` holds UTM easting, northing, altitude (m) in the published dataset. This module
  neither converts nor checks the frame: it reads the first three numbers of each line (a line of
  two gets altitude 0, as the dataset's own loader does) and writes what it is given. Writers in
  this project that have no UTM converter write local ENU metres of a stated datum instead.
* ``positions.txt`` in the published dataset is already in the row frame of
  :class:`pr_model.row_boxes.RowBoxes` (see there); the writer takes the translations of
  ``poses`` as they come.

Every ``.pkl`` is read with :mod:`pr_model.safe_pickle`, never with ``pickle.load``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Any

import numpy as np

from pr_model.atomic import atomic_path, atomic_write_text
from pr_model.errors import DatasetError
from pr_model.safe_pickle import safe_dump, safe_load

SCAN_DIR = "point_cloud"
POSITIONS = "positions.txt"
POSES = "tf_poses.txt"
TIMESTAMPS = "point_cloud_timestamp.txt"
_TIMESTAMP_ALIASES = (TIMESTAMPS, "point_cloudtimestamp.txt")  # the reference loader's spelling
GPS = "gps.txt"
STATIC_TF = "static_tf.txt"
LABELS = "point_row_labels.pkl"
TRIPLET_DIR = "triplet"
EVAL_DIR = "eval"
OUTSIDE = -1
"""Label of a scan that lies in no segment."""


def triplet_name(anchor_res: float = 0.5, neg_radius: float = 10, pos_radius: float = 2) -> str:
    """File name of a triplet set: anchor spacing, negative and positive radii in metres."""
    return f"ground_truth_ar{anchor_res:g}m_nr{neg_radius:g}m_pr{pos_radius:g}m.pkl"


def eval_name(loop_range: float = 10) -> str:
    """File name of a loop ground truth whose positives lie within ``loop_range`` metres."""
    return f"ground_truth_loop_range_{loop_range:g}m.pkl"


@dataclass
class Triplets:
    """Training triplets; all entries are scan indices into the sequence.

    ``positives[i]`` and ``negatives[i]`` belong to ``anchors[i]``; lists may differ in length.
    """

    anchors: np.ndarray
    positives: list[np.ndarray]
    negatives: list[np.ndarray]


@dataclass
class LoopGroundTruth:
    """Evaluation ground truth: ``positives[i]`` are the earlier revisits of ``anchors[i]``."""

    anchors: np.ndarray
    positives: list[np.ndarray]


@dataclass
class HortoSequence:
    """One sequence, with its per-scan tables loaded and its clouds left on disk.

    Attributes:
        root: the folder that holds ``point_cloud/`` (``.../extracted`` when present).
        scan_paths: the ``.bin`` files in sorted order; scan ``i`` is ``scan_paths[i]``.
        positions: (N, 3) float64 metres, from ``positions.txt``.
        poses: (N, 4, 4) float64 from ``tf_poses.txt``, or None.
        timestamps: (N,) int64 nanoseconds since the epoch, or None.
        labels: (N,) int64 segment ids, -1 outside every segment, or None.
        gps: (N, 3) float64 as in ``gps.txt`` (UTM in the published data), or None.
    """

    root: Path
    scan_paths: list[Path]
    positions: np.ndarray
    poses: np.ndarray | None = None
    timestamps: np.ndarray | None = None
    labels: np.ndarray | None = None
    gps: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.scan_paths)

    def read_scan(self, index: int) -> np.ndarray:
        """(M, 4) float32 x y z intensity of scan ``index``, sensor frame, metres."""
        return read_scan(self.scan_paths[index])

    def iter_scans(self) -> Iterator[np.ndarray]:
        """Each scan in order, read only when reached."""
        for path in self.scan_paths:
            yield read_scan(path)

    def triplet_files(self) -> list[str]:
        return _list_pkl(self.root / TRIPLET_DIR)

    def eval_files(self) -> list[str]:
        return _list_pkl(self.root / EVAL_DIR)


# --- reading -----------------------------------------------------------------------------------


def _natural_key(path: Path) -> list[Any]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def _list_pkl(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.glob("*.pkl")) if folder.is_dir() else []


def resolve_root(path: str | Path) -> Path:
    """The folder holding ``point_cloud/``: ``path/extracted`` if that has one, else ``path``."""
    path = Path(path)
    extracted = path / "extracted"
    return extracted if (extracted / SCAN_DIR).is_dir() else path


def read_scan(path: str | Path) -> np.ndarray:
    """(M, 4) float32 x y z intensity from a KITTI-style ``.bin`` file (sensor frame, metres)."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size % 16:
            raise DatasetError(f"{path}: {size} bytes is not a whole number of 16-byte points (truncated?)")
        return np.fromfile(path, dtype="<f4").reshape(-1, 4)
    except OSError as e:
        raise DatasetError(f"{path}: cannot read scan ({e.strerror})") from e


def _read_rows(path: Path, width: int, *, min_width: int | None = None, finite: bool = True) -> np.ndarray:
    """(rows, width) float64 from a whitespace table; blank and ``#`` lines are skipped.

    Lines with fewer than ``min_width`` numbers are errors; shorter lines are zero-padded and
    longer ones cut to ``width`` only when ``min_width`` is given (the dataset's gps convention).
    With ``finite`` a NaN or infinity is an error naming its line.
    """
    rows: list[list[float]] = []
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise DatasetError(f"{path}: cannot read ({e.strerror})") from e
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: not a text file ({e.reason})") from e
    for number, line in enumerate(text.splitlines(), start=1):
        tokens = line.replace(",", " ").split()
        if not tokens or tokens[0].startswith("#"):
            continue
        lo = width if min_width is None else min_width
        if len(tokens) < lo or (min_width is None and len(tokens) != width):
            raise DatasetError(f"{path}: line {number}: expected {width} numbers, got {len(tokens)}")
        try:
            values = [float(t) for t in tokens[:width]]
        except ValueError:
            raise DatasetError(f"{path}: line {number}: not a number in {line.strip()!r}") from None
        if finite and not all(math.isfinite(v) for v in values):
            raise DatasetError(f"{path}: line {number}: not a finite number in {line.strip()!r}")
        rows.append(values + [0.0] * (width - len(values)))
    return np.asarray(rows, dtype=np.float64).reshape(-1, width)


def parse_stamp_ns(token: str) -> int:
    """Nanoseconds from ``"1700000000.123456789"`` (seconds) or ``"1700000000123456789"`` (ns).

    Decimal arithmetic, not float, so every digit survives; more than 9 decimals round half-even.
    """
    if re.fullmatch(r"[+-]?\d+", token):
        return int(token)
    try:
        seconds = Decimal(token)
    except InvalidOperation:
        raise ValueError(f"not a timestamp: {token!r}") from None
    if not seconds.is_finite():
        raise ValueError(f"not a finite timestamp: {token!r}")
    return int((seconds * 1_000_000_000).to_integral_value())


def format_stamp_ns(ns: int) -> str:
    """Seconds with exactly 9 decimals, by integer arithmetic (no float rounding)."""
    ns = int(ns)
    sign = "-" if ns < 0 else ""
    whole, frac = divmod(abs(ns), 1_000_000_000)
    return f"{sign}{whole}.{frac:09d}"


def parse_stamps(text: str, *, increasing: bool = False) -> np.ndarray:
    """(N,) int64 ns from a timestamps file's text: the first token of each line, as
    :func:`parse_stamp_ns` reads it; blank lines and ``#`` comments are skipped.

    Raises ValueError ``"line N: ..."`` on a token that is not a stamp and, with ``increasing``,
    on a stamp that is not after the previous one.
    """
    stamps: list[int] = []
    for number, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        try:
            stamps.append(parse_stamp_ns(tokens[0]))
        except ValueError as e:
            raise ValueError(f"line {number}: {e}") from None
        if increasing and len(stamps) > 1 and stamps[-1] <= stamps[-2]:
            raise ValueError(f"line {number}: stamp {stamps[-1]} ns is not after the previous one, {stamps[-2]} ns")
    return np.asarray(stamps, dtype=np.int64)


def _read_stamps(path: Path) -> np.ndarray:
    try:
        return parse_stamps(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: cannot read timestamps ({e})") from e
    except ValueError as e:
        raise DatasetError(f"{path}: {e}") from None


def _index_array(value: Any, source: str, what: str, n: int | None) -> np.ndarray:
    """A 1-D int64 array from a list or array of integers; indices checked against ``n``."""
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError) as e:
        raise DatasetError(f"{source}: {what} is not an array of integers ({e})") from None
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1 or (arr.size and not np.issubdtype(arr.dtype, np.number)):
        raise DatasetError(f"{source}: {what} must be a flat list of integers, got shape {arr.shape} {arr.dtype}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise DatasetError(f"{source}: {what} holds non-integer values")
    arr = arr.astype(np.int64)
    if n is not None and arr.size and (arr.min() < 0 or arr.max() >= n):
        bad = int(arr[(arr < 0) | (arr >= n)][0])
        raise DatasetError(f"{source}: {what} has index {bad}, outside the {n} scans of the sequence")
    return arr


def _groups(value: Any, source: str, key: str, count: int, n: int | None) -> list[np.ndarray]:
    if isinstance(value, np.ndarray) and value.ndim == 2:
        value = list(value)
    if not isinstance(value, (list, tuple)) or len(value) != count:
        got = len(value) if isinstance(value, (list, tuple)) else type(value).__name__
        raise DatasetError(f"{source}: '{key}' must hold one list per anchor ({count}), got {got}")
    return [_index_array(v, source, f"{key}[{i}]", n) for i, v in enumerate(value)]


def _check_dict(data: Any, source: str, keys: tuple[str, ...]) -> Mapping[str, Any]:
    if not isinstance(data, Mapping):
        raise DatasetError(f"{source}: expected a dict with keys {', '.join(keys)}, got {type(data).__name__}")
    missing = [k for k in keys if k not in data]
    if missing:
        raise DatasetError(f"{source}: missing key(s) {', '.join(missing)} (has {', '.join(map(str, data))})")
    return data


def as_triplets(data: Any, source: str = "<triplets>", n: int | None = None) -> Triplets:
    """Validate a triplet dict (or :class:`Triplets`) against a sequence of ``n`` scans."""
    if isinstance(data, Triplets):
        data = {"anchors": data.anchors, "positives": data.positives, "negatives": data.negatives}
    d = _check_dict(data, source, ("anchors", "positives", "negatives"))
    anchors = _index_array(d["anchors"], source, "anchors", n)
    return Triplets(
        anchors,
        _groups(d["positives"], source, "positives", len(anchors), n),
        _groups(d["negatives"], source, "negatives", len(anchors), n),
    )


def as_loop_ground_truth(data: Any, source: str = "<eval>", n: int | None = None) -> LoopGroundTruth:
    """Validate an eval dict (or :class:`LoopGroundTruth`) against a sequence of ``n`` scans."""
    if isinstance(data, LoopGroundTruth):
        data = {"anchors": data.anchors, "positives": data.positives}
    d = _check_dict(data, source, ("anchors", "positives"))
    anchors = _index_array(d["anchors"], source, "anchors", n)
    return LoopGroundTruth(anchors, _groups(d["positives"], source, "positives", len(anchors), n))


def read_sequence(path: str | Path) -> HortoSequence:
    """Open a sequence: list its scans and load its per-scan tables (not the clouds)."""
    root = resolve_root(path)
    scan_dir = root / SCAN_DIR
    if not scan_dir.is_dir():
        raise DatasetError(f"{root}: no {SCAN_DIR}/ folder here or in {Path(path) / 'extracted'}")
    scan_paths = sorted(scan_dir.glob("*.bin"), key=_natural_key)
    n = len(scan_paths)

    def check(arr: np.ndarray, name: str) -> np.ndarray:
        if len(arr) != n:
            raise DatasetError(f"{root / name}: {len(arr)} entries for {n} scans in {scan_dir}")
        return arr

    if not (root / POSITIONS).is_file():
        raise DatasetError(f"{root}: missing {POSITIONS}")
    positions = check(_read_rows(root / POSITIONS, 3), POSITIONS)
    poses = None
    if (root / POSES).is_file():
        poses = check(_read_rows(root / POSES, 16), POSES).reshape(-1, 4, 4)
    timestamps = None
    stamp_file = next((root / a for a in _TIMESTAMP_ALIASES if (root / a).is_file()), None)
    if stamp_file is not None:
        timestamps = check(_read_stamps(stamp_file), stamp_file.name)
    gps = None
    if (root / GPS).is_file():  # NaN allowed: a NavSatFix without altitude has a NaN one
        gps = check(_read_rows(root / GPS, 3, min_width=2, finite=False), GPS)
    labels = None
    if (root / LABELS).is_file():
        labels = check(_index_array(safe_load(root / LABELS), str(root / LABELS), "labels", None), LABELS)
        if labels.size and labels.min() < OUTSIDE:
            raise DatasetError(f"{root / LABELS}: label {int(labels.min())} is below -1")
    return HortoSequence(root, scan_paths, positions, poses, timestamps, labels, gps)


def _pick(folder: Path, name: str | None, kind: str) -> Path:
    available = _list_pkl(folder)
    if name is not None:
        file = name if name.endswith(".pkl") else f"{name}.pkl"
        if file not in available:
            raise DatasetError(f"{folder}: no {kind} file {file}; available: {', '.join(available) or 'none'}")
        return folder / file
    if len(available) != 1:
        raise DatasetError(
            f"{folder}: {len(available)} {kind} files ({', '.join(available) or 'none'}); name one"
        )
    return folder / available[0]


def _as_sequence(seq: HortoSequence | str | Path) -> HortoSequence:
    return seq if isinstance(seq, HortoSequence) else read_sequence(seq)


def read_triplets(seq: HortoSequence | str | Path, name: str | None = None) -> Triplets:
    """Triplets from ``triplet/``: the only file there, or the one called ``name``."""
    seq = _as_sequence(seq)
    path = _pick(seq.root / TRIPLET_DIR, name, "triplet")
    return as_triplets(safe_load(path), str(path), len(seq))


def read_eval(seq: HortoSequence | str | Path, name: str | None = None) -> LoopGroundTruth:
    """Loop ground truth from ``eval/``: the only file there, or the one called ``name``."""
    seq = _as_sequence(seq)
    path = _pick(seq.root / EVAL_DIR, name, "eval")
    return as_loop_ground_truth(safe_load(path), str(path), len(seq))


def read_static_tf(seq: HortoSequence | str | Path) -> np.ndarray | None:
    """The 4x4 in ``static_tf.txt`` (16 row-major numbers), or None when absent."""
    root = seq.root if isinstance(seq, HortoSequence) else resolve_root(seq)
    path = root / STATIC_TF
    if not path.is_file():
        return None
    values = _read_rows(path, 16)
    if len(values) != 1:
        raise DatasetError(f"{path}: expected one line of 16 numbers, got {len(values)} lines")
    return values.reshape(4, 4)


# --- writing -----------------------------------------------------------------------------------


def _lines(rows: np.ndarray) -> str:
    # repr is the shortest text that reads back to the same float.
    return "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in rows)


def _group_lists(groups: list[np.ndarray]) -> list[np.ndarray]:
    return [np.asarray(g, dtype=np.int64) for g in groups]


def write_sequence(
    root: str | Path,
    scans: Iterable[np.ndarray],
    poses: np.ndarray,
    timestamps: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    gps: np.ndarray | None = None,
    triplets: Triplets | Mapping[str, Triplets] | None = None,
    eval: LoopGroundTruth | Mapping[str, LoopGroundTruth] | None = None,  # noqa: A002 - dataset's name
    *,
    static_tf: np.ndarray | None = None,
    overwrite: bool = False,
) -> HortoSequence:
    """Write a sequence folder at ``root`` (flat layout, no ``extracted/``) and open it.

    Args:
        scans: (M, 4) x y z intensity per scan, sensor frame, metres; consumed once, in order.
        poses: (N, 4, 4) pose of each scan; ``positions.txt`` gets their translations.
        timestamps: (N,) int nanoseconds since the epoch.
        labels: (N,) segment id per scan, -1 outside every segment.
        gps: (N, 3) metres; UTM easting/northing/altitude, or ENU of a datum the caller records.
        triplets, eval: one set (written under :func:`triplet_name` / :func:`eval_name` defaults)
            or a mapping from file name to set.

    The folder is built beside ``root`` and moved into place only when complete, so an
    interrupted write leaves no half sequence. An existing non-empty ``root`` is an error unless
    ``overwrite``, in which case it is replaced whole.
    """
    root = Path(root)
    if root.exists() and any(root.iterdir()) and not overwrite:
        raise DatasetError(f"{root}: exists and is not empty (pass overwrite=True to replace it)")
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (N, 4, 4), got {poses.shape}")
    n = len(poses)
    for name, arr, shape in (("timestamps", timestamps, (n,)), ("labels", labels, (n,)), ("gps", gps, (n, 3))):
        if arr is not None and np.shape(arr) != shape:
            raise ValueError(f"{name} must have shape {shape} for {n} poses, got {np.shape(arr)}")
    triplet_sets = {triplet_name(): triplets} if isinstance(triplets, Triplets) else dict(triplets or {})
    eval_sets = {eval_name(): eval} if isinstance(eval, LoopGroundTruth) else dict(eval or {})
    checked_triplets = {k: as_triplets(v, k, n) for k, v in triplet_sets.items()}
    checked_eval = {k: as_loop_ground_truth(v, k, n) for k, v in eval_sets.items()}

    with atomic_path(root, directory=True) as tmp:
        (tmp / SCAN_DIR).mkdir()
        count = 0
        for count, scan in enumerate(scans, start=1):
            scan = np.asarray(scan)
            if scan.ndim != 2 or scan.shape[1] != 4:
                raise ValueError(f"scan {count - 1} must be (M, 4) x y z intensity, got {scan.shape}")
            if count > n:
                raise ValueError(f"more scans than the {n} poses")
            with atomic_path(tmp / SCAN_DIR / f"{count - 1:07d}.bin") as f:
                scan.astype("<f4").tofile(f)
        if count != n:
            raise ValueError(f"{count} scans for {n} poses")
        atomic_write_text(tmp / POSITIONS, _lines(poses[:, :3, 3]))
        atomic_write_text(tmp / POSES, _lines(poses.reshape(n, 16)))
        if timestamps is not None:
            atomic_write_text(tmp / TIMESTAMPS, "".join(format_stamp_ns(t) + "\n" for t in timestamps))
        if gps is not None:
            atomic_write_text(tmp / GPS, _lines(np.asarray(gps, dtype=np.float64)))
        if static_tf is not None:
            atomic_write_text(tmp / STATIC_TF, _lines(np.asarray(static_tf, dtype=np.float64).reshape(1, 16)))
        if labels is not None:
            ids = _index_array(labels, "labels", "labels", None)
            if ids.size and ids.min() < OUTSIDE:
                raise ValueError(f"label {int(ids.min())} is below -1")
            # int32 as the dataset's own label tool writes them.
            safe_dump(ids.astype(np.int32), tmp / LABELS)
        for name, t in checked_triplets.items():
            safe_dump(
                {"anchors": np.asarray(t.anchors, dtype=np.int64), "positives": _group_lists(t.positives),
                 "negatives": _group_lists(t.negatives)},
                tmp / TRIPLET_DIR / (name if name.endswith(".pkl") else f"{name}.pkl"),
            )
        for name, e in checked_eval.items():
            safe_dump(
                {"anchors": np.asarray(e.anchors, dtype=np.int64), "positives": _group_lists(e.positives)},
                tmp / EVAL_DIR / (name if name.endswith(".pkl") else f"{name}.pkl"),
            )
    return read_sequence(root)
