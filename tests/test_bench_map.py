"""The pure helpers of scripts/bench_map.py on hand-made cases (no simulation, no mapping)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from slam_pr.geometry import pose_matrix, rpy_to_matrix

@pytest.fixture(scope="module")
def bench(load_script):
    return load_script("bench_map")


def pose(x=0.0, y=0.0, z=0.0, yaw_deg=0.0, roll_deg=0.0, pitch_deg=0.0) -> np.ndarray:
    R = rpy_to_matrix(*np.radians([roll_deg, pitch_deg, yaw_deg]))
    return pose_matrix(np.array([x, y, z]), R)


def test_rpy_helper_is_yaw_about_z(bench):
    assert bench.yaw_deg(pose(yaw_deg=30.0)) == pytest.approx(30.0)
    assert pose(yaw_deg=90.0)[:3, :3] @ np.array([1.0, 0, 0]) == pytest.approx([0.0, 1.0, 0.0])


def test_ate_is_the_residual_left_after_a_rigid_alignment(bench):
    # Cube corners; the estimate is off by +-d in z with a sign (x*y*z) uncorrelated with the
    # positions, so the best alignment is the identity and every residual is exactly d, and
    # the whole estimate is then moved by an arbitrary rigid transform (undone by the alignment).
    d = 0.1
    corners = np.array(list(itertools.product([-1.0, 1.0], repeat=3))) * 5.0
    gt = np.array([pose(*c, yaw_deg=10.0 * k) for k, c in enumerate(corners)])
    est = gt.copy()
    est[:, 2, 3] += d * np.sign(corners.prod(axis=1))
    T0 = pose(3.0, -7.0, 1.0, yaw_deg=40.0, roll_deg=5.0)
    est = np.einsum("ij,njk->nik", T0, est)
    stamps = 1_700_000_000_000_000_000 + np.arange(len(gt), dtype=np.int64) * 100_000_000
    # One extra estimated pose whose stamp is not in the ground truth: left out, and counted.
    est_stamps = np.append(stamps, stamps[-1] + 1)
    est = np.concatenate([est, est[-1:]])
    out = bench.ate(stamps, gt, est_stamps, est)
    assert out["rmse"] == pytest.approx(d, abs=1e-6)
    assert out["max"] == pytest.approx(d, abs=1e-6)
    assert (out["matched"], out["estimated"]) == (8, 9)
    # An exact copy (moved rigidly) has no error.
    assert bench.ate(stamps, gt, stamps, np.einsum("ij,njk->nik", T0, gt))["rmse"] == pytest.approx(0.0, abs=1e-6)


def loop_row(q_stamp, m_stamp, T, accepted=1):
    return {"query": "5", "match": "1", "query_scan": "50", "match_scan": "10", "query_stamp": str(q_stamp),
            "match_stamp": str(m_stamp), "accepted": str(accepted), "x": f"{T[0, 3]:.4f}", "y": f"{T[1, 3]:.4f}",
            "z": f"{T[2, 3]:.4f}", "yaw_deg": f"{np.degrees(np.arctan2(T[1, 0], T[0, 0])):.3f}"}


def test_loop_correctness_against_ground_truth(bench):
    gt = {10: pose(10.0, 2.0, 0.0, yaw_deg=0.0), 20: pose(12.0, 3.0, 0.1, yaw_deg=175.0)}
    T_true = np.linalg.inv(gt[10]) @ gt[20]  # T_match_query, match = stamp 10, query = stamp 20
    rows = [
        loop_row(20, 10, T_true),  # right
        loop_row(20, 10, pose(0.3, 0.0, 0.0) @ T_true),  # 0.3 m off: still right
        loop_row(20, 10, pose(0.6, 0.0, 0.0) @ T_true),  # 0.6 m off: false
        loop_row(20, 10, T_true @ pose(yaw_deg=3.0)),  # 3 deg off (and 0 m): false
        loop_row(20, 10, pose(5.0, 0.0, 0.0), accepted=0),  # rejected: not counted
        loop_row(99, 10, T_true),  # no ground truth for the query stamp
    ]
    out = bench.loop_errors(rows, gt)
    assert len(out) == 5
    assert [x["false"] for x in out] == [False, False, True, True, None]
    assert out[0]["dt_m"] == pytest.approx(0.0, abs=1e-3) and out[0]["dyaw_deg"] == pytest.approx(0.0, abs=2e-3)
    assert out[1]["dt_m"] == pytest.approx(0.3, abs=1e-3)
    assert out[2]["dt_m"] == pytest.approx(0.6, abs=1e-3)
    assert out[3]["dyaw_deg"] == pytest.approx(3.0, abs=2e-3) and out[3]["dt_m"] == pytest.approx(0.0, abs=1e-3)
    assert out[0]["gt_distance_m"] == pytest.approx(np.hypot(2.0, 1.0), abs=0.01)


def test_yaw_error_wraps_and_thresholds(bench):
    T = pose(1.0, 0.0, 0.0, yaw_deg=179.0)
    d_t, d_yaw = bench.relative_error(T, [1.0, 0.0, 0.0], -179.0)
    assert d_t == pytest.approx(0.0) and d_yaw == pytest.approx(2.0)
    assert not bench.is_false_loop(0.5, 2.0) and bench.is_false_loop(0.51, 0.0) and bench.is_false_loop(0.0, 2.01)
    assert bench.rotation_angle_deg(pose(roll_deg=3.0, pitch_deg=4.0)[:3, :3]) == pytest.approx(5.0, abs=0.05)


def test_local_odometry_error_flags_a_glitch(bench):
    stamps = np.arange(30, dtype=np.int64)
    gt = np.array([pose(float(i)) for i in range(30)])
    odo = gt.copy()
    odo[15] = pose(15.0, 0.8)  # one scan 0.8 m sideways
    gt_by_stamp = dict(zip(stamps.tolist(), gt))
    assert bench.local_odometry_error(gt_by_stamp, stamps, odo, 15) == pytest.approx(0.8)
    assert bench.local_odometry_error(gt_by_stamp, stamps, odo, 3) == pytest.approx(0.0)


def test_rejected_rows_keep_the_tests_they_failed(bench):
    gt = {10: pose(), 20: pose(3.0)}
    rows = [loop_row(20, 10, pose(3.0), accepted=0) | {"failed": "overlap+rmse",
                                                       "reason": "overlap 0.26 < 0.50; rmse 0.158 m > 0.15 m"},
            loop_row(20, 10, pose(3.0), accepted=1) | {"failed": "", "reason": "accepted"}]
    rejected = bench.loop_errors(rows, gt, accepted=False)
    assert len(rejected) == 1 and rejected[0]["false"] is False and rejected[0]["failed"] == "overlap+rmse"


def test_kiss_slam_without_its_extra_is_skipped_with_the_install_command_not_failed(bench, monkeypatch):
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "kiss_slam" else find_spec(name, *a))
    assert bench.kiss_slam_missing("kiss-slam") == bench.SKIPPED_KISS_SLAM
    assert bench.kiss_slam_missing("slam-pr") is None
    seq = {"name": "orchard", "world": "orchard", "sensor": "vlp32", "gnss": "rtk", "scans": 10,
           "path_length_m": 1.0, "duration_s": 1.0}
    row = bench.sequence_table(seq, {"kiss-slam": {"status": "skipped", "error": bench.kiss_slam_missing("kiss-slam")}})[-1]
    assert "pip install -e '.[peers]'" in row and "FAILED" not in row


def test_repeated_rounds_give_the_median_time_and_a_failed_round_fails_the_system(bench):
    ok = lambda t: {"status": "ok", "time_s": t, "trajectory": "first.tum"}  # noqa: E731
    r = bench.median_time([ok(30.0), ok(10.0), ok(12.0)])
    assert r["time_s"] == 12.0 and r["times_s"] == [30.0, 10.0, 12.0] and r["trajectory"] == "first.tum"
    assert bench.median_time([ok(5.0)])["time_s"] == 5.0
    failed = bench.median_time([ok(30.0), {"status": "failed", "error": "exit 1: boom"}])
    assert failed["status"] == "failed" and "later round" in failed["error"] and "boom" in failed["error"]
    skipped = {"status": "skipped", "error": bench.SKIPPED_KISS_SLAM}
    assert bench.median_time([skipped, skipped]) == skipped
