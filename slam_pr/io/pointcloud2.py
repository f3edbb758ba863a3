"""``sensor_msgs/PointCloud2`` <-> :class:`slam_pr.scan.Scan`, for any point layout.

Decoding builds one numpy structured dtype from the message's ``PointField`` list (offsets,
datatypes 1-8, ``count``, byte order, ``point_step``) and views ``data`` through it with
strides ``(row_step, point_step)``, so padding inside a point and at the end of each row of an
organised cloud is skipped without copying or per-point Python loops.

Points
    ``x``, ``y``, ``z`` (any datatype, first element when ``count > 1``) become float64 metres in
    the sensor frame (``header.frame_id``). Points with a non-finite coordinate, and points at
    exactly (0, 0, 0) (the "no return" value of many drivers), are dropped; times and intensity
    are filtered with the same mask, so they stay aligned with the points.

Per-point time
    Taken from the first field present among :data:`TIME_FIELDS`: ``t`` (Ouster), ``time``
    (Velodyne), ``timestamp`` (Hesai, Robosense, Livox ROS 2), ``offset_time`` (Livox). Units:

    - integer datatypes: nanoseconds relative to ``header.stamp`` (Ouster ``t`` uint32,
      Livox ``offset_time`` uint32), within :data:`MAX_SWEEP_S` of it; 32-bit integers cannot
      hold absolute nanoseconds, and such values are rejected rather than read as offsets.
    - float datatypes, tried in this order on the kept points' values ``v``:

      1. every ``|v| <= MAX_SWEEP_S``: seconds relative to the stamp (Velodyne ``time``). This
         wins when the stamp itself is under a few seconds (simulated data starting at 0).
      2. median within :data:`ABSOLUTE_WINDOW_S` of the stamp in seconds: absolute seconds;
         the stamp is subtracted.
      3. median within :data:`ABSOLUTE_WINDOW_S` of the stamp in nanoseconds: absolute
         nanoseconds; the stamp is subtracted and the result scaled to seconds.

      Absolute times must be resolved to 0.1 ms by their datatype: float32 holds an epoch time
      to 128 s, and is rejected.

    The result, ``Scan.times``, is float64 seconds relative to ``header.stamp``. It must be
    finite, span at most :data:`MAX_SWEEP_S` (a sweep lasts about 0.1 s) and lie within
    :data:`ABSOLUTE_WINDOW_S` of the stamp; otherwise the cloud is rejected with an
    :class:`~slam_pr.errors.InputError` rather than guessed at. No time field: ``times`` is None.

Intensity
    The first field present among :data:`INTENSITY_FIELDS` (``intensity``, ``i``,
    ``reflectivity``), as float32 in the sensor's own units; None when there is none. A NaN or
    infinite intensity of a point with valid x, y, z becomes 0, and the point is kept.

Encoding (:func:`encode`) is the inverse for simulated data: a structured array whose dtype,
padding included, becomes the ``PointField`` list.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from slam_pr.errors import InputError
from slam_pr.scan import Scan, finite_intensity

TIME_FIELDS: tuple[str, ...] = ("t", "time", "timestamp", "offset_time")
"""Per-point time field names, in order of preference."""

INTENSITY_FIELDS: tuple[str, ...] = ("intensity", "i", "reflectivity")
"""Intensity field names, in order of preference."""

MAX_SWEEP_S = 1.0
"""Longest accepted span of per-point times in one cloud, seconds."""

ABSOLUTE_WINDOW_S = 10.0
"""How far (seconds) absolute per-point times may lie from ``header.stamp``; tolerates stamps
taken at reception and small clock offsets, but not a wrong unit."""

DATATYPES: dict[int, np.dtype] = {
    1: np.dtype(np.int8),
    2: np.dtype(np.uint8),
    3: np.dtype(np.int16),
    4: np.dtype(np.uint16),
    5: np.dtype(np.int32),
    6: np.dtype(np.uint32),
    7: np.dtype(np.float32),
    8: np.dtype(np.float64),
}
"""``sensor_msgs/PointField`` datatype constants -> numpy dtypes (native order)."""

_DATATYPE_OF = {(dt.kind, dt.itemsize): code for code, dt in DATATYPES.items()}


def velodyne_dtype() -> np.dtype:
    """Point layout of the ROS ``velodyne_pointcloud`` driver (XYZIRT), 22 bytes, packed.

    x, y, z (metres), intensity: float32; ring: uint16; time: float32 seconds relative to the
    stamp. ``time`` sits at the unaligned offset 18, as the driver writes it.
    """
    return np.dtype(
        {
            "names": ["x", "y", "z", "intensity", "ring", "time"],
            "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
            "offsets": [0, 4, 8, 12, 16, 18],
            "itemsize": 22,
        }
    )


def ouster_dtype() -> np.dtype:
    """Point layout of ``ouster-ros`` (the default ``PointOS``), 48 bytes with padding.

    x, y, z (metres) float32 at 0, 4, 8; intensity float32 at 16; t uint32 nanoseconds relative
    to the stamp at 20; reflectivity, ring, ambient uint16 at 24, 26, 28; range uint32 mm at 32.
    """
    return np.dtype(
        {
            "names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
            "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "<u2", "<u4"],
            "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32],
            "itemsize": 48,
        }
    )


def stamp_of(msg: Any) -> int:
    """``msg.header.stamp`` in nanoseconds since the epoch (exact integer arithmetic)."""
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def decode(
    msg: Any,
    *,
    file: str | None = None,
    topic: str | None = None,
    index: int | None = None,
    allow_empty: bool = False,
) -> Scan:
    """Decode a deserialized PointCloud2 (ROS 1 or ROS 2 rosbags class) into a :class:`Scan`.

    ``file``, ``topic`` and ``index`` only label errors. With ``allow_empty`` a cloud with no
    valid point gives an empty Scan instead of an error.

    Raises:
        InputError: inconsistent sizes, missing x/y/z, a field beyond ``point_step``, an unknown
            datatype, uninterpretable per-point times, or no valid point (unless allowed).
    """

    def fail(reason: str) -> InputError:
        return InputError(reason, file=file, topic=topic, index=index)

    stamp_ns = stamp_of(msg)
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    buf = _as_bytes(msg.data)
    order = ">" if msg.is_bigendian else "<"

    fields: dict[str, tuple[np.dtype, int]] = {}
    for f in msg.fields:
        base = DATATYPES.get(int(f.datatype))
        if base is None:
            raise fail(f"field {f.name!r} has unknown datatype {f.datatype}")
        count = max(int(f.count), 1)  # some drivers write count 0 for scalars
        if f.offset + base.itemsize * count > point_step:
            raise fail(
                f"field {f.name!r} (offset {f.offset}, {base.itemsize * count} bytes) "
                f"extends beyond point_step {point_step}"
            )
        dt = base.newbyteorder(order)
        fields.setdefault(f.name, (dt if count == 1 else np.dtype((dt, (count,))), int(f.offset)))
    if missing := [axis for axis in "xyz" if axis not in fields]:
        raise fail(f"no {'/'.join(missing)} field (fields: {', '.join(fields) or 'none'})")
    if width * point_step > row_step:
        raise fail(f"row_step {row_step} is less than width {width} x point_step {point_step}")
    if len(buf) != height * row_step:
        raise fail(
            f"data has {len(buf)} bytes, expected height {height} x row_step {row_step} "
            f"= {height * row_step}"
        )

    time_name = next((n for n in TIME_FIELDS if n in fields), None)
    inten_name = next((n for n in INTENSITY_FIELDS if n in fields), None)
    wanted = ["x", "y", "z"] + [n for n in (time_name, inten_name) if n is not None]
    if height * width == 0:
        cols: dict[str, np.ndarray] = {n: np.empty(0, fields[n][0].base) for n in wanted}
    else:
        view_dtype = np.dtype(
            {
                "names": wanted,
                "formats": [fields[n][0] for n in wanted],
                "offsets": [fields[n][1] for n in wanted],
                "itemsize": point_step,
            }
        )
        grid = np.ndarray(
            (height, width), view_dtype, buffer=buf, strides=(row_step, point_step)
        )
        cols = {n: _first(grid[n]).reshape(-1) for n in wanted}

    x, y, z = (cols[a].astype(np.float64) for a in "xyz")
    keep = np.isfinite(x) & np.isfinite(y) & np.isfinite(z) & ((x != 0) | (y != 0) | (z != 0))
    points = np.empty((int(np.count_nonzero(keep)), 3))
    for k, axis in enumerate((x, y, z)):
        points[:, k] = axis[keep]
    if len(points) == 0 and not allow_empty:
        total = height * width
        if total == 0:
            raise fail("empty cloud (no points)")
        raise fail(f"empty cloud: none of its {total} points is finite and non-zero")

    times = None
    if time_name is not None:
        times = _relative_times(cols[time_name][keep], msg.header.stamp, time_name, fail)
    intensity = None if inten_name is None else finite_intensity(cols[inten_name][keep])
    return Scan(points, times, intensity, stamp_ns, str(msg.header.frame_id))


def _as_bytes(data: Any) -> np.ndarray:
    """``PointCloud2.data`` (ndarray, bytes-like or list of ints) as a flat uint8 array."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        return np.frombuffer(data, dtype=np.uint8)
    return np.ascontiguousarray(data, dtype=np.uint8).reshape(-1)


