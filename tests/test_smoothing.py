"""Smoothing (``output.smoothing_s``, the last stage of ``slam-pr map``): trajectory.tum's poses
replaced by a local quadratic fit in time. It must take out an error that changes from one scan
to the next and leave the robot's own motion (start, rocking, turns) as it is."""

from __future__ import annotations

import numpy as np
import yaml
from conftest import ate, jittered, map_jittered

from slam_pr.evaluation.evaluate import evaluate_run
from slam_pr.geometry import rpy_to_matrix
from slam_pr.trajectory import smoothed


def test_a_steady_motion_is_kept_jitter_is_averaged_and_rotations_stay_rotations():
    """A steady drive through a steady turn is its own fit; 3 cm / 0.3° of independent error per
    scan comes out at under 0.6 of it; the fitted rotations are rotations."""
    stamps = np.arange(50) * 100_000_000
    poses = np.stack([np.eye(4)] * 50)
    for k in range(50):
        poses[k, :3, :3] = rpy_to_matrix(0.0, 0.0, 0.02 * k)
        poses[k, :3, 3] = [0.1 * k, 0.0, 0.0]
    steady = smoothed(stamps, poses, 0.3)
    assert np.allclose(steady[5:-5], poses[5:-5], atol=1e-4)  # the fit of a steady motion is itself
    noisy = jittered(poses, seed=2)
    smooth = smoothed(stamps, noisy, 0.3)
    err = lambda q: np.linalg.norm(q[5:-5, :3, 3] - poses[5:-5, :3, 3], axis=1).mean()  # noqa: E731
    assert err(smooth) < 0.6 * err(noisy)
    assert np.allclose(np.einsum("nji,njk->nik", smooth[:, :3, :3], smooth[:, :3, :3]), np.eye(3), atol=1e-9)


def test_the_simulated_robots_own_motion_survives_and_its_jitter_does_not(small_sim):
    """The small orchard's true sensor poses (it starts from rest, rocks over bumps at up to 1.6 Hz,
    turns in the headlands): the default ±0.3 s moves them by under 2 mm RMS. The same poses with
    3 cm / 0.3° of independent error per scan come out with less than 0.65 of that error."""
    stamps, truth = small_sim.stamps_ns, small_sim.poses
    kept = smoothed(stamps, truth, 0.3)
    moved = np.linalg.norm(kept[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert np.sqrt(np.mean(moved ** 2)) < 0.002 and moved.max() < 0.01, (np.sqrt(np.mean(moved ** 2)), moved.max())
    noisy = jittered(truth, seed=5)
    assert ate(smoothed(stamps, noisy, 0.3), truth) < 0.65 * ate(noisy, truth)


def test_map_smooths_trajectory_tum_and_says_how_far(small_bag, tmp_path, slam_pr_cli):
    """``slam-pr map --odometry`` with a jittered odometry and ``output.smoothing_s: 0.3``:
    trajectory.tum is nearer the truth than odometry.tum, and run.json, the summary and ``slam-pr
    evaluate`` say how far the poses moved. By default ("auto") another odometry's poses are
    taken as they are (a LIO system's follow fast motion with its IMU), and the jitter stays."""
    done, truth, odometry, smooth, run = map_jittered(small_bag, tmp_path / "on", slam_pr_cli,
                                                      "output:\n  smoothing_s: 0.3\n")
    assert "smoothing" in done.stdout and "cm RMS" in done.stdout
    assert ate(smooth, truth) < 0.75 * ate(odometry, truth), (ate(odometry, truth), ate(smooth, truth))
    assert run["smoothing"]["half_width_s"] == 0.3 and 0.01 < run["smoothing"]["rms_change_m"] < 0.06
    assert yaml.safe_load((tmp_path / "on" / "map" / "config.yaml").read_text())["output"]["smoothing_s"] == 0.3
    reference = small_bag.out_dir / "ground_truth.tum"
    evaluated = evaluate_run(tmp_path / "on" / "map", reference)  # its "after" says so
    assert "smoothing over ±0.3 s" in evaluated.after and "smoothing over ±0.3 s" in evaluated.summary()["after"]
    assert any("smoothing" in n for n in evaluated.notes)

    _, _, _, raw, run = map_jittered(small_bag, tmp_path / "auto", slam_pr_cli)
    assert "smoothing" not in run
    assert ate(raw, truth) > 0.9 * ate(odometry, truth)  # 30 scans, no loop: the odometry as it was
    assert evaluate_run(tmp_path / "auto" / "map", reference).after == "loop closure"
