"""Mixed pixels (returns between a leaf's edge and the background) are found from the scan alone
and kept out of the odometry, which then holds where plain KISS-ICP breaks down."""

from __future__ import annotations

import numpy as np
import pytest

from slam_pr.mapping.mixed_pixels import mixed_pixels

GAP, MIN_GAP = 0.03, 0.1


def _scan_line(ranges: np.ndarray, elevation_deg: float, azimuth_step_deg: float = 0.2) -> np.ndarray:
    az = np.radians(np.arange(len(ranges)) * azimuth_step_deg)
    el = np.radians(elevation_deg)
    return np.stack([ranges * np.cos(el) * np.cos(az), ranges * np.cos(el) * np.sin(az),
                     np.full(len(ranges), ranges * np.sin(el))], axis=1)


def test_returns_between_a_leaf_and_the_wall_behind_it_are_flagged_and_surfaces_are_not() -> None:
    rng = np.random.default_rng(0)
    wall = 10.0 + rng.normal(0.0, 0.01, 200)  # a wall 10 m away, 1 cm of range noise
    ranges = wall.copy()
    ranges[80:100] = 4.0 + 0.002 * np.arange(20)  # a leaf 4 m away in front of it
    mixed = np.array([50, 60, 79, 100, 140])  # edge blends: anywhere between leaf and wall
    ranges[mixed] = [6.0, 7.5, 5.2, 8.8, 4.9]
    lines = [_scan_line(ranges, 0.0), _scan_line(wall, 1.33)]  # a second line, 1.33 deg above
    flagged = mixed_pixels(np.concatenate(lines), GAP, MIN_GAP)
    assert np.array_equal(np.flatnonzero(flagged), np.sort(mixed))


def test_a_grazing_surface_and_a_return_without_neighbours_are_kept() -> None:
    # The ground seen by one beam: range grows along the line, but smoothly (steps of 2 % of it).
    ground = _scan_line(8.0 * 1.02 ** np.arange(60), -7.0, azimuth_step_deg=0.2)
    lonely = _scan_line(np.array([3.0, 20.0]), 5.0, azimuth_step_deg=5.0)  # 5 deg apart: no neighbours
    assert not mixed_pixels(np.concatenate([ground, lonely]), GAP, MIN_GAP).any()


def test_scan_lines_are_told_apart_without_a_ring_field() -> None:
    """Two beams 0.33 deg apart (the VLP-32C's closest) seeing different ranges, returns
    interleaved in the message as a driver sends them: no return is taken for the other beam's
    neighbour."""
    a, b = _scan_line(np.full(100, 5.0), 0.0), _scan_line(np.full(100, 9.0), 0.33)
    points = np.stack([a, b], axis=1).reshape(-1, 3)
    assert not mixed_pixels(points, GAP, MIN_GAP).any()
    assert not mixed_pixels(points[:1], GAP, MIN_GAP).any() and len(mixed_pixels(points[:0], GAP, MIN_GAP)) == 0


def test_real_scans_lose_few_returns(hdl32) -> None:
    """On the real HDL-32E pair (foliage, a street: real range noise) 0.5 % of the returns are
    flagged; this fails if the filter starts eating surfaces."""
    for cloud in hdl32[:2]:
        share = mixed_pixels(cloud, GAP, MIN_GAP).mean()
        assert 0.0 < share < 0.02, share


def test_the_odometry_maps_without_mixed_pixels_and_returns_every_return(small_sim) -> None:
    """The first sweep of the small orchard with a fog of blends added along its beams: KISS-ICP's
    local map holds none of them, the deskewed frame that sub-maps are made of keeps them all,
    each with its own intensity, marked unregistered, and the share left out is counted."""
    from conftest import raw_sweep
    from slam_pr.mapping.odometry import Odometry, OdometryParams

    points, times = raw_sweep(next(iter(small_sim.sweeps())))
    rng = np.random.default_rng(1)
    pick = rng.choice(len(points), 2000, replace=False)
    fog = points[pick] * rng.uniform(1.2, 1.6, (len(pick), 1))  # between each return and 60 % beyond it
    points = np.concatenate([points, fog])
    times = np.concatenate([times, times[pick]])
    intensity = np.arange(len(points), dtype=np.float64)
    in_range = (np.linalg.norm(points, axis=1) > 1.0) & (np.linalg.norm(points, axis=1) < 50.0)
    for filtered in (True, False):
        odo = Odometry(OdometryParams(mixed_pixels=filtered, num_threads=1))
        _, frame, registered = odo.register(points, times, intensity)
        assert len(frame) == in_range.sum()
        assert np.array_equal(frame[:, 3], intensity[in_range])  # first sweep: no motion, no deskew
        assert registered.shape == (len(frame),)
        is_fog = intensity[in_range] >= len(points) - len(fog)
        local_map = {tuple(p) for p in np.round(np.asarray(odo._kiss.local_map.point_cloud()), 6)}
        fog_in_map = sum(tuple(p) in local_map for p in np.round(fog, 6))
        if filtered:
            assert fog_in_map < 0.02 * len(fog), fog_in_map
            assert 4.0 < odo.mixed_pixel_pct() < 40.0
            assert registered[is_fog].mean() < 0.1 and registered[~is_fog].mean() > 0.6
            assert 100.0 * (1.0 - registered.mean()) == pytest.approx(odo.mixed_pixel_pct(), abs=0.01)
        else:
            assert fog_in_map > 0.2 * len(fog), fog_in_map
            assert odo.mixed_pixel_pct() == 0.0 and registered.all()


def test_loops_are_verified_on_registered_returns_and_described_with_all() -> None:
    """A sub-map's verification cloud leaves out the returns the odometry did not register (the
    fog would inflate the registration's RMSE and break its overlap), while the cloud the model
    describes keeps every return, as the model was trained."""
    from slam_pr.mapping.submaps import SubmapBuilder, SubmapParams

    rng = np.random.default_rng(2)
    surface = np.column_stack([rng.uniform(-10, 10, (4000, 2)), np.zeros(4000)])
    fog = np.column_stack([rng.uniform(-10, 10, (1000, 2)), rng.uniform(0.5, 3.0, 1000)])
    scan = np.column_stack([np.concatenate([surface, fog]), np.arange(5000.0)])
    registered = np.arange(5000) < 4000
    finished = []
    builder = SubmapBuilder(SubmapParams(distance=1.0, voxel=0.2), finished.append)
    for i, x in enumerate((0.0, 2.0)):
        pose = np.eye(4)
        pose[0, 3] = x
        builder.add(i, pose, scan, registered=registered)
    (sub,) = finished
    assert len(sub.cloud) > 1000 and float(sub.cloud[:, 2].max()) < 0.01  # the surface, without the fog
    assert len(sub.descriptor_cloud) == 5000 and float(sub.descriptor_cloud[:, 2].max()) > 2.5
