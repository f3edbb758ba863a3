"""PointCloud2 decoding of hand-built layouts, and encode -> decode round trips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slam_pr.errors import InputError
from slam_pr.io.bag_writer import BagWriter
from slam_pr.io.pointcloud2 import decode, encode, ouster_dtype, velodyne_dtype

TS1 = BagWriter(Path("unused.bag"), "ros1").typestore
TS2 = BagWriter(Path("unused"), "ros2").typestore
STAMP = 1_700_000_000_250_000_000  # 1700000000.25 s
STAMP_S = STAMP * 1e-9

# Written out here rather than taken from the module, so a wrong table there fails the tests.
CODES = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}


def hand_cloud(records, *, row_pad=0, stamp_ns=STAMP, ts=TS2, fields=None, point_step=None):
    """A PointCloud2 whose PointFields and bytes are laid out here, independently of encode()."""
    types = ts.types
    organised = records.ndim == 2
    height, width = records.shape if organised else (1, len(records))
    dt = records.dtype
    if fields is None:
        fields = []
        for name in dt.names:
            ftype, offset = dt.fields[name][:2]
            base = ftype.base
            count = int(np.prod(ftype.shape)) if ftype.shape else 1
            fields.append((name, offset, CODES[f"{base.kind}{base.itemsize}"], count))
    big = any(dt.fields[n][0].base.byteorder == ">" for n in dt.names)
    rows = np.ascontiguousarray(records).reshape(height, width)
    data = b"".join(row.tobytes() + b"\xab" * row_pad for row in rows)
    header = types["std_msgs/msg/Header"]
    stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    hdr = header(seq=0, stamp=stamp, frame_id="lidar") if "seq" in header.__dataclass_fields__ \
        else header(stamp=stamp, frame_id="lidar")
    pf = types["sensor_msgs/msg/PointField"]
    return types["sensor_msgs/msg/PointCloud2"](
        header=hdr, height=height, width=width,
        fields=[pf(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
        is_bigendian=big, point_step=point_step or dt.itemsize,
        row_step=width * dt.itemsize + row_pad, data=np.frombuffer(data, np.uint8), is_dense=False,
    )


def structured(names, formats, offsets, itemsize, n):
    return np.zeros(n, np.dtype({"names": names, "formats": formats, "offsets": offsets,
                                 "itemsize": itemsize}))


@pytest.mark.parametrize("code", list(CODES))
@pytest.mark.parametrize("order", ["<", ">"])
def test_every_datatype_and_byte_order_decodes_xyz(code, order):
    fmt = order + code if code[1] != "1" else code
    rec = structured(["x", "y", "z"], [fmt] * 3, [0, 8, 16], 24, 5)
    rec["x"], rec["y"], rec["z"] = np.arange(1, 6), np.arange(2, 7), [3, 4, 5, 6, 7]
    scan = decode(hand_cloud(rec))
    assert scan.points.dtype == np.float64
    np.testing.assert_array_equal(scan.points, np.stack([rec["x"], rec["y"], rec["z"]], 1))
    assert scan.stamp_ns == STAMP and scan.frame_id == "lidar"
    assert scan.times is None and scan.intensity is None


def test_big_endian_with_padding_unaligned_offsets_and_count():
    # z before x, an unaligned time, a 3-element normal field and a trailing pad.
    rec = structured(["z", "normal", "x", "y", "time", "intensity"],
                     [">f4", (">f4", (3,)), ">f8", ">f4", ">f4", ">u2"],
                     [0, 4, 17, 25, 29, 34], 40, 4)
    rec["x"], rec["y"], rec["z"] = [1.5, 2.5, 3.5, 4.5], [-1, -2, -3, -4], [7, 8, 9, 10]
    rec["time"] = [0.0, 0.01, 0.02, 0.03]
    rec["intensity"] = [10, 20, 300, 4000]
    rec["normal"] = 99.0
    msg = hand_cloud(rec)
    assert msg.is_bigendian
    scan = decode(msg)
    np.testing.assert_array_equal(scan.points[:, 0], rec["x"])
    np.testing.assert_array_equal(scan.points[:, 2], rec["z"])
    np.testing.assert_allclose(scan.times, rec["time"].astype(np.float64), rtol=0, atol=1e-9)
    assert scan.intensity.dtype == np.float32
    np.testing.assert_array_equal(scan.intensity, [10, 20, 300, 4000])


def test_organised_cloud_with_row_padding_and_nans_keeps_times_and_intensity_aligned():
    h, w = 4, 7
    rec = np.zeros((h, w), ouster_dtype())
    col = np.arange(h * w, dtype=np.float32).reshape(h, w)
    rec["x"] = col + 1.0
    rec["y"], rec["z"] = 2.0, 3.0
    rec["t"] = (col * 1000).astype(np.uint32)  # ns: t = 1000 * (x - 1)
    rec["intensity"] = col * 2 + 5
    rec["x"][0, 1] = np.nan
    rec["y"][1, 3] = np.inf
    rec["z"][2, 6] = np.nan
    rec[3, 0]["x"] = rec[3, 0]["y"] = rec[3, 0]["z"] = 0.0  # "no return" at the origin
    scan = decode(hand_cloud(rec, row_pad=12))
    assert len(scan) == h * w - 4
    x = scan.points[:, 0]
    np.testing.assert_allclose(scan.times, (x - 1) * 1e-6, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(scan.intensity, ((x - 1) * 2 + 5).astype(np.float32))
    assert np.isfinite(scan.points).all() and not (scan.points == 0).all(axis=1).any()
    # Row-major order is kept.
    assert (np.diff(x) > 0).all()


def test_a_nan_or_infinite_intensity_keeps_its_point_with_intensity_zero():
    """Geometry does not depend on intensity: the point stays, with times still aligned, and the
    descriptor sees 0 (as for a scan without intensity), not a NaN."""
    rec = np.zeros(5, velodyne_dtype())
    rec["x"], rec["y"], rec["z"] = np.arange(1, 6), 2.0, 3.0
    rec["time"] = np.linspace(0.0, 0.04, 5)
    rec["intensity"] = [10, np.nan, 30, np.inf, -np.inf]
    rec["x"][2] = np.nan  # a point without geometry is still dropped, intensity and all
    scan = decode(hand_cloud(rec))
    np.testing.assert_array_equal(scan.points[:, 0], [1, 2, 4, 5])
    np.testing.assert_array_equal(scan.intensity, np.array([10, 0, 0, 0], np.float32))
    np.testing.assert_allclose(scan.times, rec["time"][[0, 1, 3, 4]], atol=1e-9)


@pytest.mark.parametrize(
    ("name", "fmt", "raw", "expected"),
    [
        ("t", "<u4", [0, 50_000_000, 99_000_000], [0.0, 0.05, 0.099]),  # Ouster, ns relative
        ("offset_time", "<u4", [0, 1_000, 100_000_000], [0.0, 1e-6, 0.1]),  # Livox, ns relative
        ("time", "<f4", [-0.1, -0.05, 0.0], [-0.1, -0.05, 0.0]),  # Velodyne, s relative, stamp at end
        ("timestamp", "<f8", [STAMP_S - 0.05, STAMP_S, STAMP_S + 0.049], [-0.05, 0.0, 0.049]),
        ("timestamp", "<f8", [STAMP - 5e7, STAMP + 0.0, STAMP + 9.9e7], [-0.05, 0.0, 0.099]),
        ("time", "<f8", [0.0, 0.03, 0.06], [0.0, 0.03, 0.06]),
    ],
    ids=["t-u32-ns", "offset_time-u32-ns", "time-f32-rel-s", "timestamp-abs-s", "timestamp-abs-ns",
         "time-f64-rel-s"],
)
def test_time_fields_and_units_become_seconds_relative_to_stamp(name, fmt, raw, expected):
    rec = structured(["x", "y", "z", name], ["<f4", "<f4", "<f4", fmt], [0, 4, 8, 12], 20, 3)
    rec["x"] = [1, 2, 3]
    rec[name] = raw
    scan = decode(hand_cloud(rec))
    assert scan.times.dtype == np.float64
    tol = 1e-6 if fmt == "<f8" else 1e-7  # absolute float64 seconds resolve ~0.24 us at 1.7e9
    np.testing.assert_allclose(scan.times, expected, rtol=0, atol=tol)


def test_small_stamp_prefers_relative_seconds():
    rec = structured(["x", "y", "z", "time"], ["<f4"] * 4, [0, 4, 8, 12], 16, 2)
    rec["x"], rec["time"] = [1, 2], [0.0, 0.1]
    scan = decode(hand_cloud(rec, stamp_ns=500_000_000))  # simulated data stamped at 0.5 s
    np.testing.assert_allclose(scan.times, [0.0, 0.1], atol=1e-7)


def test_time_field_preference_order():
    rec = structured(["x", "y", "z", "timestamp", "t"], ["<f4", "<f4", "<f4", "<f8", "<u4"],
                     [0, 4, 8, 12, 20], 24, 2)
    rec["x"], rec["t"], rec["timestamp"] = [1, 2], [0, 20_000_000], [STAMP_S, STAMP_S + 0.5]
    np.testing.assert_allclose(decode(hand_cloud(rec)).times, [0.0, 0.02], atol=1e-12)


@pytest.mark.parametrize(
    ("names", "expected"),
    [(["intensity", "reflectivity"], "intensity"), (["i"], "i"), (["reflectivity"], "reflectivity")],
)
def test_intensity_field_preference(names, expected):
    fields = ["x", "y", "z"] + names
    rec = structured(fields, ["<f4"] * len(fields), [4 * k for k in range(len(fields))],
                     4 * len(fields), 2)
    rec["x"] = [1, 2]
    for k, name in enumerate(names):
        rec[name] = [10 * (k + 1), 11 * (k + 1)]
    scan = decode(hand_cloud(rec))
    np.testing.assert_array_equal(scan.intensity, rec[expected])


def test_bad_times_are_rejected():
    rec = structured(["x", "y", "z", "time"], ["<f4", "<f4", "<f4", "<f8"], [0, 4, 8, 12], 20, 2)
    rec["x"] = [1, 2]
    for bad, match in [([0.0, 5e4], "neither"), ([0.0, np.nan], "non-finite"),
                       ([STAMP_S - 1, STAMP_S + 1], "spans")]:
        rec["time"] = bad
        with pytest.raises(InputError, match=match):
            decode(hand_cloud(rec))
    rec2 = structured(["x", "y", "z", "t"], ["<f4", "<f4", "<f4", "<u4"], [0, 4, 8, 12], 16, 2)
    rec2["x"], rec2["t"] = [1, 2], [0, 2_000_000_000]  # 2 s "sweep"
    with pytest.raises(InputError, match="beyond one sweep"):
        decode(hand_cloud(rec2))
    # absolute nanoseconds wrapped into 32 bits: not offsets, whatever the wrap gives
    rec2["t"] = (np.array([STAMP, STAMP + 50_000_000]) % 2**32).astype(np.uint32)
    with pytest.raises(InputError, match="absolute times cut to 32 bits"):
        decode(hand_cloud(rec2))
    # absolute seconds in float32 (a resolution of 128 s): every point would get one time
    rec3 = structured(["x", "y", "z", "time"], ["<f4"] * 4, [0, 4, 8, 12], 16, 2)
    rec3["x"], rec3["time"] = [1, 2], [STAMP_S, STAMP_S + 0.05]
    with pytest.raises(InputError, match="float32, which resolves them to 128 s"):
        decode(hand_cloud(rec3))


def _xyz(n=3):
    rec = structured(["x", "y", "z"], ["<f4"] * 3, [0, 4, 8], 12, n)
    rec["x"] = np.arange(1, n + 1)
    return rec


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda m: setattr(m, "data", m.data[:-1]), "data has 35 bytes, expected"),
        (lambda m: setattr(m, "row_step", 24), "row_step 24 is less than width 3"),
        (lambda m: setattr(m, "fields", m.fields[1:]), "no x field"),
        (lambda m: setattr(m.fields[2], "offset", 9), "'z' .* extends beyond point_step 12"),
        (lambda m: setattr(m.fields[1], "count", 3), "'y' .* extends beyond point_step"),
        (lambda m: setattr(m.fields[0], "datatype", 9), "unknown datatype 9"),
        (lambda m: (setattr(m, "width", 0), setattr(m, "row_step", 0),
                    setattr(m, "data", m.data[:0])), "empty cloud \\(no points\\)"),
    ],
    ids=["data-length", "row-step", "no-x", "beyond-step", "count-beyond", "datatype", "empty"],
)
def test_malformed_clouds_raise_input_error_naming_the_message(change, match):
    msg = hand_cloud(_xyz())
    change(msg)
    with pytest.raises(InputError, match=match) as info:
        decode(msg, file="run.bag", topic="/points", index=7)
    assert str(info.value).startswith("run.bag: topic /points, message 7: ")


def test_nan_only_cloud_is_an_error_unless_empty_allowed():
    rec = _xyz(4)
    rec["x"] = np.nan
    rec["y"][2:] = rec["x"][2:] = 0.0  # the last two at the origin
    with pytest.raises(InputError, match="none of its 4 points"):
        decode(hand_cloud(rec))
    scan = decode(hand_cloud(rec), allow_empty=True)
    assert scan.points.shape == (0, 3) and scan.times is None


@pytest.mark.parametrize("ts", [TS1, TS2], ids=["ros1", "ros2"])
def test_encode_round_trips_through_serialization(ts):
    ser, de = ((ts.serialize_ros1, ts.deserialize_ros1) if "seq" in
               ts.types["std_msgs/msg/Header"].__dataclass_fields__ else
               (ts.serialize_cdr, ts.deserialize_cdr))
    msg_type = ts.types["sensor_msgs/msg/PointCloud2"]
    rng = np.random.default_rng(0)

    vel = np.zeros(50, velodyne_dtype())
    vel["x"], vel["y"], vel["z"] = rng.uniform(1, 9, (3, 50)).astype(np.float32)
    vel["intensity"], vel["ring"] = rng.uniform(0, 255, 50), np.arange(50) % 16
    vel["time"] = np.linspace(-0.1, 0, 50)
    msg = encode(vel, stamp_ns=STAMP, frame_id="velodyne", msg_type=msg_type, seq=4)
    assert (msg.point_step, msg.height, msg.width, msg.is_dense) == (22, 1, 50, True)
    assert [(f.name, f.offset, f.datatype) for f in msg.fields][-2:] == [("ring", 16, 4),
                                                                          ("time", 18, 7)]
    scan = decode(de(ser(msg, msg_type.__msgtype__), msg_type.__msgtype__))
    np.testing.assert_array_equal(scan.points, np.stack([vel["x"], vel["y"], vel["z"]], 1))
    np.testing.assert_array_equal(scan.times, vel["time"].astype(np.float64))
    np.testing.assert_array_equal(scan.intensity, vel["intensity"])
    assert scan.stamp_ns == STAMP and scan.frame_id == "velodyne"

    os_ = np.zeros((16, 32), ouster_dtype())
    os_["x"], os_["y"], os_["z"] = rng.uniform(1, 9, (3, 16, 32)).astype(np.float32)
    os_["t"] = np.arange(32) * 3_000_000
    os_["intensity"] = rng.uniform(0, 1000, (16, 32))
    os_["x"][rng.random((16, 32)) < 0.2] = np.nan
    msg = encode(os_, stamp_ns=STAMP, frame_id="os_sensor", msg_type=msg_type)
    assert (msg.point_step, msg.row_step, msg.height, msg.width) == (48, 48 * 32, 16, 32)
    assert not msg.is_dense
    scan = decode(de(ser(msg, msg_type.__msgtype__), msg_type.__msgtype__))
    flat = os_.reshape(-1)
    keep = np.isfinite(flat["x"])
    np.testing.assert_array_equal(scan.points[:, 0], flat["x"][keep])
    np.testing.assert_array_equal(scan.times, flat["t"][keep] * 1e-9)
    np.testing.assert_array_equal(scan.intensity, flat["intensity"][keep])


def test_encode_big_endian_and_invalid_records():
    msg_type = TS2.types["sensor_msgs/msg/PointCloud2"]
    rec = np.zeros(3, np.dtype([("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("t", ">u4")]))
    rec["x"], rec["t"] = [1, 2, 3], [0, 1000, 2000]
    msg = encode(rec, stamp_ns=STAMP, frame_id="f", msg_type=msg_type)
    assert msg.is_bigendian
    scan = decode(msg)
    np.testing.assert_array_equal(scan.points[:, 0], [1, 2, 3])
    np.testing.assert_allclose(scan.times, [0, 1e-6, 2e-6])
    with pytest.raises(ValueError, match="x, y, z"):
        encode(np.zeros(2, [("x", "f4"), ("y", "f4")]), stamp_ns=0, frame_id="", msg_type=msg_type)
    with pytest.raises(ValueError, match="mix"):
        encode(np.zeros(2, [("x", "<f4"), ("y", ">f4"), ("z", "<f4")]), stamp_ns=0, frame_id="",
               msg_type=msg_type)
