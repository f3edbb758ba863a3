"""Stages 1 and 2 of mapping: KISS-ICP odometry at the scan stamp, and sub-maps."""

from __future__ import annotations

import numpy as np
import pytest

from slam_pr.geometry import invert, pose_matrix, rpy_to_matrix
from slam_pr.io.bag import open_bag
from slam_pr.io.tum import read_tum
from slam_pr.mapping.odometry import PLAIN_KISS_ICP, Odometry, OdometryParams
from slam_pr.mapping.submaps import SubmapBuilder, SubmapParams


def _pose(x: float, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    return pose_matrix(np.array([x, y, 0.0]), rpy_to_matrix(0.0, 0.0, yaw))


def test_kiss_icp_deskews_to_the_end_of_the_sweep() -> None:
    """The stamp correction assumes KISS-ICP maps points to the sweep's last instant."""
    odo = Odometry()
    points = np.array([[5.0, 0, 0], [5.0, 1, 0], [5.0, 2, 0]])
    motion = _pose(1.0)
    moved = np.asarray(odo._kiss.preprocessor.preprocess(points, np.array([0.0, 0.5, 1.0]), motion)) - points
    assert np.allclose(moved[:, 0], [-1.0, -0.5, 0.0])


def test_pose_moves_from_the_sweep_end_to_the_stamp() -> None:
    end, delta = _pose(10.0, 2.0, 0.3), _pose(0.13, 0.0, 0.02)
    assert np.allclose(Odometry._at_stamp(end, delta, 1.0), end)
    assert np.allclose(Odometry._at_stamp(end, delta, 0.0), end @ invert(delta))  # stamp at the start
    # Mid-sweep stamp: the two halves of the sweep's motion are equal.
    start, half = end @ invert(delta), Odometry._at_stamp(end, delta, 0.5)
    assert np.allclose(invert(start) @ half, invert(half) @ end, atol=1e-9)


def test_odometry_follows_the_ground_truth_on_a_simulated_bag(small_bag) -> None:
    _, truth = read_tum(small_bag.out_dir / "ground_truth.tum")
    truth = invert(truth[0]) @ truth
    odo, poses = Odometry(), []
    with open_bag(small_bag.bag) as reader:
        for scan in reader:
            pose, deskewed, _ = odo.register(scan.points, scan.times, scan.intensity)
            poses.append(pose)
            assert deskewed.shape[1] == 4 and len(deskewed) > 0.5 * len(scan)
    err = np.linalg.norm(np.array(poses)[:, :3, 3] - truth[: len(poses), :3, 3], axis=1)
    assert err.max() < 0.15, err.max()


def test_a_scan_too_sparse_to_register_takes_the_predicted_pose() -> None:
    rng = np.random.default_rng(0)
    odo = Odometry(OdometryParams(deskew=False))
    cloud = rng.uniform(-20, 20, (5000, 3))
    odo.register(cloud, None)
    pose, deskewed, registered = odo.register(np.zeros((0, 3)), None)
    assert odo.unregistered == 1 and deskewed.shape == (0, 4) and registered.shape == (0,)
    assert np.isfinite(pose).all()


def test_intensities_stay_with_their_points() -> None:
    rng = np.random.default_rng(1)
    cloud = rng.uniform(-20, 20, (8000, 3))
    cloud = cloud[np.linalg.norm(cloud, axis=1) > 2.0]
    times = np.linspace(-0.1, 0.0, len(cloud))
    out = Odometry().register(cloud, times, intensity=cloud[:, 0] * 10).deskewed
    assert np.allclose(out[:, 3], out[:, 0] * 10, atol=1e-6)  # first scan: no motion, no deskew shift


class _Collect(list):
    def __call__(self, sub) -> None:
        self.append(sub)


def _corridor(n: int = 4000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-60, -3, 0], [60, 3, 3], (n, 3))
    return np.column_stack([pts, rng.uniform(0, 100, n)])


def test_submaps_split_by_path_and_keep_scan_poses_relative_to_their_keypose() -> None:
    done = _Collect()
    builder = SubmapBuilder(SubmapParams(distance=3.0, descriptor_input="scan"), done)
    world = _corridor()
    poses = [_pose(0.1 * i, 0.0, 0.002 * i) for i in range(100)]
    for i, pose in enumerate(poses):
        local = (world[:, :3] - pose[:3, 3]) @ pose[:3, :3]  # the world seen from the scan pose
        builder.add(i, pose, np.column_stack([local, world[:, 3]]))
    builder.flush()
    assert all(29 <= len(s.scans) <= 31 for s in done[:-1])  # 3 m at 0.1 m per scan
    assert sum(len(s.scans) for s in done) == 100 and [s.index for s in done] == list(range(len(done)))
    for sub in done:
        for scan, rel in zip(sub.scans, sub.relative_poses):
            assert np.allclose(sub.keypose @ rel, poses[scan])
        # The cloud is in the keypose frame: mapped back to the world it lies on the corridor.
        back = sub.cloud.astype(np.float64) @ sub.keypose[:3, :3].T + sub.keypose[:3, 3]
        assert np.abs(back[:, 1]).max() < 3.01 and np.linalg.norm(sub.cloud[:, :2], axis=1).max() <= 40.0 + 1e-3
        assert sub.descriptor_cloud.shape[1] == 4 and len(sub.descriptor_cloud) <= len(world)


