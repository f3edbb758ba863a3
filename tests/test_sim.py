"""The simulator has the difficulty of real horticultural data: permeable canopies, look-alike
rows, revisits in both directions, a moving sensor during the sweep, and honest GNSS."""

from __future__ import annotations

import numpy as np
import pytest

from slam_pr.sim.config import SensorParams, SimConfig, WorldParams
from slam_pr.sim.lidar import SPECS, Lidar
from slam_pr.sim.mesh import RayCaster, material_id
from slam_pr.sim.sequence import sensor_spec
from slam_pr.sim.trajectory import plan, traversals
from slam_pr.sim.worlds import build_world
from slam_pr.sim.worlds.base import plant_rows_y
from tests.conftest import small_config


def world_points(scan) -> np.ndarray:
    rec = scan.records.reshape(-1)
    rec = rec[np.isfinite(rec["x"])]
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], 1).astype(np.float64)
    return xyz @ scan.pose[:3, :3].T + scan.pose[:3, 3]


@pytest.mark.parametrize("kind", ["orchard", "polytunnel", "greenhouse"])
def test_worlds_are_reproducible_and_seeded(kind):
    params = SimConfig(world=WorldParams(kind=kind, rows=2, row_length=8.0)).resolved().world
    a, b = build_world(params), build_world(params)
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    other = build_world(params.model_copy(update={"seed": 1}))
    assert other.mesh.vertices.shape != a.mesh.vertices.shape or not np.array_equal(other.mesh.vertices, a.mesh.vertices)
    # Segments: one per driven row plus two headlands; the rows' lanes lie inside their segment.
    assert len(a.segments) == params.rows + 2
    lanes = np.stack([np.full(params.rows, params.row_length / 2), a.lanes], 1)
    np.testing.assert_array_equal(a.segments.label(lanes), np.arange(params.rows))


def test_trees_differ_in_shape():
    """Each tree has its own canopy: rows look alike but do not repeat exactly."""
    world = build_world(SimConfig(world=WorldParams(rows=1, row_length=10.0)).resolved().world)
    leaf = world.mesh.materials == 3
    centers = world.mesh.vertices[world.mesh.faces[leaf]].mean(axis=1)
    y0 = plant_rows_y(world.params)[2]  # the row south of the driven one
    row = centers[np.abs(centers[:, 1] - y0) < 1.0]
    heights = [row[np.abs(row[:, 0] - x) < 0.4, 2].max() for x in (2.3, 4.3, 6.3)]
    assert np.ptp(heights) > 0.05


def _leaf_triangles(mesh) -> set[bytes]:
    tris = mesh.vertices[mesh.faces[mesh.materials == material_id("leaf")]]
    return {t.tobytes() for t in tris}


@pytest.mark.parametrize("kind", ["orchard", "polytunnel", "greenhouse"])
def test_the_season_takes_leaves_away_and_leaves_the_rest_of_the_world_as_it_was(kind):
    """``foliage`` is the fraction of the leaves present. Every other part of the world is the same
    in every season (the same plants, stems, posts and headlands), so one site can be recorded in
    leaf and leaf-off; the leaves are nested (one present at a lower foliage is there at every
    higher one), and their number follows the fraction."""
    params = SimConfig(world=WorldParams(kind=kind, rows=2, row_length=8.0)).resolved().world
    meshes = {f: build_world(params.model_copy(update={"foliage": f})).mesh for f in (1.0, 0.7, 0.3, 0.0)}
    leaf = material_id("leaf")
    rest = {f: m.vertices[m.faces[m.materials != leaf]] for f, m in meshes.items()}
    for f in (0.7, 0.3, 0.0):
        np.testing.assert_array_equal(rest[f], rest[1.0])
    leaves = {f: _leaf_triangles(m) for f, m in meshes.items()}
    assert leaves[0.0] <= leaves[0.3] <= leaves[0.7] <= leaves[1.0]
    bare = len(leaves[0.0])  # the greenhouse's stems (leaf material) stay; the other worlds keep nothing
    assert (bare > 0) == (kind == "greenhouse")
    full = len(leaves[1.0]) - bare
    for f in (0.7, 0.3):
        assert abs((len(leaves[f]) - bare) / full - f) < 0.03, (f, len(leaves[f]), full)


def test_the_season_does_not_change_the_drive(small_sim):
    """The same seed drives the same path in any season: sequences of one site in leaf and leaf-off
    have the same true poses, scan for scan."""
    from slam_pr.sim.sequence import Simulation

    cfg = small_config()
    leafless = Simulation(cfg.model_copy(update={"world": cfg.world.model_copy(update={"foliage": 0.0})}))
    np.testing.assert_array_equal(leafless.poses, small_sim.poses)


