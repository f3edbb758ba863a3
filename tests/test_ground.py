"""Ground returns in registration (``slam_pr.mapping.ground``): a few per patch of ground."""

from __future__ import annotations

import numpy as np

from slam_pr.geometry import invert
from slam_pr.mapping.ground import thinned_ground
from slam_pr.mapping.odometry import Odometry, OdometryParams


def test_the_ground_keeps_one_return_per_cell_and_the_structure_all() -> None:
    """Sloping ground (5 %, so a level threshold would not find it) under a pole and a canopy."""
    rng = np.random.default_rng(0)
    xy = rng.uniform(-12.0, 12.0, (4000, 2))
    ground = np.column_stack([xy, -1.1 + 0.05 * xy[:, 0] + rng.normal(0.0, 0.02, len(xy))])
    pole = np.column_stack([np.full(50, 4.1), np.full(50, 2.1), np.linspace(-0.5, 1.5, 50)])  # above the ground
    canopy = rng.uniform([-6.0, -6.0, 0.2], [-2.0, -2.0, 2.0], (500, 3))  # above the sensor's height: never ground
    points = np.concatenate([ground, pole, canopy])
    keep = thinned_ground(points, cell=3.0, band=0.3)
    assert keep[len(ground):].all()
    cells = {tuple(c) for c in np.floor(ground[:, :2] / 3.0).astype(int)}
    kept = np.floor(ground[keep[: len(ground)], :2] / 3.0).astype(int)
    assert len(kept) == len(cells) == len({tuple(c) for c in kept})  # one per cell, in every cell


def test_auto_thins_the_ground_of_a_sparse_sensor_only() -> None:
    """A dense sensor's ground holds its height: thinned, a VLP-32's odometry rose and fell by
    0.26-0.32 m where it kept to 0.06-0.12 m (docs/benchmarks.md, "Ground rings"). The first
    sweep registered decides."""
    rng = np.random.default_rng(1)

    def thinned(returns: int, mode: str = "auto") -> bool | None:
        odo = Odometry(OdometryParams(num_threads=1, deskew=False, ground_thinning=mode))
        first = rng.uniform(-20.0, 20.0, (returns, 3))
        odo.register(first, None)
        odo.register(first[: returns // 2], None)  # later sweeps do not change it
        # the ground height step (ground_height.py) goes with the thinning under its own "auto"
        assert (odo.heights is not None) == odo.ground_thinned
        return odo.ground_thinned

    assert thinned(15_000) and not thinned(40_000)
    assert thinned(40_000, "on") and not thinned(15_000, "off")


def test_a_16_beam_odometry_keeps_up_with_a_robot_moving_off_in_a_tunnel() -> None:
    """Simulated OS-16 polytunnel, the first 70 scans: 1 s at rest, then 0.4 m/s^2 along the row.
    Point-to-point ICP on every ground return (``ground_thinning: off``) barely registered the
    robot moving off: its largest error was 0.62-1.61 m (seeds 0-5); with the ground thinned,
    0.09-0.15 m (ground.py), and levelled on the ground as well (the default), 0.08-0.12 m."""
    from conftest import raw_sweep
    from slam_pr.sim.config import SensorParams, SimConfig, TrajectoryParams, WorldParams
    from slam_pr.sim.sequence import Simulation

    sim = Simulation(SimConfig(world=WorldParams(kind="polytunnel", rows=2, row_length=15.0),
                               sensor=SensorParams(name="os16"), trajectory=TrajectoryParams(laps=1),
                               seed=2, max_scans=70))
    truth = invert(sim.poses[0]) @ sim.poses
    thinned = Odometry(OdometryParams(num_threads=1))  # auto: an OS-16's sweeps are sparse
    every = Odometry(OdometryParams(num_threads=1, ground_thinning="off"))
    poses_thinned, poses_every = [], []
    for scan in sim.sweeps():
        points, times = raw_sweep(scan)
        poses_thinned.append(thinned.register(points, times).pose)
        poses_every.append(every.register(points, times).pose)
    n = len(poses_thinned)

    def worst(poses: list) -> float:
        return float(np.linalg.norm(np.array(poses)[:, :3, 3] - truth[:n, :3, 3], axis=1).max())

    assert thinned.ground_thinned and n == 70 and np.linalg.norm(truth[n - 1, :3, 3]) > 3.0  # the robot did move off
    assert worst(poses_thinned) < 0.2 < 0.5 < worst(poses_every), (worst(poses_thinned), worst(poses_every))