def test_sparse_scans_are_merged_into_descriptor_submaps() -> None:
    done = _Collect()
    builder = SubmapBuilder(SubmapParams(distance=3.0, merge_points=10_000, sparse_scan_points=5000), done)
    for i in range(40):
        builder.add(i, _pose(0.1 * i), _corridor(3000, seed=i))
    builder.flush()
    assert len(done[0].descriptor_cloud) == 10_000  # ON23-style: merged up to merge_points
    dense = _Collect()
    builder = SubmapBuilder(SubmapParams(distance=3.0, sparse_scan_points=2000), dense)
    for i in range(40):
        builder.add(i, _pose(0.1 * i), _corridor(3000, seed=i))
    builder.flush()
    assert len(dense[0].descriptor_cloud) <= 3000  # the keyframe scan alone


def test_a_standing_robot_still_closes_submaps() -> None:
    done = _Collect()
    builder = SubmapBuilder(SubmapParams(max_scans=5), done)
    for i in range(12):
        builder.add(i, np.eye(4), _corridor(500))
    assert [len(s.scans) for s in done] == [5, 5]


def test_an_odometry_jump_marks_its_submap_unreliable() -> None:
    """Constant-velocity driving (even turning) keeps sub-maps reliable; a pose that jumps by
    half a metre in one scan, as KISS-ICP does when it loses track or catches up, does not."""
    done, withdrawn = _Collect(), []
    builder = SubmapBuilder(SubmapParams(distance=3.0), done, lambda s: withdrawn.append(s.index))
    for i in range(100):
        pose = _pose(0.1 * i, 0.0, 0.01 * i)
        if i == 45:
            pose = pose @ _pose(0.5, 0.0, 0.0)
        builder.add(i, pose, _corridor(500, seed=i))
    builder.flush()
    jumped = [s for s in done if set(s.scans) & {j.scan for j in builder.jumps}]
    assert jumped and not any(s.reliable for s in jumped)
    # The sub-map before is withdrawn too (it may hold the lag a jump catches up with), and
    # reported as withdrawn after it had finished; every other sub-map stays in loops.
    before = {s.index - 1 for s in jumped} - {s.index for s in jumped}
    assert withdrawn == sorted(before) and not any(done[k].reliable for k in before)
    out = before | {s.index for s in jumped}
    assert [s.index for s in done if s.reliable] == [s.index for s in done if s.index not in out]
    assert sum(s.reliable for s in done) >= len(done) - 3
    # The jump is kept for the report: at scan 45, by the half metre (the scans after it, back on
    # the true path, depart from the jumped pose's prediction too).
    assert builder.jumps[0].scan == 45 and builder.jumps[0].translation_m == pytest.approx(0.5, abs=0.02)
    assert {j.scan for j in builder.jumps} <= {45, 46, 47}
    # Each is charged to the sub-map whose odometry factor spans it: the one holding the scan before.
    assert next(s for s in done if 44 in s.scans).jump_m >= builder.jumps[0].translation_m
    assert sum(s.jump_m for s in done) == pytest.approx(sum(j.translation_m for j in builder.jumps))


