"""Reference poses (Odometry, TF) and NavSatFix records read back from every bag format."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slam_pr.errors import InputError
from slam_pr.geometry import matrix_to_quat, pose_matrix, rpy_to_matrix
from slam_pr.io.bag import open_bag
from slam_pr.io.bag_writer import BagWriter
from slam_pr.io.reference import read_navsatfix, read_odometry, read_tf

FORMATS = ["ros1", "ros2", "mcap"]
T0 = 1_700_000_000_000_000_000
DT = 50_000_000


def bag_path(tmp_path: Path, fmt: str) -> Path:
    return tmp_path / ("ref.bag" if fmt == "ros1" else "ref")


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rot = rpy_to_matrix(*rng.uniform(-np.pi, np.pi, (3, n)))
    return pose_matrix(rng.uniform(-100, 100, (n, 3)), rot)


@pytest.mark.parametrize("fmt", FORMATS)
def test_odometry_tf_and_fixes_round_trip(tmp_path, fmt):
    path = bag_path(tmp_path, fmt)
    poses = random_poses(6)
    other = random_poses(6, seed=1)
    cov = np.array([[0.04, 0.001, 0.0], [0.001, 0.05, 0.0], [0.0, 0.0, 0.2]])
    fixes = [  # (lat, lon, alt, status) ; the no-fix and NaN ones are to be left out
        (44.123456789, 7.987654321, 310.25, 2),
        (44.123457, 7.987655, 310.5, -1),
        (44.123458, 7.987656, 310.75, 0),
        (float("nan"), 7.9, 300.0, 0),
        (44.123459, 7.987657, 311.0, 1),
    ]
    with BagWriter(path, fmt) as bag:
        for k in range(6):
            stamp = T0 + k * DT
            bag.write_odometry("/gt/odom", stamp, "map", "base_link", poses[k],
                               twist=np.arange(6.0), pose_covariance=np.eye(6) * 0.01)
            bag.write_tf("/tf", stamp, "/map", "base_link", poses[k])
            bag.write_tf("/tf", stamp, "base_link", "os_sensor", other[k])  # another edge
            bag.write_tf("/tf", stamp + 1, "base_link", "map", other[k])  # the inverse edge
        for k, (lat, lon, alt, status) in enumerate(fixes):
            bag.write_navsatfix("/gps/fix", T0 + k * DT, "gps", lat, lon, alt, cov * (k + 1), status)

    with open_bag(path) as reader:
        stamps, got = read_odometry(reader, "/gt/odom")
        assert stamps.dtype == np.int64
        np.testing.assert_array_equal(stamps, T0 + DT * np.arange(6))
        np.testing.assert_allclose(got, poses, atol=1e-12)

        stamps, got = read_tf(reader, "map", "base_link")
        np.testing.assert_array_equal(stamps, T0 + DT * np.arange(6))
        np.testing.assert_allclose(got, poses, atol=1e-12)
        _, got = read_tf(reader, "base_link", "/os_sensor")
        np.testing.assert_allclose(got, other, atol=1e-12)
        # only direct edges count, and the error lists those the topic carries
        with pytest.raises(InputError, match=r"topic /tf: no transform from os_sensor to map \(transforms on the "
                                             r"topic: base_link -> map, base_link -> os_sensor, map -> base_link\)"):
            read_tf(reader, "os_sensor", "map")

        gnss = read_navsatfix(reader, "/gps/fix")
        keep = [0, 2, 4]
        assert len(gnss) == 3 and gnss.dropped == 2 and gnss.frame_id == "gps"
        np.testing.assert_array_equal(gnss.stamps_ns, T0 + DT * np.array(keep))
        np.testing.assert_array_equal(gnss.lat, [fixes[k][0] for k in keep])
        np.testing.assert_array_equal(gnss.lon, [fixes[k][1] for k in keep])
        np.testing.assert_array_equal(gnss.alt, [fixes[k][2] for k in keep])
        np.testing.assert_array_equal(gnss.status, [2, 0, 1])
        np.testing.assert_array_equal(gnss.covariance, [cov * (k + 1) for k in keep])
        np.testing.assert_array_equal(gnss.covariance_type, [2, 2, 2])


def test_tf_messages_with_several_transforms(tmp_path):
    path = tmp_path / "tf.bag"
    poses = random_poses(3)
    with BagWriter(path, "ros1") as bag:
        t = bag.typestore.types
        for k in range(3):
            stamp = T0 + k * DT
            sec, nsec = divmod(stamp, 10**9)

            def stamped(parent, child, pose):
                header = t["std_msgs/msg/Header"](seq=k, stamp=t["builtin_interfaces/msg/Time"](
                    sec=sec, nanosec=nsec), frame_id=parent)
                q = matrix_to_quat(pose[:3, :3])
                return t["geometry_msgs/msg/TransformStamped"](
                    header=header, child_frame_id=child, transform=t["geometry_msgs/msg/Transform"](
                        translation=t["geometry_msgs/msg/Vector3"](*pose[:3, 3]),
                        rotation=t["geometry_msgs/msg/Quaternion"](*q)))

            msg = t["tf2_msgs/msg/TFMessage"](transforms=[
                stamped("odom", "base_link", np.eye(4)), stamped("map", "odom", poses[k])])
            bag.write_message("/tf", msg, stamp)
    with open_bag(path) as reader:
        stamps, got = read_tf(reader, "map", "odom")
    np.testing.assert_array_equal(stamps, T0 + DT * np.arange(3))
    np.testing.assert_allclose(got, poses, atol=1e-12)


def test_a_missing_transform_in_a_large_tf_tree_names_a_few_of_the_others(tmp_path):
    path = tmp_path / "tree.bag"
    with BagWriter(path, "ros1") as bag:
        for k in range(10):
            bag.write_tf("/tf", T0 + k * DT, "base_link", f"link_{k}", np.eye(4))
    with open_bag(path) as reader, pytest.raises(InputError) as e:
        read_tf(reader, "map", "base_link")
    assert str(e.value).startswith(f"{path}: topic /tf: no transform from map to base_link")
    assert "base_link -> link_7" in str(e.value) and "base_link -> link_8" not in str(e.value)
    assert str(e.value).endswith(" and 2 more)")


def test_unknown_topic_and_wrong_type(tmp_path):
    path = tmp_path / "r.bag"
    with BagWriter(path, "ros1") as bag:
        bag.write_odometry("/odom", T0, "map", "base", np.eye(4))
        bag.write_navsatfix("/fix", T0, "gps", 1.0, 2.0, 3.0, np.eye(3), 0)
    with open_bag(path) as reader:
        with pytest.raises(InputError, match=r"no topic /gt .*/fix \[sensor_msgs/msg/NavSatFix\]"):
            read_odometry(reader, "/gt")
        with pytest.raises(InputError, match="topic /fix: carries sensor_msgs/msg/NavSatFix, "
                                             "expected nav_msgs/msg/Odometry"):
            read_odometry(reader, "/fix")
        with pytest.raises(InputError, match="expected sensor_msgs/msg/NavSatFix"):
            read_navsatfix(reader, "/odom")
        with pytest.raises(InputError, match="no topic /tf"):
            read_tf(reader, "map", "base")


def test_non_increasing_stamps_raise_or_are_skipped(tmp_path):
    path = tmp_path / "r.bag"
    stamps = [T0, T0 + DT, T0 + DT, T0 + 3 * DT, T0 + 2 * DT, T0 + 4 * DT]
    with BagWriter(path, "ros1") as bag:
        for k, stamp in enumerate(stamps):
            # log time keeps increasing, as when a driver stamps badly
            log = T0 + k * DT
            bag.write_odometry("/odom", stamp, "map", "base", np.eye(4), log_time_ns=log)
            bag.write_navsatfix("/fix", stamp, "gps", 1.0, 2.0, 3.0, np.eye(3), 0, log_time_ns=log)
    with open_bag(path) as reader:
        with pytest.raises(InputError, match=r"topic /odom, message 2: header stamp .* repeats"):
            read_odometry(reader, "/odom")
        with pytest.raises(InputError, match=r"topic /fix, message 2:"):
            read_navsatfix(reader, "/fix")
    with open_bag(path, skip_bad=True) as reader:
        got, _ = read_odometry(reader, "/odom")
        np.testing.assert_array_equal(got, [T0, T0 + DT, T0 + 3 * DT, T0 + 4 * DT])
        assert len(read_navsatfix(reader, "/fix")) == 4
        assert sorted((m.topic, m.index) for m in reader.skipped.messages) == [
            ("/fix", 2), ("/fix", 4), ("/odom", 2), ("/odom", 4)]
        assert "is before" in reader.skipped.messages[1].reason


def _fix_bag(path: Path, fixes: list[tuple]) -> Path:
    """A ROS 1 bag of NavSatFix messages: (lat, lon, alt, status, covariance, covariance_type)."""
    with BagWriter(path, "ros1") as bag:
        for k, (lat, lon, alt, status, cov, kind) in enumerate(fixes):
            bag.write_navsatfix("/gnss", T0 + k * DT, "gps", lat, lon, alt, cov, status, covariance_type=kind)
    return path


def test_a_fix_whose_covariance_cannot_be_used_names_its_message(tmp_path):
    good = (44.1, 7.9, 300.0, 2, np.eye(3) * 0.01, 2)
    bad_variance = (44.1, 7.9, 300.0, 2, np.diag([np.nan, 0.01, 0.01]), 2)
    bad_type = (44.1, 7.9, 300.0, 2, np.eye(3), 7)
    path = _fix_bag(tmp_path / "g.bag", [good, bad_variance, good, bad_type, good])
    with open_bag(path) as reader:
        with pytest.raises(InputError, match=r"g.bag: topic /gnss, message 1: .*non-finite or negative variance"):
            read_navsatfix(reader, "/gnss")
    with open_bag(path, skip_bad=True) as reader:
        gnss = read_navsatfix(reader, "/gnss")
        assert len(gnss) == 3 and reader.skipped.count == 2
        assert "position_covariance_type 7" in reader.skipped.messages[-1].reason


def test_a_fix_without_altitude_is_kept_with_a_nan_up(tmp_path):
    """ROS: altitude NaN "if no altitude is available". The fix still places the antenna on the map."""
    cov = np.eye(3) * 0.01
    path = _fix_bag(tmp_path / "g.bag", [(44.1, 7.9, float("nan"), 0, cov, 2), (44.1001, 7.9, 300.0, 0, cov, 2),
                                         (44.1002, 7.9, float("nan"), 0, cov, 2)])
    with open_bag(path) as reader:
        gnss = read_navsatfix(reader, "/gnss")
    enu, datum = gnss.enu()
    assert len(gnss) == 3 and gnss.has_altitude.tolist() == [False, True, False]
    assert datum.alt == 300.0  # the first altitude reported
    assert np.isnan(enu[[0, 2], 2]).all() and abs(enu[1, 2]) < 0.01
    np.testing.assert_allclose(enu[:, 1], [0.0, 11.1, 22.2], atol=0.05)  # 1e-4 degrees of latitude: 11.1 m


def test_gnss_factors_from_fixes_without_altitude_or_without_any_fix(tmp_path):
    from slam_pr.mapping.map_bag import NO_ALTITUDE_SIGMA_M, _gnss_fixes

    cov = np.eye(3) * 0.01
    path = _fix_bag(tmp_path / "g.bag", [(44.1, 7.9, float("nan"), 0, cov, 3), (44.1001, 7.9, float("nan"), 0, cov, 3)])
    with open_bag(path) as reader:
        fixes = _gnss_fixes(reader, "/gnss")[::-1]
    assert [f[1][2] for f in fixes] == [0.0, 0.0]  # up is free: horizontal constraint only
    assert all(f[2][2, 2] == NO_ALTITUDE_SIGMA_M**2 and f[2][0, 0] == 0.01 for f in fixes)

    path = _fix_bag(tmp_path / "none.bag", [(44.1, 7.9, 300.0, -1, cov, 2)] * 3)  # receiver still acquiring
    with open_bag(path) as reader, pytest.raises(InputError, match=r"none.bag: topic /gnss: graph.gnss is on, but "
                                                                   r"none of its 3 messages .*\(3 without a fix\)"):
        _gnss_fixes(reader, "/gnss")


def test_an_evaluation_reference_leaves_out_fixes_without_altitude(tmp_path):
    from slam_pr.evaluation import load_reference

    cov = np.eye(3) * 0.01
    rows = [(44.1 + 1e-5 * k, 7.9, float("nan") if k % 3 == 0 else 300.0, 0, cov, 2) for k in range(12)]
    ref = load_reference(_fix_bag(tmp_path / "g.bag", rows), "/gnss")
    assert len(ref.stamps_ns) == 8 and np.isfinite(ref.positions).all()
    with pytest.raises(InputError, match=r"only 0 usable fixes \(0 without a fix, 3 without an altitude left out\)"):
        load_reference(_fix_bag(tmp_path / "h.bag", [rows[0]] * 3), "/gnss")


def test_a_gnss_reference_keeps_the_fixes_reported_good_enough_to_judge_a_map(tmp_path):
    """RTK fixed solutions (σ 2 cm) are kept and float ones (σ 0.25 m, here 0.4 m off) left out by
    default, so the reference's own error does not swamp a map's; a fix of unknown covariance
    cannot be judged and is kept; ``None`` keeps every fix; too few left is one clear error."""
    from slam_pr.evaluation import load_reference

    fixed, floating, unknown = np.eye(3) * 0.02**2, np.eye(3) * 0.25**2, np.zeros((3, 3))
    rows = [(44.1 + 1e-5 * k, 7.9 + (4e-6 if k % 2 else 0.0), 300.0, 2 if k % 2 == 0 else 0,
             fixed if k % 2 == 0 else floating, 2) for k in range(10)]
    rows.append((44.1 + 1e-4, 7.9, 300.0, 0, unknown, 0))
    path = _fix_bag(tmp_path / "g.bag", rows)
    ref = load_reference(path, "/gnss")
    assert len(ref) == 6 and ref.stamps_ns.tolist() == [T0 + k * DT for k in (0, 2, 4, 6, 8, 10)]
    assert ref.fix_quality == {"max_fix_sigma_m": 0.1, "fixes": 11, "without_a_fix": 0, "coarser_left_out": 5,
                               "unknown_covariance": 1, "used": 6, "median_sigma_used_m": 0.02}
    everything = load_reference(path, "/gnss", max_fix_sigma=None)
    assert len(everything) == 11 and everything.fix_quality["coarser_left_out"] == 0
    assert len(load_reference(path, "/gnss", max_fix_sigma=0.3)) == 11
    with pytest.raises(InputError, match=r"g.bag: topic /gnss: only 1 of its 11 fixes report a horizontal sigma of "
                                         r"at most 0.01 m \(the median is 0.14 m\).*--max-fix-sigma"):
        load_reference(path, "/gnss", max_fix_sigma=0.01)
