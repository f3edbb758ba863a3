"""The ground as a height constraint (``slam_pr.mapping.ground_height``)."""

from __future__ import annotations

import numpy as np

from slam_pr.geometry import invert, rpy_to_matrix, transform_points
from slam_pr.mapping.ground_height import MIN_RETURNS, GroundHeights


def _ground(rng: np.random.Generator, n: int = 3000, radius: float = 20.0) -> np.ndarray:
    """Rough ground sloping at 4 % along x and 2 % along y, 1.5 m below a sensor at the origin."""
    xy = rng.uniform(-radius, radius, (n, 2))
    z = -1.5 + 0.04 * xy[:, 0] + 0.02 * xy[:, 1] + 0.05 * np.sin(xy[:, 0]) * np.cos(0.7 * xy[:, 1])
    return np.column_stack([xy, z + rng.normal(0.0, 0.01, n)])


def _error(lift: float, roll_deg: float, pitch_deg: float, along: float) -> np.ndarray:
    """A pose error: turned about the sensor, lifted, and slid ``along`` x."""
    e = np.eye(4)
    e[:3, :3] = rpy_to_matrix(np.radians(roll_deg), 0.0, 0.0) @ rpy_to_matrix(0.0, np.radians(pitch_deg), 0.0)
    e[:3, 3] = [along, 0.0, lift]
    return e


def test_a_lifted_and_tilted_sweep_is_levelled_and_its_slide_along_the_ground_left_alone() -> None:
    """The ground observes height, roll and pitch; it must correct those and nothing else, since
    a slide along level ground is what it cannot observe (ground.py: the rings' pull)."""
    rng = np.random.default_rng(0)
    heights = GroundHeights(cell=1.0, max_range=50.0)
    truth = np.eye(4)
    truth[:3, 3] = [3.0, -1.0, 0.2]
    world = _ground(rng) + truth[:3, 3]
    heights.add(world, truth[:3, 3])  # the first sweep, placed right
    scan = transform_points(invert(truth), _ground(rng) + truth[:3, 3])  # the next sweep, sensor frame
    wrong = truth @ _error(lift=0.12, roll_deg=0.8, pitch_deg=-0.6, along=0.5)
    fixed = heights.correction(transform_points(wrong, scan), wrong[:3, 3]) @ wrong
    off = invert(truth) @ fixed
    roll, pitch = np.degrees(np.arctan2(off[2, 1], off[2, 2])), np.degrees(np.arcsin(-off[2, 0]))
    assert abs(off[0, 3] - 0.5) < 0.05  # the slide along x stays: the ground cannot see it
    # and the sensor is put back at its height over the ground where it now is: 4 % higher 0.5 m on
    assert abs(off[2, 3] - 0.04 * 0.5) < 0.01 and abs(roll) < 0.05 and abs(pitch) < 0.05
    assert heights.corrected == 1


def test_a_sweep_over_ground_not_yet_mapped_is_left_as_it_is() -> None:
    rng = np.random.default_rng(1)
    heights = GroundHeights(cell=1.0, max_range=50.0)
    heights.add(_ground(rng, radius=5.0), np.zeros(3))
    far = _ground(rng, n=MIN_RETURNS * 10, radius=5.0) + [30.0, 0.0, 0.1]  # 30 m away: no mapped cell
    assert np.array_equal(heights.correction(far, np.array([30.0, 0.0, 0.0])), np.eye(4))
    assert heights.skipped == 1


def test_an_implausible_correction_is_not_applied() -> None:
    """Ground 0.5 m off (a bank, a vehicle parked where there was ground) is not trusted."""
    rng = np.random.default_rng(2)
    heights = GroundHeights(cell=1.0, max_range=50.0)
    heights.add(_ground(rng), np.zeros(3))
    assert np.array_equal(heights.correction(_ground(rng) + [0.0, 0.0, 0.5], np.zeros(3)), np.eye(4))


def test_the_map_follows_the_ground_it_sees_and_forgets_what_is_out_of_range() -> None:
    rng = np.random.default_rng(3)
    heights = GroundHeights(cell=1.0, max_range=30.0)
    heights.add(_ground(rng, radius=10.0), np.zeros(3))
    for _ in range(3):  # three sweeps of the same ground 6 cm higher (a revisit drifted by 6 cm)
        heights.add(_ground(rng, radius=10.0) + [0.0, 0.0, 0.06], np.zeros(3))
    probe = _ground(rng, radius=10.0) + [0.0, 0.0, 0.045]
    assert abs(heights.correction(probe, np.zeros(3))[2, 3]) < 0.005  # now three parts new, one part old
    heights.add(np.zeros((0, 3)), np.array([45.0, 0.0, 0.0]))  # the sensor moved 45 m away
    assert np.array_equal(heights.correction(_ground(rng, radius=10.0), np.zeros(3)), np.eye(4))


def _height_errors(seed: int, scans: int, **params) -> float:
    """The largest height error of the odometry over the first ``scans`` of a simulated OS-16
    orchard (two 15 m rows), before any alignment."""
    from conftest import raw_sweep
    from slam_pr.mapping.odometry import Odometry, OdometryParams
    from slam_pr.sim.config import SensorParams, SimConfig, TrajectoryParams, WorldParams
    from slam_pr.sim.sequence import Simulation

    sim = Simulation(SimConfig(world=WorldParams(kind="orchard", rows=2, row_length=15.0),
                               sensor=SensorParams(name="os16"), trajectory=TrajectoryParams(laps=1),
                               seed=seed, max_scans=scans))
    truth = invert(sim.poses[0]) @ sim.poses
    odometry = Odometry(OdometryParams(num_threads=1, **params))
    poses = np.array([odometry.register(*raw_sweep(scan)).pose for scan in sim.sweeps()])
    assert len(poses) == scans
    return float(np.abs(poses[:, 2, 3] - truth[:scans, 2, 3]).max())


def test_a_16_beam_orchard_odometry_keeps_its_height_on_the_ground() -> None:
    """OS-16 orchard, the first 180 scans. With its ground thinned, registration holds height
    loosely: the largest height error was 0.17-0.78 m (seeds 0-5). Levelled on all its ground
    returns (``ground_height``, on by default where the ground is thinned): 0.03-0.12 m."""
    levelled = _height_errors(1, 180)
    loose = _height_errors(1, 180, ground_height="off")
    assert levelled < 0.15 < 0.3 < loose, (levelled, loose)