def _all_within(frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return frame, np.ones(len(frame), dtype=bool)


def _poses(params: OdometryParams, sweeps, register_frame: bool = False) -> np.ndarray:
    odo = Odometry(params)
    if register_frame:  # KISS-ICP's own registration step in place of slam-pr's
        odo._register = lambda points, norm, keep: _all_within(odo._kiss.register_frame(points, norm)[0])
    return np.array([odo.register(points, times).pose for _, points, times in sweeps])


# One thread: KISS-ICP's parallel reductions are not bit-for-bit repeatable across thread counts.
KISS_MOTION = OdometryParams(**PLAIN_KISS_ICP, num_threads=1)


def test_kiss_icps_motion_model_is_kiss_icp_exactly(orchard_sweeps) -> None:
    """``velocity_window=1, redeskew_deg=0`` is KISS-ICP's ``register_frame``, pose for pose: the
    bench's plain KISS-ICP baseline and slam-pr's odometry differ only in the motion model."""
    sweeps = orchard_sweeps[0][:60]
    assert np.allclose(_poses(KISS_MOTION, sweeps), _poses(KISS_MOTION, sweeps, register_frame=True), atol=1e-9)


def _step_errors(poses: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """RMS scan-to-scan error: translation (m) and heading (deg)."""
    est, ref = invert(poses[:-1]) @ poses[1:], invert(truth[:-1]) @ truth[1:]
    d = invert(ref) @ est
    return (float(np.sqrt(np.mean(np.sum(d[:, :3, 3] ** 2, axis=1)))),
            float(np.degrees(np.sqrt(np.mean(np.arctan2(d[:, 1, 0], d[:, 0, 0]) ** 2)))))


def _pitch_lag(poses: np.ndarray, truth: np.ndarray) -> float:
    """Correlation of the pitch error with the true pitch rate: negative where the pitch lags."""
    err = np.einsum("nji,njk->nik", truth[:, :3, :3], poses[:, :3, :3])
    steps = invert(truth[:-1]) @ truth[1:]
    return float(np.corrcoef(-np.arcsin(np.clip(err[1:, 2, 0], -1, 1)), -np.arcsin(np.clip(steps[:, 2, 0], -1, 1)))[0, 1])


def test_the_averaged_motion_and_redeskewing_steady_the_odometry() -> None:
    """Over the first lap of the small orchard (420 scans, three headland turns) slam-pr's motion
    model (module docstring) cuts KISS-ICP's scan-to-scan heading oscillation, and the odometry
    along the row is no worse. Measured with seeds 0, 1, 2, 3 (2026-12-24, roll and pitch
    averaged as the rest then): heading 0.13-0.17 -> 0.10-0.11 deg (23-35 % less), translation
    3-19 % less. Averaged over the window as well, roll and pitch lag the robot's rocking. Over
    the first 280 scans (two turns; 2026-12-24, seeds 0-3) the correlation of the pitch error with
    the pitch rate is -0.53, -0.34, -0.43, -0.25 (with the last scan's: -0.10, -0.04, -0.07,
    -0.05), and ATE 0.029, 0.035, 0.037, 0.032 m (0.028, 0.032, 0.035, 0.029 m). A simulation of
    its own: the session's shares its noise generator."""
    from conftest import ate, raw_sweep, small_config
    from slam_pr.sim.sequence import Simulation

    scans, tilt_scans = 420, 280
    sim = Simulation(small_config())
    truth = invert(sim.poses[0]) @ sim.poses[:scans]
    odometries = {"ours": Odometry(OdometryParams(num_threads=1)), "kiss": Odometry(KISS_MOTION),
                  "tilt averaged": Odometry(OdometryParams(num_threads=1, tilt_window=5))}
    poses = {name: [] for name in odometries}
    for k, (scan, _) in enumerate(zip(sim.sweeps(), range(scans))):  # streamed: not held twice
        points, times = raw_sweep(scan)
        for name, odometry in odometries.items():
            if name != "tilt averaged" or k < tilt_scans:
                poses[name].append(odometry.register(points, times).pose)
    ours, kiss, averaged = (np.array(poses[name]) for name in odometries)
    (t_ours, r_ours), (t_kiss, r_kiss) = _step_errors(ours, truth), _step_errors(kiss, truth)
    assert r_ours < 0.85 * r_kiss and t_ours < t_kiss, (r_ours, r_kiss, t_ours, t_kiss)
    assert odometries["ours"].redeskewed >= 3  # at least once in every turn
    assert np.linalg.norm(ours[:, :3, 3] - truth[:, :3, 3], axis=1).max() < 0.2
    ours, truth = ours[:tilt_scans], truth[:tilt_scans]  # the odometry is causal: its first scans' poses
    lag_ours, lag_averaged = _pitch_lag(ours, truth), _pitch_lag(averaged, truth)
    assert lag_averaged < -0.25 and lag_ours > -0.2, (lag_averaged, lag_ours)
    assert ate(ours, truth) < ate(averaged, truth)


def test_the_local_map_forgets_what_it_no_longer_sees(orchard_sweeps) -> None:
    """A standing robot; in the first sweep a vehicle 8 m ahead, gone after it. KISS-ICP's map
    keeps its points for as long as they are within range (the orchard seen on an earlier lap,
    with that lap's drift, stays in it too: on the two-lap orchard with mixed pixels the odometry
    then broke on its revisit); with ``local_map_scans`` it holds only the last scans' points."""
    _, points, times = orchard_sweeps[0][0]
    rng = np.random.default_rng(3)
    vehicle = rng.uniform([7.0, -1.0, 0.0], [9.0, 1.0, 1.5], (3000, 3))
    first = (np.concatenate([points, vehicle]), np.concatenate([times, np.zeros(len(vehicle))]))

    def vehicle_points(params: OdometryParams, vehicle_seen: bool = True) -> int:
        odo = Odometry(params)
        for p, t in [first if vehicle_seen else (points, times)] + [(points, times)] * 24:
            odo.register(p, t)
        m = np.asarray(odo._kiss.local_map.point_cloud())
        return int(np.count_nonzero(np.all((m > [6.9, -1.1, -0.1]) & (m < [9.1, 1.1, 1.6]), axis=1)))

    kept = vehicle_points(OdometryParams(num_threads=1, local_map_scans=0))
    window = OdometryParams(num_threads=1, local_map_scans=20)
    scene = vehicle_points(window, vehicle_seen=False)  # what the orchard itself has in that box
    forgot = vehicle_points(window)
    assert kept > 30 + scene and forgot == scene, (kept, forgot, scene)
