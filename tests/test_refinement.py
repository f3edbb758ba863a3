"""Refinement (``refine.rounds``): every scan registered again against the map of the scans
around it removes an error that changes from one scan to the next, which loop closure cannot."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from conftest import ate

from slam_pr.geometry import invert, rotation_angle_deg, rpy_to_matrix
from slam_pr.io.tum import read_tum, write_tum
from slam_pr.mapping.refinement import RefineParams, refine, smoothed
from slam_pr.scan import Scan


def _jittered(poses: np.ndarray, seed: int, metres: float = 0.03, degrees: float = 0.3) -> np.ndarray:
    """Each pose moved by its own random error: the kind of error the odometry leaves."""
    rng = np.random.default_rng(seed)
    out = poses.copy()
    for k in range(len(out)):
        e = np.eye(4)
        e[:3, :3] = rpy_to_matrix(*np.radians(rng.normal(0.0, degrees, 3)))
        e[:3, 3] = rng.normal(0.0, metres, 3)
        out[k] = out[k] @ e
    return out


@pytest.fixture(scope="module")
def sweeps(orchard_sweeps):
    """The first 120 sweeps of the small orchard (the robot starts, accelerates and runs its first
    row) as Scans, and their true poses."""
    scans, truth = orchard_sweeps
    return [Scan(p, t, None, stamp) for stamp, p, t in scans[:120]], truth[:120]


def test_refinement_removes_most_of_a_scan_to_scan_error(sweeps):
    """Poses with 3 cm / 0.3 degrees of independent error per scan (each axis), the scans
    deskewed along them: one round brings the error below half."""
    scans, truth = sweeps
    stamps = np.array([s.stamp_ns for s in scans])
    noisy = _jittered(truth, seed=1)
    result = refine(lambda: enumerate(scans), stamps, noisy, RefineParams(rounds=1))
    before, after = ate(noisy, truth), ate(result.poses, truth)
    assert after < 0.5 * before, (before, after)
    (r,) = result.rounds
    assert r.refined + r.isolated + r.untrusted == len(scans) and r.refined > 0.8 * len(scans), r.to_dict()


def test_a_registration_that_moves_a_scan_further_than_trusted_leaves_it_where_it_was(sweeps):
    """A scan placed 1.5 m off is not dragged to wherever its registration ends: the correction is
    beyond ``max_correction_m``, so it keeps its pose, and it is counted."""
    scans, truth = sweeps
    stamps = np.array([s.stamp_ns for s in scans])
    off = truth.copy()
    off[60, :3, 3] += [1.5, 0.0, 0.0]
    result = refine(lambda: ((i, s) for i, s in enumerate(scans) if 50 <= i < 80), stamps, off,
                    RefineParams(rounds=1, block_scans=1))
    assert np.array_equal(result.poses[60], off[60])
    assert result.rounds[0].untrusted >= 1
    assert np.array_equal(result.poses[:50], off[:50])  # scans not given keep their poses


def test_the_smoothed_trajectory_averages_jitter_and_keeps_a_steady_motion():
    """Deskewing follows the poses averaged over ``deskew_smoothing_s``: a steady motion is kept,
    and rotations stay rotations."""
    stamps = np.arange(50) * 100_000_000
    poses = np.stack([np.eye(4)] * 50)
    for k in range(50):
        poses[k, :3, :3] = rpy_to_matrix(0.0, 0.0, 0.02 * k)
        poses[k, :3, 3] = [0.1 * k, 0.0, 0.0]
    steady = smoothed(stamps, poses, 0.3)
    assert np.allclose(steady[5:-5], poses[5:-5], atol=1e-4)  # the average of a steady motion is itself
    noisy = _jittered(poses, seed=2)
    smooth = smoothed(stamps, noisy, 0.3)
    err = lambda q: np.linalg.norm(q[5:-5, :3, 3] - poses[5:-5, :3, 3], axis=1).mean()  # noqa: E731
    assert err(smooth) < 0.6 * err(noisy)
    assert np.allclose(np.einsum("nji,njk->nik", smooth[:, :3, :3], smooth[:, :3, :3]), np.eye(3), atol=1e-9)


def test_map_with_refinement_writes_the_refined_trajectory_and_reports_each_round(small_bag, tmp_path, slam_pr_cli):
    """``slam-pr map --odometry`` with a jittered odometry and ``refine.rounds: 1``: trajectory.tum
    is nearer the truth than the odometry, and run.json and the summary say what the round did."""
    stamps, truth = read_tum(small_bag.out_dir / "ground_truth.tum")
    truth = invert(truth[0]) @ truth
    given = tmp_path / "jittered.tum"
    write_tum(given, stamps, _jittered(truth, seed=3))
    (tmp_path / "map.yaml").write_text("refine:\n  rounds: 1\n")
    done = slam_pr_cli("map", str(small_bag.bag), "--out", str(tmp_path / "map"), "--odometry", str(given),
                       "--config", str(tmp_path / "map.yaml"), "-q")
    assert done.returncode == 0, done.stderr
    assert "round 1:" in done.stdout and "scans moved" in done.stdout
    _, odometry = read_tum(tmp_path / "map" / "odometry.tum")
    _, refined = read_tum(tmp_path / "map" / "trajectory.tum")
    assert ate(refined, truth) < 0.6 * ate(odometry, truth), (ate(odometry, truth), ate(refined, truth))
    run = json.loads((tmp_path / "map" / "run.json").read_text())
    (r,) = run["refinement"]
    assert r["refined"] > 0.8 * len(stamps) and run["timings_s"]["refine"] > 0
    assert 0.005 < r["median_correction_m"] < 0.2
    assert max(rotation_angle_deg((invert(a) @ b)[:3, :3]) for a, b in zip(odometry, refined, strict=True)) < 2.0
    assert yaml.safe_load((tmp_path / "map" / "config.yaml").read_text())["refine"]["rounds"] == 1