def _first(column: np.ndarray) -> np.ndarray:
    """First element of a field with ``count > 1`` (shape (H, W, count)); the field otherwise."""
    return column[..., 0] if column.ndim == 3 else column


def _relative_times(raw: np.ndarray, stamp: Any, name: str, fail: Any) -> np.ndarray:
    """Per-point times (kept points) -> float64 seconds relative to the stamp; rules above."""
    sec, nanosec = float(stamp.sec), float(stamp.nanosec)
    if len(raw) == 0:
        return np.empty(0, np.float64)
    if raw.dtype.kind in "iu":
        rel = raw.astype(np.float64) * 1e-9
        unit = "relative ns"
        if float(np.abs(rel).max()) > MAX_SWEEP_S:
            raise fail(f"per-point time field {name!r} ({raw.dtype}) is integer, so nanoseconds relative to "
                       f"header.stamp, but reaches {float(np.abs(rel).max()):.6g} s, beyond one sweep "
                       f"({MAX_SWEEP_S} s): absolute times cut to {raw.dtype.itemsize * 8} bits?")
    else:
        v = raw.astype(np.float64)
        if not np.isfinite(v).all():
            raise fail(f"per-point time field {name!r} has non-finite values")
        med = float(np.median(v))
        if float(np.abs(v).max()) <= MAX_SWEEP_S:
            rel, unit = v, "relative s"
        elif abs(med - (sec + nanosec * 1e-9)) <= ABSOLUTE_WINDOW_S:
            # Subtract whole and fractional seconds apart to keep float64 precision.
            rel, unit = (v - sec) - nanosec * 1e-9, "absolute s"
        elif abs(med - (sec * 1e9 + nanosec)) <= ABSOLUTE_WINDOW_S * 1e9:
            rel, unit = ((v - sec * 1e9) - nanosec) * 1e-9, "absolute ns"
        else:
            raise fail(
                f"per-point time field {name!r} ({raw.dtype}, median {med:.6g}) is neither "
                f"relative seconds within {MAX_SWEEP_S} s nor absolute seconds/nanoseconds "
                f"within {ABSOLUTE_WINDOW_S} s of header.stamp {sec + nanosec * 1e-9:.9f}"
            )
    if unit in ("absolute s", "absolute ns"):
        seconds = 1e-9 if unit == "absolute ns" else 1.0
        step = float(np.spacing(np.abs(np.asarray(med, dtype=raw.dtype)))) * seconds
        if step > 1e-4:  # float32 holds an epoch time to 128 s: the sweep's times would all be one value
            raise fail(f"per-point time field {name!r} holds {unit.split()[1]} since the epoch in {raw.dtype}, "
                       f"which resolves them to {step:.3g} s only: no sweep can be deskewed from it")
    span = float(rel.max() - rel.min())
    if span > MAX_SWEEP_S:
        raise fail(
            f"per-point time field {name!r} read as {unit} spans {span:.6g} s "
            f"(more than {MAX_SWEEP_S} s for one sweep)"
        )
    if float(np.abs(rel).max()) > ABSOLUTE_WINDOW_S:
        raise fail(
            f"per-point time field {name!r} read as {unit} lies up to "
            f"{float(np.abs(rel).max()):.6g} s from header.stamp"
        )
    return rel


