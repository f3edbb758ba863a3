"""Refinement (``refine.rounds``): every scan registered again against the map of the scans
around it removes an error that changes from one scan to the next, which loop closure cannot."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from conftest import ate, jittered, map_jittered

from slam_pr.evaluation.evaluate import evaluate_run
from slam_pr.geometry import invert, rotation_angle_deg
from slam_pr.mapping.refinement import RefineParams, refine
from slam_pr.scan import Scan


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
    noisy = jittered(truth, seed=1)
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


def test_map_with_refinement_writes_the_refined_trajectory_and_reports_each_round(small_bag, tmp_path, slam_pr_cli):
    """``slam-pr map --odometry`` with a jittered odometry and ``refine.rounds: 1``: trajectory.tum
    is nearer the truth than the odometry, and run.json and the summary say what the round did."""
    done, truth, odometry, refined, run = map_jittered(small_bag, tmp_path, slam_pr_cli,
                                                       "refine:\n  rounds: 1\n")  # with --odometry, no smoothing
    assert "round 1:" in done.stdout and "scans moved" in done.stdout
    assert ate(refined, truth) < 0.6 * ate(odometry, truth), (ate(odometry, truth), ate(refined, truth))
    (r,) = run["refinement"]
    assert r["refined"] > 0.8 * len(truth) and run["timings_s"]["refine"] > 0
    assert 0.005 < r["median_correction_m"] < 0.2
    assert max(rotation_angle_deg((invert(a) @ b)[:3, :3]) for a, b in zip(odometry, refined, strict=True)) < 2.0
    assert yaml.safe_load((tmp_path / "map" / "config.yaml").read_text())["refine"]["rounds"] == 1
    after = evaluate_run(tmp_path / "map", small_bag.out_dir / "ground_truth.tum").after
    assert after == "loop closure and 1 round(s) of refinement"  # slam-pr evaluate's "after" says so
