"""``slam-pr map --odometry``: poses from another odometry (a TUM file) instead of KISS-ICP."""

from __future__ import annotations

import json

import numpy as np
import pytest

from slam_pr.errors import InputError
from slam_pr.geometry import rpy_to_matrix
from slam_pr.io.tum import read_tum, write_tum
from slam_pr.mapping.map_bag import map_bag


@pytest.fixture(scope="module")
def truth(small_bag):
    """The small bag's true sensor poses (world frame) at its scans' stamps."""
    return read_tum(small_bag.out_dir / "ground_truth.tum")


def _moved(poses: np.ndarray) -> np.ndarray:
    """The same poses in another frame: turned 70 degrees and shifted, as another odometry's
    frame would be."""
    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(0.0, 0.0, np.radians(70.0))
    T[:3, 3] = [12.0, -5.0, 1.0]
    return T @ poses


def test_the_given_poses_are_the_odometry_and_world_segments_land_where_kiss_icp_puts_them(small_bag, truth, tmp_path):
    """Fed the truth in a frame of its own, the map keeps those poses as its odometry (at the
    scans' stamps), and world-frame segments label its keyposes as they label KISS-ICP's."""
    stamps, poses = truth
    given = tmp_path / "other.tum"
    write_tum(given, stamps, _moved(poses))
    segments = small_bag.out_dir / "segments.json"
    run = map_bag(small_bag.bag, tmp_path / "given", segments_file=segments, odometry_file=given)
    kiss = map_bag(small_bag.bag, tmp_path / "kiss", segments_file=segments)
    out_stamps, out_poses = read_tum(tmp_path / "given" / "odometry.tum")
    assert np.array_equal(out_stamps, stamps)
    assert np.allclose(out_poses, _moved(poses), atol=1e-6)
    T_world_map = run.loop_closure.segments.T_frame_map  # the other frame, recovered through /ground_truth
    assert np.allclose(T_world_map @ _moved(poses), poses, atol=1e-6)
    labels, kiss_labels = run.loop_closure.segments.labels(), kiss.loop_closure.segments.labels()
    assert len(labels) == len(kiss_labels) >= 1 and np.array_equal(labels, kiss_labels)
    assert run.run["odometry"] == str(given) and run.run["counts"]["scans_outside_odometry"] == 0
    assert kiss.run["odometry"] == "KISS-ICP"


def test_scans_beyond_the_given_poses_are_left_out_and_counted(small_bag, truth, tmp_path):
    """Scans up to ``REACH_S`` past the last pose are extrapolated to; later ones are left out."""
    from slam_pr.mapping.map_bag import GivenOdometry

    stamps, poses = truth
    half = tmp_path / "half.tum"
    write_tum(half, stamps[:15], poses[:15])
    run = map_bag(small_bag.bag, tmp_path / "map", odometry_file=half)
    reached = int(np.sum(stamps <= stamps[14] + GivenOdometry.REACH_S * 1e9))
    assert 15 < reached < len(stamps)
    assert run.run["counts"]["scans"] == reached and run.run["counts"]["scans_outside_odometry"] == len(stamps) - reached


def test_poses_that_reach_no_scan_are_a_clear_error(small_bag, truth, tmp_path):
    stamps, poses = truth
    late = tmp_path / "late.tum"
    write_tum(late, stamps + 3600 * 10**9, poses)
    with pytest.raises(InputError, match=r"late.tum: no scan of /points .* lies within the poses' 30 poses"):
        map_bag(small_bag.bag, tmp_path / "map", odometry_file=late)
    assert not (tmp_path / "map" / "trajectory.tum").exists()


def test_the_cli_names_a_missing_odometry_file_in_one_line(small_bag, tmp_path, slam_pr_cli):
    res = slam_pr_cli("map", small_bag.bag, "--out", tmp_path / "m", "-q", "--odometry", tmp_path / "none.tum")
    assert res.returncode == 1 and "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert "none.tum: no such odometry file" in res.stderr



def test_an_odometry_of_another_body_is_taken_to_the_lidar_by_its_extrinsic(small_bag, truth, tmp_path, slam_pr_cli):
    """Poses of an IMU 0.3 m below and 0.1 m behind the LiDAR, turned 180° about z (as a LiDAR
    mounted backwards): with ``--odometry-extrinsic`` the map's odometry is the LiDAR's, as when
    given the LiDAR's own poses; an extrinsic without ``--odometry`` is refused."""
    from slam_pr.errors import ConfigError
    from slam_pr.geometry import invert, pose_matrix

    stamps, poses = truth
    T_imu_lidar = pose_matrix(np.array([0.1, 0.0, 0.3]), rpy_to_matrix(0.0, 0.0, np.pi))
    imu = tmp_path / "imu.tum"
    write_tum(imu, stamps, _moved(poses) @ invert(T_imu_lidar))
    res = slam_pr_cli("map", small_bag.bag, "--out", tmp_path / "m", "-q", "--odometry", imu,
                      "--odometry-extrinsic", "0.1 0 0.3 0 0 180")
    assert res.returncode == 0, res.stderr
    run = json.loads((tmp_path / "m" / "run.json").read_text())
    kind = {"scan": "keyframe scans", "merged": "merged sub-maps"}[run["descriptor_input"]]
    assert f"spvsoap3d (the shipped default weights) on {kind}" in res.stdout  # what the summary says describes
    _, out = read_tum(tmp_path / "m" / "odometry.tum")
    assert np.allclose(out, _moved(poses), atol=1e-6)
    assert np.allclose(run["odometry_extrinsic"], T_imu_lidar, atol=1e-9)
    with pytest.raises(ConfigError, match="given odometry"):
        map_bag(small_bag.bag, tmp_path / "k", odometry_extrinsic=T_imu_lidar)
    res = slam_pr_cli("map", small_bag.bag, "--out", tmp_path / "b", "-q", "--odometry", imu,
                      "--odometry-extrinsic", "0.1 0 0.3")
    assert res.returncode == 1 and "--odometry-extrinsic '0.1 0 0.3': expected" in res.stderr
    assert not (tmp_path / "b").exists()