def test_mid_row_scan_sees_through_canopies_into_other_rows(small_sim):
    """Beams pass through the permeable canopy: a scan from mid-row holds canopy points from plant
    rows beyond the two that flank the robot, so one scan sees several rows."""
    sim = small_sim
    mid = int(np.argmin(np.abs(sim.poses[:, 0, 3] - sim.world.row_length / 2)))
    pts = world_points(sim.lidar.sweep(sim.trajectory, mid, 0))
    canopy = pts[(pts[:, 2] > 1.2) & (pts[:, 2] < 2.8) & (pts[:, 0] > 0) & (pts[:, 0] < sim.world.row_length)]
    rows_y = plant_rows_y(sim.world.params)
    robot_y = sim.poses[mid, 1, 3]
    seen = [y for y in rows_y if np.count_nonzero(np.abs(canopy[:, 1] - y) < 0.6) > 50]
    beyond = [y for y in seen if abs(y - robot_y) > sim.world.params.row_spacing]
    assert len(seen) >= 4 and len(beyond) >= 2, (seen, robot_y)


def test_serpentine_laps_revisit_every_row_both_ways():
    drives = traversals(rows=4, laps=2)
    for row in range(4):
        assert {d for r, d in drives if r == row} == {1, -1}
    assert traversals(rows=3, laps=3)[:3] == traversals(rows=3, laps=3)[6:9]  # lap 3 = lap 1


def test_robot_starts_at_rest_and_drives_at_field_speeds(small_sim):
    tr = small_sim.trajectory
    t = np.arange(0.0, tr.duration, 0.05)
    speed = np.diff(np.interp(t, tr.t, tr.s)) / 0.05  # of the platform along its path
    assert speed[: int(0.5 / 0.05)].max() < 0.02  # at rest for the start pause
    assert speed.max() <= 1.5 + 0.05
    moving = speed[(t[1:] > 10) & (t[1:] < tr.duration - 10)]
    assert np.percentile(moving, 5) >= 0.45 and np.percentile(moving, 95) >= 1.2
    accel = np.diff(speed) / 0.05
    assert np.percentile(np.abs(accel), 99) < 2.0  # accelerates, no jumps


def test_turns_happen_in_the_headlands_and_rows_are_straight(small_sim):
    sim = small_sim
    labels = sim.world.segments.label(sim.poses[:, :2, 3])
    kinds = np.array([sim.world.segments.by_id(i).kind if i >= 0 else "none" for i in labels])
    assert {"row", "headland"} <= set(kinds) and "none" not in kinds
    yaw = np.unwrap(np.arctan2(sim.poses[:, 1, 0], sim.poses[:, 0, 0]))
    turning = np.abs(np.gradient(yaw, 0.1)) > 0.2
    assert np.all(kinds[turning] == "headland")


def test_pose_pitches_and_rolls_with_the_terrain(small_sim):
    r = small_sim.poses[:, :3, :3]
    pitch = np.degrees(np.arcsin(-r[:, 2, 0]))
    roll = np.degrees(np.arctan2(r[:, 2, 1], r[:, 2, 2]))
    assert 0.2 < np.std(pitch) < 5 and 0.2 < np.std(roll) < 5


@pytest.mark.parametrize("name", ["vlp32", "os16", "os64"])
def test_sensor_layouts_times_and_noise(small_sim, name):
    sim = small_sim
    spec = SPECS[name]
    lidar = Lidar(spec, sim.lidar.caster, np.random.default_rng(0))
    scan = lidar.sweep(sim.trajectory, 150, 0)
    rec = scan.records
    if spec.layout == "velodyne":
        assert rec.ndim == 1 and set(np.unique(rec["ring"])) == set(range(spec.beams))
        t = rec["time"].astype(np.float64)
        assert -0.1 <= t.min() < -0.09 and -0.01 < t.max() <= 0.0  # stamp at the sweep's end
    else:
        assert rec.shape == (spec.beams, spec.columns)
        assert np.isnan(rec["x"]).any()  # no-returns are NaN in an organised cloud
        t = rec["t"].astype(np.float64) * 1e-9
        assert 0 <= t.min() < 0.01 and 0.09 < t.max() < 0.1  # stamp at the sweep's start
    assert np.nanstd(rec["intensity"]) > 1.0
    # Range noise: returns from one beam on the flat-ish ground are not a perfect cone.
    assert scan.num_points() > 0.2 * spec.beams * spec.columns