def encode(
    records: np.ndarray,
    *,
    stamp_ns: int,
    frame_id: str,
    msg_type: type,
    seq: int = 0,
) -> Any:
    """Build a PointCloud2 message from a structured array.

    Args:
        records: structured array, shape (N,) for an unorganised cloud or (H, W) for an
            organised one. Its dtype (names, offsets, itemsize, byte order, sub-array counts)
            becomes the ``PointField`` list and ``point_step``; it must have x, y and z.
        stamp_ns: ``header.stamp`` in nanoseconds since the epoch (>= 0).
        frame_id: ``header.frame_id``, the sensor frame.
        msg_type: the ``sensor_msgs/msg/PointCloud2`` class of the typestore that will
            serialize the message (ROS 1 or ROS 2; the header and field classes are taken
            from the same store).
        seq: ``header.seq`` where the header has one (ROS 1).

    Returns:
        An instance of ``msg_type``. ``is_dense`` is True when every x, y, z is finite.
    """
    dtype = records.dtype
    if dtype.names is None or not {"x", "y", "z"} <= set(dtype.names):
        raise ValueError(f"records need a structured dtype with x, y, z, got {dtype}")
    if records.ndim not in (1, 2):
        raise ValueError(f"records must be (N,) or (H, W), got shape {records.shape}")
    if stamp_ns < 0:
        raise ValueError(f"stamp_ns must be >= 0, got {stamp_ns}")
    height, width = (1, records.shape[0]) if records.ndim == 1 else records.shape

    header_cls = _field_class(msg_type, "header")
    time_cls = _field_class(header_cls, "stamp")
    field_cls = _field_class(msg_type, "fields")
    fields = []
    orders = set()
    for name in dtype.names:
        ftype, offset = dtype.fields[name][:2]
        base = ftype.base
        code = _DATATYPE_OF.get((base.kind, base.itemsize))
        if code is None:
            raise ValueError(f"field {name!r} has dtype {base}, which PointField cannot express")
        if base.itemsize > 1:
            orders.add(sys.byteorder == "big" if base.byteorder == "=" else base.byteorder == ">")
        count = int(np.prod(ftype.shape)) if ftype.shape else 1
        fields.append(field_cls(name=name, offset=int(offset), datatype=code, count=count))
    if len(orders) > 1:
        raise ValueError("records mix little- and big-endian fields")

    flat = np.ascontiguousarray(records).reshape(-1)
    xyz_finite = all(np.isfinite(flat[a]).all() for a in "xyz")
    header_args: dict[str, Any] = {
        "stamp": time_cls(sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000)),
        "frame_id": frame_id,
    }
    if "seq" in header_cls.__dataclass_fields__:
        header_args["seq"] = seq
    return msg_type(
        header=header_cls(**header_args),
        height=int(height),
        width=int(width),
        fields=fields,
        is_bigendian=bool(orders.pop()) if orders else False,
        point_step=dtype.itemsize,
        row_step=dtype.itemsize * int(width),
        data=flat.view(np.uint8),
        is_dense=bool(xyz_finite),
    )


def _field_class(cls: type, field: str) -> type:
    """Class of a message field (``list[...]`` element for sequences), from ``cls``'s module.

    rosbags keeps the classes of one typestore in one module and names field types there as
    strings, so the sibling class is looked up by name rather than imported.
    """
    name = str(cls.__dataclass_fields__[field].type)  # type: ignore[attr-defined]
    if name.startswith("list[") and name.endswith("]"):
        name = name[5:-1]
    return getattr(sys.modules[cls.__module__], name)
