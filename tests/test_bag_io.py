"""Bags: write -> read round trips in every format, and every kind of bad input."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1

from slam_pr.errors import InputError
from slam_pr.io.bag import bag_info, open_bag
from slam_pr.io.bag_writer import BagWriter
from slam_pr.io.pointcloud2 import encode, ouster_dtype

FORMATS = ["ros1", "ros2", "mcap"]
T0 = 1_700_000_000_000_000_000
DT = 100_000_000
TOPIC = "/os/points"


def bag_path(tmp_path: Path, fmt: str, name: str = "run") -> Path:
    return tmp_path / (f"{name}.bag" if fmt == "ros1" else name)


def cloud_records(k: int, h: int = 8, w: int = 32) -> np.ndarray:
    """An organised Ouster-like cloud, different for each k, with no-returns (NaN) in it."""
    rng = np.random.default_rng(k)
    rec = np.zeros((h, w), ouster_dtype())
    rec["x"], rec["y"], rec["z"] = rng.uniform(-20, 20, (3, h, w)).astype(np.float32)
    rec["t"] = np.arange(w, dtype=np.uint32) * 3_000_000
    rec["intensity"] = rng.uniform(0, 500, (h, w))
    rec["x"][rng.random((h, w)) < 0.15] = np.nan
    return rec


def expected(rec: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    flat = rec.reshape(-1)
    xyz = np.stack([flat["x"], flat["y"], flat["z"]], 1).astype(np.float64)
    keep = np.isfinite(xyz).all(1)
    return xyz[keep], flat["t"][keep] * 1e-9, flat["intensity"][keep]


def write_run(path: Path, fmt: str, n: int = 5, *, compress: bool = False) -> list[np.ndarray]:
    clouds = [cloud_records(k) for k in range(n)]
    with BagWriter(path, fmt, compress=compress) as bag:
        for k, rec in enumerate(clouds):
            bag.write_pointcloud(TOPIC, rec, T0 + k * DT, "os_sensor")
            bag.write_odometry("/odom", T0 + k * DT + 1, "odom", "base_link", np.eye(4))
        bag.write_navsatfix("/fix", T0 + 5, "gps", 45.0, 7.0, 250.0, np.eye(3), 0)
    return clouds


def assert_scans_match(scans, clouds, stamps) -> None:
    assert len(scans) == len(clouds)
    for scan, rec, stamp in zip(scans, clouds, stamps):
        points, times, intensity = expected(rec)
        np.testing.assert_array_equal(scan.points, points)
        np.testing.assert_array_equal(scan.times, times)
        np.testing.assert_array_equal(scan.intensity, intensity)
        assert scan.stamp_ns == stamp and scan.frame_id == "os_sensor"


@pytest.mark.parametrize("compress", [False, True], ids=["plain", "compressed"])
@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip_every_format(tmp_path, fmt, compress):
    path = bag_path(tmp_path, fmt)
    clouds = write_run(path, fmt, compress=compress)
    with open_bag(path) as reader:
        assert reader.pointcloud_topic == TOPIC
        assert len(reader) == 5
        assert_scans_match(list(reader), clouds, [T0 + k * DT for k in range(5)])
        assert reader.skipped.count == 0
    info = bag_info(path)
    assert [(t.name, t.msgtype, t.count) for t in info.topics] == [
        ("/fix", "sensor_msgs/msg/NavSatFix", 1),
        ("/odom", "nav_msgs/msg/Odometry", 5),
        (TOPIC, "sensor_msgs/msg/PointCloud2", 5),
    ]
    assert (info.start_ns, info.end_ns) == (T0, T0 + 4 * DT + 1)
    assert info.duration == pytest.approx(0.4, abs=1e-6)
    assert info.pointcloud_topic == TOPIC and info.pointcloud_candidates == [TOPIC]
    assert TOPIC in info.format() and "nav_msgs/msg/Odometry" in str(info)
    assert info.pointcloud_fields[:3] == ["x", "y", "z"] and "t" in info.pointcloud_fields
    assert "(per-point time: t)" in info.format()
    assert info.pointcloud_frame == "os_sensor" and "point frame: os_sensor" in info.format()  # for extrinsics
    assert info.storage == {"ros1": "ros1", "ros2": "ros2 sqlite3", "mcap": "ros2 mcap"}[fmt]


def test_writer_output_layout_per_storage(tmp_path):
    write_run(tmp_path / "a", "ros2", n=1)
    write_run(tmp_path / "b", "mcap", n=1)
    write_run(tmp_path / "c.bag", "ros1", n=1)
    assert {p.name for p in tmp_path.iterdir()} == {"a", "b", "c.bag"}
    assert {p.name for p in (tmp_path / "a").iterdir()} == {"a.db3", "metadata.yaml"}
    assert {p.name for p in (tmp_path / "b").iterdir()} == {"b.mcap", "metadata.yaml"}


@pytest.mark.parametrize("fmt", FORMATS)
def test_interrupted_write_leaves_nothing_and_keeps_the_old_bag(tmp_path, fmt):
    path = bag_path(tmp_path, fmt)
    with pytest.raises(RuntimeError, match="boom"):
        with BagWriter(path, fmt) as bag:
            bag.write_pointcloud(TOPIC, cloud_records(0), T0, "os_sensor")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []

    clouds = write_run(path, fmt, n=2)
    with pytest.raises(KeyboardInterrupt):
        with BagWriter(path, fmt) as bag:
            bag.write_pointcloud(TOPIC, cloud_records(9), T0, "os_sensor")
            raise KeyboardInterrupt
    assert [p.name for p in tmp_path.iterdir()] == [path.name]
    with open_bag(path) as reader:
        assert_scans_match(list(reader), clouds, [T0, T0 + DT])


@pytest.mark.parametrize("fmt", ["ros2", "mcap"])
def test_a_bag_folder_replaces_an_earlier_bag_or_a_file_but_not_a_folder_of_other_files(tmp_path, fmt):
    path = bag_path(tmp_path, fmt)
    path.mkdir()
    (path / "thesis.tex").write_text("months of work\n")
    with pytest.raises(FileExistsError, match="holds no ROS 2 bag"):
        BagWriter(path, fmt).__enter__()
    assert [p.name for p in path.iterdir()] == ["thesis.tex"]
    (path / "thesis.tex").unlink()
    path.rmdir()
    path.write_text("a file where the bag folder goes\n")
    clouds = write_run(path, fmt, n=2)
    clouds = write_run(path, fmt, n=2)  # over the earlier bag
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no leftover of the file it replaced
    with open_bag(path) as reader:
        assert_scans_match(list(reader), clouds, [T0, T0 + DT])


def test_bare_mcap_file_and_directory_without_metadata(tmp_path):
    path = tmp_path / "run"
    clouds = write_run(path, "mcap", n=3)
    stamps = [T0, T0 + DT, T0 + 2 * DT]
    with open_bag(path / "run.mcap") as reader:
        assert_scans_match(list(reader), clouds, stamps)
    (path / "metadata.yaml").unlink()  # as a killed ``ros2 bag record`` leaves it
    with open_bag(path) as reader:
        assert_scans_match(list(reader), clouds, stamps)


def test_split_ros1_bags_are_merged_in_time_order(tmp_path):
    clouds = [cloud_records(k) for k in range(6)]
    for part in (0, 1):
        with BagWriter(tmp_path / f"part{part}.bag", "ros1") as bag:
            for k in range(part, 6, 2):
                bag.write_pointcloud(TOPIC, clouds[k], T0 + k * DT, "os_sensor")
    with open_bag([tmp_path / "part1.bag", tmp_path / "part0.bag"]) as reader:
        assert len(reader) == 6
        assert_scans_match(list(reader), clouds, [T0 + k * DT for k in range(6)])
        assert "(+1 more)" in reader.name


def test_topic_selection_and_any_topic_messages(tmp_path):
    path = tmp_path / "two.bag"
    with BagWriter(path, "ros1") as bag:
        for k in range(3):
            bag.write_pointcloud("/front/points", cloud_records(k), T0 + k * DT, "os_sensor")
            bag.write_pointcloud("/rear/points", cloud_records(k + 10), T0 + k * DT, "os_sensor")
            bag.write_odometry("/odom", T0 + k * DT, "odom", "base", np.eye(4))
    with open_bag(path) as reader:
        with pytest.raises(InputError, match="several .*/front/points, /rear/points"):
            _ = reader.pointcloud_topic
        odom = list(reader.messages("/odom"))
        assert [(i, t) for i, t, _ in odom] == [(k, T0 + k * DT) for k in range(3)]
        assert odom[1][2].child_frame_id == "base"
    assert bag_info(path).pointcloud_candidates == ["/front/points", "/rear/points"]
    assert bag_info(path).pointcloud_topic is None
    with open_bag(path, topic="/rear/points") as reader:
        assert_scans_match(list(reader), [cloud_records(k + 10) for k in range(3)],
                           [T0 + k * DT for k in range(3)])
    with pytest.raises(InputError, match=r"no topic /nope .*/front/points \[sensor_msgs"):
        open_bag(path, topic="/nope")
    with pytest.raises(InputError, match="topic /odom: carries nav_msgs/msg/Odometry"):
        open_bag(path, topic="/odom")


def test_bag_without_point_clouds_still_serves_other_topics(tmp_path):
    path = tmp_path / "gps.bag"
    with BagWriter(path, "ros1") as bag:
        bag.write_navsatfix("/fix", T0, "gps", 1.0, 2.0, 3.0, np.eye(3), 0)
    with open_bag(path) as reader:
        assert len(list(reader.messages("/fix"))) == 1
        with pytest.raises(InputError, match=r"no sensor_msgs/msg/PointCloud2 topic .*/fix"):
            len(reader)


def test_missing_and_unreadable_paths(tmp_path):
    random_bytes = np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8).tobytes()
    (tmp_path / "noise.bag").write_bytes(random_bytes)
    (tmp_path / "noise.mcap").write_bytes(random_bytes)
    (tmp_path / "noise.db3").write_bytes(random_bytes)
    (tmp_path / "empty.bag").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "somedir").mkdir()
    os.mkfifo(tmp_path / "pipe.bag")  # opening it for reading would wait for a writer forever
    cases = {
        "missing.bag": "no such file or directory",
        "noise.bag": "cannot open bag: .*not a ROS 1 bag",
        "noise.mcap": "cannot open bag: .*not an MCAP file",
        "noise.db3": "cannot open bag",
        "empty.bag": "cannot open bag",
        "notes.txt": "not a bag: expected a .bag file",
        "somedir": "not a ROS 2 bag directory",
        "pipe.bag": "not a regular file or a directory",
    }
    for name, match in cases.items():
        with pytest.raises(InputError, match=match) as info:
            open_bag(tmp_path / name, skip_bad=True)
        assert info.value.file == str(tmp_path / name)
    with pytest.raises(InputError, match="no bag path"):
        open_bag([])
    with pytest.raises(InputError, match="given twice") as info:  # it would count every message twice
        bag_info([tmp_path / "noise.bag", tmp_path / "." / "noise.bag"])
    assert info.value.file == str(tmp_path / "noise.bag")


def test_mixing_ros1_and_ros2_is_refused(tmp_path):
    write_run(tmp_path / "a.bag", "ros1", n=1)
    write_run(tmp_path / "b", "ros2", n=1)
    with pytest.raises(InputError, match="cannot mix ROS 1 and ROS 2"):
        open_bag([tmp_path / "a.bag", tmp_path / "b"])


def _cut_in_half(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


@pytest.mark.parametrize("fmt", ["ros1", "mcap"])
def test_truncated_bag_is_an_error_or_is_salvaged(tmp_path, fmt):
    path = bag_path(tmp_path, fmt)
    clouds = write_run(path, fmt, n=8)
    storage = path if fmt == "ros1" else path / "run.mcap"
    _cut_in_half(storage)
    with pytest.raises(InputError, match="bag is damaged") as info:
        open_bag(path)
    err = info.value
    assert (err.file, err.topic) == (str(storage), TOPIC)
    assert 0 < err.index < 8  # the first message that is lost

    with open_bag(path, skip_bad=True) as reader:
        scans = list(reader)
        assert len(scans) == len(reader) == err.index
        assert_scans_match(scans, clouds[: len(scans)], [T0 + k * DT for k in range(len(scans))])
        assert len(reader.skipped.damaged) == 1 and "the rest is lost" in reader.skipped.damaged[0]
    assert bag_info(path, skip_bad=True).damaged


def test_truncated_sqlite_bag_is_an_error(tmp_path):
    path = tmp_path / "run"
    write_run(path, "ros2", n=8)
    _cut_in_half(path / "run.db3")
    for skip_bad in (False, True):
        with pytest.raises(InputError, match="cannot open bag") as info:
            open_bag(path, skip_bad=skip_bad)
        assert info.value.file == str(path)


def test_unindexed_ros1_bag_is_read_completely_with_skip_bad(tmp_path):
    path = tmp_path / "run.bag"
    clouds = write_run(path, "ros1", n=3)
    data = bytearray(path.read_bytes())
    index_pos = data.index(b"index_pos=") + len(b"index_pos=")
    data[index_pos : index_pos + 8] = bytes(8)  # as a killed ``rosbag record`` leaves the header
    path.write_bytes(bytes(data))
    with pytest.raises(InputError, match="bag is damaged"):
        open_bag(path)
    with open_bag(path, skip_bad=True) as reader:
        assert_scans_match(list(reader), clouds, [T0, T0 + DT, T0 + 2 * DT])
        assert "read by scanning" in reader.skipped.damaged[0]


@pytest.mark.parametrize("fmt", FORMATS)
def test_bad_point_clouds_in_a_bag(tmp_path, fmt):
    path = bag_path(tmp_path, fmt)
    with BagWriter(path, fmt) as bag:
        msg_type = bag.typestore.types["sensor_msgs/msg/PointCloud2"]

        def msg(k: int, stamp: int, change=None):
            m = encode(cloud_records(k), stamp_ns=stamp, frame_id="os_sensor", msg_type=msg_type)
            if change:
                change(m)
            bag.write_message(TOPIC, m, T0 + k * DT)

        msg(0, T0)
        msg(1, T0 + DT)
        msg(2, T0 + 2 * DT, lambda m: setattr(m, "data", m.data[:-48]))
        msg(3, T0 + 3 * DT, lambda m: setattr(m, "fields", m.fields[3:]))
        msg(4, T0 + 4 * DT, lambda m: (setattr(m, "height", 0), setattr(m, "data", m.data[:0])))
        msg(5, T0 + 5 * DT)
        msg(6, T0 + 5 * DT)  # duplicate stamp
        msg(7, T0 + 4 * DT)  # earlier than the last good scan
        msg(8, T0 + 8 * DT)
    with open_bag(path) as reader:
        it = iter(reader)
        next(it), next(it)
        with pytest.raises(InputError, match="data has .* bytes, expected") as info:
            next(it)
        assert (info.value.file, info.value.topic, info.value.index) == (str(path), TOPIC, 2)
    with open_bag(path, skip_bad=True) as reader:
        scans = list(reader)
        assert [s.stamp_ns for s in scans] == [T0, T0 + DT, T0 + 5 * DT, T0 + 8 * DT]
        assert reader.skipped.count == 5
        reasons = dict((i, r) for _, i, r in reader.skipped.messages)
        assert sorted(reasons) == [2, 3, 4, 6, 7]
        assert "data has" in reasons[2] and "no x/y/z field" in reasons[3]
        assert "empty cloud" in reasons[4]
        assert "duplicate" in reasons[6] and "not after message 5's" in reasons[7]
        list(reader)  # reading again does not count the same messages twice
        assert reader.skipped.count == 5


def test_stamp_errors_carry_their_index(tmp_path):
    path = tmp_path / "stamps.bag"
    with BagWriter(path, "ros1") as bag:
        for k, stamp in enumerate([T0, T0 + DT, T0 + DT, T0 + 3 * DT]):
            bag.write_pointcloud(TOPIC, cloud_records(k), stamp, "os_sensor")
    with open_bag(path) as reader:
        with pytest.raises(InputError, match=r"message 2: header stamp .* \(duplicate\)"):
            list(reader)


def test_one_scan_stamped_ahead_of_its_time_is_the_one_skipped(tmp_path):
    """A driver stamps one sweep an hour ahead. Without --skip-bad the error names both
    messages; with it, that scan is skipped, not the eight good scans after it."""
    path = tmp_path / "ahead.bag"
    stamps = [T0 + k * DT for k in range(12)]
    stamps[3] += 3600 * 10**9
    with BagWriter(path, "ros1") as bag:
        for k, stamp in enumerate(stamps):
            bag.write_pointcloud(TOPIC, cloud_records(k), stamp, "os_sensor", log_time_ns=T0 + k * DT)
    with open_bag(path) as reader, pytest.raises(InputError, match=r"message 4: header stamp .* is not after "
                                                                   r"message 3's"):
        list(reader)
    with open_bag(path, skip_bad=True) as reader:
        assert [s.stamp_ns for s in reader] == stamps[:3] + stamps[4:]
        assert [i for _, i, _ in reader.skipped.messages] == [3]


def test_an_error_in_a_split_bag_gives_the_index_within_its_file_too(tmp_path):
    first, second = tmp_path / "a.bag", tmp_path / "b.bag"
    with BagWriter(first, "ros1") as bag:
        for k in range(3):
            bag.write_pointcloud(TOPIC, cloud_records(k), T0 + k * DT, "os_sensor")
    with BagWriter(second, "ros1") as bag:
        for k in range(3, 6):
            bag.write_pointcloud(TOPIC, cloud_records(k), T0 + (2 if k == 4 else k) * DT, "os_sensor",
                                 log_time_ns=T0 + k * DT)
    with open_bag([first, second]) as reader, pytest.raises(
            InputError, match=r"b.bag: topic /os/points, message 4 \(1 in this file\): header stamp"):
        list(reader)


def _bag_with_garbage(path, bad: int):
    """Three clouds on TOPIC, message ``bad`` three bytes of garbage."""
    store = BagWriter(path, "ros1").typestore
    msg_type = store.types["sensor_msgs/msg/PointCloud2"]
    with Writer1(path) as writer:
        conn = writer.add_connection(TOPIC, msg_type.__msgtype__, typestore=store)
        for k in range(3):
            if k == bad:
                writer.write(conn, T0 + k * DT, b"\x01\x02\x03")
                continue
            m = encode(cloud_records(k), stamp_ns=T0 + k * DT, frame_id="os_sensor",
                       msg_type=msg_type)
            writer.write(conn, T0 + k * DT, store.serialize_ros1(m, msg_type.__msgtype__))
    return path


def test_undeserializable_message_is_reported_and_skippable(tmp_path):
    path = _bag_with_garbage(tmp_path / "garbage.bag", bad=1)
    with open_bag(path) as reader:
        with pytest.raises(InputError, match="message 1: cannot deserialize"):
            list(reader)
    with open_bag(path, skip_bad=True) as reader:
        assert [s.stamp_ns for s in reader] == [T0, T0 + 2 * DT]
        assert [(m.topic, m.index) for m in reader.skipped.messages] == [(TOPIC, 1)]


def test_info_summarises_a_bag_whose_first_cloud_is_unreadable(tmp_path):
    """info reads the first cloud for its fields; garbage there is reported in its line, not
    raised, since summarising a damaged bag is what info is for. With --skip-bad the next cloud
    gives the fields."""
    path = _bag_with_garbage(tmp_path / "garbage.bag", bad=0)
    info = bag_info(path)
    assert [(t.name, t.count) for t in info.topics] == [(TOPIC, 3)] and info.pointcloud_fields is None
    text = info.format()
    assert "point fields: unknown, the first message is unreadable" in text and "cannot deserialize" in text
    assert "(per-point time: t)" in bag_info(path, skip_bad=True).format()


def test_directory_permissions_are_not_private(tmp_path):
    path = tmp_path / "run"
    write_run(path, "ros2", n=1)
    assert os.stat(path).st_mode & 0o055 == 0o055


def test_storage_failure_mid_stream_counts_the_lost_messages(tmp_path):
    path = tmp_path / "chunks.bag"
    clouds = [cloud_records(k, h=32, w=64) for k in range(12)]  # ~100 kB each: two 1 MB chunks
    with BagWriter(path, "ros1", compress=True) as bag:
        for k, rec in enumerate(clouds):
            bag.write_pointcloud(TOPIC, rec, T0 + k * DT, "os_sensor")
    data = bytearray(path.read_bytes())
    second = data.index(b"compression=lz4", data.index(b"compression=lz4") + 1)
    data[second + 200 : second + 400] = bytes(200)  # garble the second chunk's lz4 stream
    path.write_bytes(bytes(data))
    with open_bag(path) as reader:
        with pytest.raises(InputError, match="bag unreadable from here on") as info:
            list(reader)
    first_lost = info.value.index
    assert 0 < first_lost < 12 and info.value.topic == TOPIC
    with open_bag(path, skip_bad=True) as reader:
        scans = list(reader)
        assert_scans_match(scans, clouds[:first_lost], [T0 + k * DT for k in range(first_lost)])
        assert [m.index for m in reader.skipped.messages] == list(range(first_lost, 12))


def test_a_ros2_folder_is_read_as_its_metadata_declares_and_an_upper_case_suffix_is_named(tmp_path):
    from slam_pr.io.bag import _resolve

    bag = tmp_path / "run"
    clouds = write_run(bag, "ros2", n=2)
    write_run(tmp_path / "other", "mcap", n=1)
    shutil.copy(next((tmp_path / "other").glob("*.mcap")), bag / "stray.mcap")  # left beside the sqlite3 bag
    assert _resolve((bag,))[0] == "ros2 sqlite3"
    with open_bag(bag) as reader:
        assert_scans_match(list(reader), clouds, [T0, T0 + DT])
    write_run(tmp_path / "a.bag", "ros1", n=2)
    os.replace(tmp_path / "a.bag", tmp_path / "RUN.BAG")
    with pytest.raises(InputError, match=r"RUN.BAG: not a bag.*rename it to .bag"):
        open_bag(tmp_path / "RUN.BAG")