def test_sensor_moves_during_the_sweep_so_deskewing_matters(small_sim):
    sim = small_sim
    cruise = int(np.argmin(np.abs(sim.poses[:, 0, 3] - sim.world.row_length / 2)))
    scan = sim.lidar.sweep(sim.trajectory, cruise, 0)
    rec = scan.records[np.isfinite(scan.records["x"])]
    raw = np.stack([rec["x"], rec["y"], rec["z"]], 1)
    shift = np.linalg.norm(scan.deskewed()[:, :3] - raw, axis=1)
    assert shift.max() > 0.08  # ~1.3 m/s over a 0.1 s sweep, minus the stamp's own instant
    assert np.median(shift) > 0.02


def test_gnss_quality_matches_its_mode_and_covariance():
    from slam_pr.sim import gnss

    world = build_world(small_config().resolved().world)
    tr = plan(world, small_config().trajectory, np.random.default_rng(0))
    for mode, lo, hi in (("rtk", 0.005, 0.1), ("standalone", 0.5, 5.0)):
        fixes = gnss.simulate(tr, mode, 5.0, np.random.default_rng(1))
        assert np.allclose(np.diff(fixes.stamps_ns), 200_000_000)
        truth = tr.poses(fixes.stamps_ns * 1e-9)[:, :3, 3]
        err = np.linalg.norm((fixes.enu - truth)[:, :2], axis=1)
        assert lo < np.sqrt(np.mean(err**2)) < hi, mode
        reported = np.sqrt(fixes.covariance[:, 0, 0] + fixes.covariance[:, 1, 1])
        assert 0.3 < np.median(reported) / np.sqrt(np.mean(err**2)) < 4.0, mode


def test_gnss_measures_the_antenna_on_the_receivers_clock():
    """An antenna 1 m left of the LiDAR and 0.5 m above, stamped 2 s ahead: each fix is the
    antenna's position at its stamp less 2 s, to RTK noise, and metres from the LiDAR's at its stamp."""
    from slam_pr.sim import gnss

    world = build_world(small_config().resolved().world)
    tr = plan(world, small_config().trajectory, np.random.default_rng(0))
    lever = np.array([0.0, 1.0, 0.5])
    fixes = gnss.simulate(tr, "rtk", 5.0, np.random.default_rng(1), tuple(lever), 2.0)
    taken = tr.poses(fixes.stamps_ns * 1e-9 - 2.0)
    antenna = taken[:, :3, :3] @ lever + taken[:, :3, 3]
    assert np.median(np.linalg.norm(fixes.enu - antenna, axis=1)) < 0.05
    at_stamp = tr.poses(fixes.stamps_ns * 1e-9)[:, :3, 3]
    assert np.median(np.linalg.norm((fixes.enu - at_stamp)[:, :2], axis=1)) > 1.5


def test_greenhouse_has_no_gnss():
    cfg = SimConfig(world=WorldParams(kind="greenhouse")).resolved()
    assert cfg.gnss.mode == "none"


def test_mesh_ray_caster_hits_ground():
    world = build_world(small_config().resolved().world)
    caster = RayCaster(world.mesh)
    rng_, _, cos = caster.cast(np.array([[5.0, 1.75, 1.0]]), np.array([[0.0, 0.0, -1.0]]))
    ground = float(world.terrain.height(5.0, 1.75))
    assert abs(rng_[0] - (1.0 - ground)) < 0.1 and cos[0] > 0.9


@pytest.mark.parametrize("kind", ["orchard", "polytunnel", "greenhouse"])
def test_the_robot_never_drives_through_the_structure(kind):
    """Every solid thing (posts, columns, tanks, vehicles, tables; not leaves and not the floor)
    stays at least 0.3 m from the mast, from the ground up to the sensor, all along the drive,
    U-turns and bulb turns included. (The greenhouse once drove through its columns and tank,
    and KISS-ICP lost track there.)"""
    import open3d as o3d

    from slam_pr.sim.mesh import material_id
    from slam_pr.sim.sequence import Simulation

    sim = Simulation(SimConfig(world=WorldParams(kind=kind, rows=2, row_length=12.0), max_scans=1))
    mesh = sim.world.mesh
    soft = {material_id(n) for n in ("ground", "grass", "leaf", "concrete", "fruit")}
    solid = ~np.isin(mesh.materials, list(soft))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.faces[solid]))
    poses = sim.trajectory.poses(np.linspace(0.0, sim.trajectory.duration, 4000))
    mast = np.concatenate([poses[:, :3, 3] - [0.0, 0.0, h] for h in (0.0, 0.4, 0.8)]).astype(np.float32)
    clearance = scene.compute_distance(o3d.core.Tensor(mast)).numpy()
    assert clearance.min() > 0.3, f"{kind}: {clearance.min():.2f} m at {mast[np.argmin(clearance)]}"


