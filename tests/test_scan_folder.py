"""Scan folders: .bin, .ply and .pcd read with their intensity; no-return points are dropped."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from slam_pr.errors import InputError
from slam_pr.io.scan_folder import ScanFolder, read_scan_file

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REAL_PLY = SHARED / "realdata" / "hdl32_pair" / "source.ply"

# Four real points, one no-return at the origin and one NaN point that must both be dropped.
XYZ = np.array(
    [[1.0, 2.0, 3.0], [-4.5, 0.25, 1.0], [0.0, 0.0, 0.0], [10.0, -2.0, 0.5], [np.nan, 1.0, 1.0], [0.0, 0.0, 2.0]]
)
INTENSITY = np.array([7, 200, 0, 42, 1, 9])
KEPT = [0, 1, 3, 5]


def _check(scan, intensity: bool = True) -> None:
    np.testing.assert_allclose(scan.points, XYZ[KEPT], rtol=1e-6)
    assert scan.points.dtype == np.float64
    if intensity:
        np.testing.assert_array_equal(scan.intensity, INTENSITY[KEPT].astype(np.float32))
        assert scan.intensity.dtype == np.float32
    else:
        assert scan.intensity is None
    assert scan.times is None


def _ply(path: Path, fmt: str, props: list[tuple[str, str]], rows: np.ndarray, face_first: bool = False) -> None:
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    faces = "element face 1\nproperty list uchar int vertex_indices\n"
    header = f"ply\nformat {fmt} 1.0\ncomment hand-written\n" + (faces if face_first else "")
    header += f"element vertex {len(rows)}\n" + "".join(f"property {t} {n}\n" for n, t in props)
    header += ("" if face_first else faces) + "end_header\n"
    types = {"float": "f4", "double": "f8", "uchar": "u1", "ushort": "u2", "int": "i4"}
    if order is None:
        def text(v: float, t: str) -> str:
            return repr(float(v)) if t in ("float", "double") else str(int(v))

        body = "".join(" ".join(text(v, t) for v, (_, t) in zip(r, props)) + "\n" for r in rows)
        face = "3 0 1 2\n"
        data = header.encode() + ((face + body) if face_first else (body + face)).encode()
    else:
        dtype = np.dtype([(n, order + types[t]) for n, t in props])
        table = np.zeros(len(rows), dtype)
        for i, (n, _) in enumerate(props):
            table[n] = rows[:, i]
        face = struct.pack(order + "Biii", 3, 0, 1, 2)
        data = header.encode() + ((face + table.tobytes()) if face_first else (table.tobytes() + face))
    path.write_bytes(data)


@pytest.mark.parametrize("fmt", ["binary_little_endian", "binary_big_endian", "ascii"])
@pytest.mark.parametrize("face_first", [False, True])
def test_ply_of_any_encoding_and_property_types(tmp_path: Path, fmt: str, face_first: bool) -> None:
    props = [("nx", "float"), ("x", "double"), ("y", "double"), ("z", "double")]
    props += [("scalar_intensity", "uchar"), ("ring", "ushort")]
    rows = np.c_[np.zeros(6), XYZ, INTENSITY, np.arange(6)]
    _ply(tmp_path / "a.ply", fmt, props, rows, face_first)
    _check(read_scan_file(tmp_path / "a.ply", stamp_ns=5))


def test_ply_without_intensity(tmp_path: Path) -> None:
    _ply(tmp_path / "a.ply", "binary_little_endian", [("x", "float"), ("y", "float"), ("z", "float")], XYZ)
    _check(read_scan_file(tmp_path / "a.ply"), intensity=False)


def _pcd(
    path: Path, mode: str, body: bytes, fields="x y z intensity", size="4 4 4 4", typ="F F F F", count="1 1 1 1", n=6
) -> None:
    header = (
        f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {typ}\n"
        f"COUNT {count}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {mode}\n"
    )
    path.write_bytes(header.encode() + body)


def test_pcd_ascii_and_binary_with_mixed_types_and_counts(tmp_path: Path) -> None:
    lines = "".join(f"{x} {y} {z} {int(i)} 0.5 0.5\n" for (x, y, z), i in zip(XYZ.tolist(), INTENSITY))
    _pcd(tmp_path / "a.pcd", "ascii", lines.encode(), "x y z intensity normal", "4 4 4 2 4", "F F F U F", "1 1 1 1 2")
    _check(read_scan_file(tmp_path / "a.pcd"))

    dtype = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("_", "u1", (3,)), ("intensity", "<u2")])
    table = np.zeros(6, dtype)
    table["x"], table["y"], table["z"], table["intensity"] = *XYZ.T, INTENSITY
    _pcd(tmp_path / "b.pcd", "binary", table.tobytes(), "x y z _ intensity", "8 8 8 1 2", "F F F U U", "1 1 1 3 1")
    _check(read_scan_file(tmp_path / "b.pcd"))


def test_a_nan_or_infinite_intensity_keeps_its_point_with_intensity_zero(tmp_path: Path) -> None:
    intensity = np.array([np.nan, 200, 0, np.inf, 1, -np.inf])
    np.c_[XYZ, intensity].astype("<f4").tofile(tmp_path / "a.bin")
    _ply(tmp_path / "b.ply", "ascii", [("x", "float"), ("y", "float"), ("z", "float"), ("intensity", "float")],
         np.c_[XYZ, intensity])
    _pcd(tmp_path / "c.pcd", "binary", np.c_[XYZ, intensity].astype("<f4").tobytes())
    for name in ("a.bin", "b.ply", "c.pcd"):
        scan = read_scan_file(tmp_path / name)
        np.testing.assert_allclose(scan.points, XYZ[KEPT], rtol=1e-6)
        np.testing.assert_array_equal(scan.intensity, np.array([0, 200, 0, 0], np.float32), err_msg=name)


def test_pcd_binary_compressed_with_literals_and_back_references(tmp_path: Path) -> None:
    # The body is column-major (6 x, 6 y, 6 z, 6 intensity, float32) and LZF-packed. Hand-packed
    # here: literal runs (ctrl < 32), then back-references given as (length, distance).
    x, y, z, i = (np.asarray(c, "<f4").tobytes() for c in (XYZ[:, 0], XYZ[:, 1], XYZ[:, 2], INTENSITY))

    def literal(data: bytes) -> bytes:
        return b"".join(bytes([len(data[k : k + 32]) - 1]) + data[k : k + 32] for k in range(0, len(data), 32))

    def backref(length: int, distance: int) -> bytes:
        n, d = length - 2, distance - 1
        return bytes([(7 << 5) | (d >> 8), n - 7, d & 0xFF]) if n >= 7 else bytes([(n << 5) | (d >> 8), d & 0xFF])

    def write(packed: bytes) -> None:
        _pcd(tmp_path / "c.pcd", "binary_compressed", struct.pack("<II", len(packed), 96) + packed)

    write(literal(x + y + z + i))
    _check(read_scan_file(tmp_path / "c.pcd"))

    # z: 4 zero bytes, then a 20-byte copy from 4 back (overlapping itself); intensity: a copy of
    # the x column from 72 bytes back.
    write(literal(x + y) + literal(bytes(4)) + backref(20, 4) + backref(24, 72))
    scan = read_scan_file(tmp_path / "c.pcd")
    kept = [0, 1, 3]  # with z = 0, (0, 0, 2) has become a no-return too
    np.testing.assert_allclose(scan.points, np.c_[XYZ[kept, :2], np.zeros(3)])
    np.testing.assert_array_equal(scan.intensity, XYZ[kept, 0].astype(np.float32))

    write(literal(x + y) + backref(24, 200))  # reaches before the start of the data
    with pytest.raises(InputError, match="corrupt binary_compressed"):
        read_scan_file(tmp_path / "c.pcd")


def test_pcd_binary_compressed_written_by_open3d(tmp_path: Path) -> None:
    o3d = pytest.importorskip("open3d")
    pts = np.random.default_rng(3).uniform(-20, 20, size=(2000, 3))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d.io.write_point_cloud(str(tmp_path / "o.pcd"), cloud, write_ascii=False, compressed=True)
    assert b"binary_compressed" in (tmp_path / "o.pcd").read_bytes()[:400]
    np.testing.assert_allclose(read_scan_file(tmp_path / "o.pcd").points, pts, rtol=1e-6)


def test_bin_round_trip_and_folder_order_and_stamps(tmp_path: Path) -> None:
    table = np.c_[XYZ, INTENSITY].astype("<f4")
    for name in ("10.bin", "2.bin", "1.bin"):
        table.tofile(tmp_path / name)
    (tmp_path / "notes.txt").write_text("not a scan")
    folder = ScanFolder(tmp_path)
    assert [p.name for p in folder.files] == ["1.bin", "2.bin", "10.bin"]  # natural, not lexical
    assert len(folder) == 3 and [s.stamp_ns for s in folder] == [0, 100_000_000, 200_000_000]
    _check(folder[2])

    (tmp_path / "timestamps.txt").write_text("1700000000.123456789\n1700000000223456789\n1700000000.323456789\n")
    assert [s.stamp_ns for s in ScanFolder(tmp_path)] == [1700000000123456789, 1700000000223456789, 1700000000323456789]
    (tmp_path / "timestamps.txt").write_text("1.0\n")
    with pytest.raises(InputError, match="1 stamps for 3 scans"):
        ScanFolder(tmp_path)
    (tmp_path / "timestamps.txt").write_text("1.0\n1.2\n1.1\n")
    with pytest.raises(InputError, match=r"timestamps.txt: line 3: stamp 1100000000 ns is not after the previous"):
        ScanFolder(tmp_path)


def test_horto_point_cloud_folder_uses_the_sequence_stamps(tmp_path: Path) -> None:
    (tmp_path / "point_cloud").mkdir()
    np.c_[XYZ, INTENSITY].astype("<f4").tofile(tmp_path / "point_cloud" / "0000000.bin")
    (tmp_path / "point_cloud_timestamp.txt").write_text("12.5\n")
    assert ScanFolder(tmp_path / "point_cloud")[0].stamp_ns == 12_500_000_000


def test_info_summarises_a_folder_of_scans_as_map_would_read_it(tmp_path: Path) -> None:
    """``slam-pr info FOLDER`` (which ``slam-pr map`` accepts): the scans by kind, where their
    stamps come from and their span, and the first scan's points; a bad first file is named."""
    from typer.testing import CliRunner

    from slam_pr.cli import app

    for name in ("1.pcd", "2.pcd"):
        _pcd(tmp_path / name, "ascii", b"".join(b"%g %g %g %g\n" % (*p, i) for p, i in zip(XYZ, INTENSITY)))
    _ply(tmp_path / "3.ply", "ascii", [("x", "float"), ("y", "float"), ("z", "float")], XYZ)
    res = CliRunner().invoke(app, ["info", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert "3 (2 .pcd, 1 .ply)" in res.output and "no timestamps.txt" in res.output
    assert "0.000 .. 0.200 s (0.200 s)" in res.output
    assert "1.pcd, 4 points, x y z intensity" in res.output and "not deskewed" in res.output
    (tmp_path / "timestamps.txt").write_text("10.0\n10.1\n10.3\n")
    res = CliRunner().invoke(app, ["info", str(tmp_path)])
    assert f"from {tmp_path / 'timestamps.txt'}" in res.output and "(0.300 s)" in res.output
    (tmp_path / "1.pcd").write_bytes(b"not a pcd")
    res = CliRunner().invoke(app, ["info", str(tmp_path)])
    assert res.exit_code != 0 and "1.pcd" in str(res.exception) and "malformed header" in str(res.exception)


def test_bad_files_are_reported_by_name(tmp_path: Path) -> None:
    (tmp_path / "a.xyz").write_text("1 2 3\n")
    with pytest.raises(InputError, match=r"a.xyz: unknown scan file extension"):
        read_scan_file(tmp_path / "a.xyz")
    (tmp_path / "t.bin").write_bytes(b"\0" * 20)
    with pytest.raises(InputError, match=r"t.bin: 20 bytes is not a whole number of 16-byte points"):
        read_scan_file(tmp_path / "t.bin")
    (tmp_path / "h.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n")
    with pytest.raises(InputError, match=r"h.ply: malformed header: no end_header"):
        read_scan_file(tmp_path / "h.ply")
    (tmp_path / "k.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n1\n")
    with pytest.raises(InputError, match=r"k.ply: malformed header, line 4"):
        read_scan_file(tmp_path / "k.ply")
    _ply(tmp_path / "s.ply", "binary_little_endian", [("x", "float"), ("y", "float"), ("z", "float")], XYZ)
    (tmp_path / "s.ply").write_bytes((tmp_path / "s.ply").read_bytes()[:-40])
    with pytest.raises(InputError, match=r"s.ply: truncated: 6 vertices declared"):
        read_scan_file(tmp_path / "s.ply")
    _pcd(tmp_path / "p.pcd", "binary", b"\0" * 20)
    with pytest.raises(InputError, match=r"p.pcd: truncated: 6 points declared"):
        read_scan_file(tmp_path / "p.pcd")
    _pcd(tmp_path / "q.pcd", "ascii", b"1 2 3 4\n", fields="x y z", size="4 4 4 4")
    with pytest.raises(InputError, match=r"q.pcd: malformed header"):
        read_scan_file(tmp_path / "q.pcd")
    _pcd(tmp_path / "n.pcd", "ascii", b"1 2 3 4\n" * 6, fields="a b c intensity")
    with pytest.raises(InputError, match=r"n.pcd: no x/y/z field"):
        read_scan_file(tmp_path / "n.pcd")
    _pcd(tmp_path / "m.pcd", "ascii", b"1 2 3 4\n" * 7)
    with pytest.raises(InputError, match=r"m.pcd: malformed ascii data: expected 6 lines of 4 numbers"):
        read_scan_file(tmp_path / "m.pcd")  # a line more than declared
    _pcd(tmp_path / "c.pcd", "ascii", b"1 2 3 4 5\n" * 6, count="2 1 1 1")
    with pytest.raises(InputError, match=r"c.pcd: field x has 2 values per point"):
        read_scan_file(tmp_path / "c.pcd")
    np.full((5, 4), np.nan, "<f4").tofile(tmp_path / "nan.bin")
    (tmp_path / "empty.bin").write_bytes(b"")
    with pytest.raises(InputError, match=r"nan.bin: no points: all 5 are NaN"):
        read_scan_file(tmp_path / "nan.bin")
    with pytest.raises(InputError, match=r"empty.bin: no points: empty"):
        read_scan_file(tmp_path / "empty.bin")


@pytest.mark.skipif(not REAL_PLY.is_file(), reason=f"shared real data not found at {REAL_PLY}")
def test_a_real_hdl32_scan_from_cloudcompare() -> None:
    header = REAL_PLY.read_bytes()[:400].decode("ascii", errors="replace")
    declared = int(header.split("element vertex ")[1].split()[0])
    assert 69_000 <= declared <= 70_500
    scan = read_scan_file(REAL_PLY)
    dropped = declared - len(scan)
    assert 4_500 <= dropped <= 5_500  # the driver's no-returns at (0, 0, 0)
    assert not np.any(np.all(scan.points == 0, axis=1)) and np.all(np.isfinite(scan.points))
    assert scan.intensity is not None and scan.intensity.max() > 1  # from scalar_intensity
    ranges = np.linalg.norm(scan.points, axis=1)
    assert 0.5 < np.median(ranges) < 60  # metres, sensor frame