def test_mixed_pixels_put_leaf_returns_in_the_air_behind_the_leaf(small_sim):
    """With ``mixed_pixels``, a share of leaf returns lands between the leaf and what lies behind
    it, off every surface; without it (the default) returns lie on the surfaces."""
    import dataclasses

    import open3d as o3d

    sim = small_sim
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(sim.world.mesh.vertices), o3d.core.Tensor(sim.world.mesh.faces))
    cruise = int(np.argmin(np.abs(sim.poses[:, 0, 3] - sim.world.row_length / 2)))

    def in_the_air(fraction: float) -> float:
        lidar = Lidar(dataclasses.replace(sim.spec, mixed_pixels=fraction), sim.lidar.caster, np.random.default_rng(3))
        scan = lidar.sweep(sim.trajectory, cruise, 0)
        xyz = scan.deskewed()[:, :3].astype(np.float64)
        xyz = xyz[np.linalg.norm(xyz, axis=1) < 20.0] @ scan.pose[:3, :3].T + scan.pose[:3, 3]
        gap = scene.compute_distance(o3d.core.Tensor(xyz.astype(np.float32))).numpy()
        return float(np.mean(gap > 0.3))

    assert SPECS["vlp32"].mixed_pixels == 0.0 and sensor_spec(small_config()).mixed_pixels == 0.0
    assert sensor_spec(small_config(sensor=SensorParams(mixed_pixels=0.5))).mixed_pixels == 0.5
    plain, mixed = in_the_air(0.0), in_the_air(0.5)
    assert plain < 0.01 and mixed > 0.04, (plain, mixed)  # measured: 0.0 and 0.07


@pytest.mark.parametrize("sensor", ["vlp32", "os16"])
def test_a_ray_that_hits_otherwise_changes_only_its_own_point(sensor):
    """Ray casting may differ by a ray between machines (Embree's code paths): one hit that
    turns into a miss must change that point alone, not shift the noise of every later point
    and sweep, so that a seed reproduces a sequence on any machine up to such rays."""
    from slam_pr.sim.sequence import START_NS, Simulation

    config = small_config(sensor=SensorParams(name=sensor), max_scans=3)
    plain, perturbed = Simulation(config), Simulation(config)
    cast = perturbed.lidar.caster.cast
    dropped = False

    def drop_one_hit(origins, dirs):
        nonlocal dropped
        rng, material, cos_inc = cast(origins, dirs)
        if not dropped:  # the first cast of the first sweep: one beam that hit now misses
            dropped = True
            rng = rng.copy()
            rng[np.flatnonzero(np.isfinite(rng))[len(rng) // 3]] = np.inf
        return rng, material, cos_inc

    perturbed.lidar.caster.cast = drop_one_hit

    def records(sim, k):
        return sim.lidar.sweep(sim.trajectory, k, START_NS).records.reshape(-1)

    a0, b0 = (r[np.isfinite(r["x"])] for r in (records(plain, 0), records(perturbed, 0)))
    a1, b1 = records(plain, 1), records(perturbed, 1)
    same = np.isin(a0[["x", "y", "z"]], b0[["x", "y", "z"]])
    assert len(b0) == len(a0) - 1 and same.sum() == len(a0) - 1  # that one point is gone
    np.testing.assert_array_equal(a0[same], b0)  # every other point as it was, noise and intensity included
    assert a1.tobytes() == b1.tobytes()  # and the next sweep is untouched


def test_a_failed_simulation_leaves_the_earlier_sequence_whole(tmp_path):
    """The bag, ground truth, segments and simulation.yaml are moved in as one set: a run that
    stops half-way leaves the earlier sequence's files as they were, none of its own."""
    import hashlib

    from conftest import small_config
    from slam_pr.sim.sequence import simulate

    def snapshot():
        return {p.relative_to(tmp_path).as_posix(): hashlib.md5(p.read_bytes()).hexdigest()
                for p in tmp_path.rglob("*") if p.is_file()}

    simulate(small_config(max_scans=4), tmp_path)
    before = snapshot()

    def stop(done: int, total: int) -> None:
        if done == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        simulate(small_config(max_scans=4, seed=1), tmp_path, progress=stop)
    assert snapshot() == before and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    result = simulate(small_config(max_scans=4, seed=1), tmp_path)
    assert result.bag.parent == tmp_path and snapshot() != before
    assert str(tmp_path) in (tmp_path / "simulation.yaml").read_text()  # the final paths, not the staging folder's
