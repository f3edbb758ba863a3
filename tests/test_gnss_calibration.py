"""GNSS fixes on a clock seconds off the scans', or from an antenna beside the LiDAR, show in the
fit of the odometry's path onto them, and are reported with the settings that fit; a lever arm
and a reach limit keep GNSS placement honest."""

from __future__ import annotations

import numpy as np
import pytest

from slam_pr.geometry import invert
from slam_pr.mapping.gnss_calibration import SEARCH_S, check_gnss
from slam_pr.mapping.segment_source import OUTSIDE, GnssParams, GnssSegments
from slam_pr.sim.sequence import START_NS, Simulation
from tests.conftest import small_config
from tests.test_mapping import drifting_odometry


def _sim(mode: str, lever=(0.0, 0.0, 0.0), clock_offset_s: float = 0.0) -> Simulation:
    cfg = small_config()
    gnss = cfg.gnss.model_copy(update={"mode": mode, "lever_arm_m": lever, "clock_offset_s": clock_offset_s})
    return Simulation(cfg.model_copy(update={"gnss": gnss}))


def _drifting(sim: Simulation) -> np.ndarray:
    """An odometry whose heading drifts 0.05 deg/m, in the first scan's frame."""
    return drifting_odometry(invert(sim.poses[0]) @ sim.poses, np.radians(0.05))


@pytest.fixture(scope="module")
def drive():
    """The small orchard (84 s: two rows each way, U-turns) with RTK fixes at 5 Hz from an
    antenna at the LiDAR's origin, on the LiDAR's clock, and a drifting odometry."""
    sim = _sim("rtk")
    return sim, _drifting(sim)


def _fix_stamps(sim: Simulation, offset_s: float = 0.0) -> np.ndarray:
    """The fixes' stamps, moved ``offset_s`` further ahead of the scans'."""
    return sim.fixes.stamps_ns + START_NS + round(offset_s * 1e9)


@pytest.mark.parametrize("lever, offset_s", [((0.0, 0.0, 0.0), -2.0), ((0.0, 0.0, 0.0), 0.3), ((0.0, 0.0, 0.0), 18.0),
                                             ((0.6, 0.0, 0.4), 1.5), ((0.0, 0.8, 0.0), 0.0), ((-0.5, 0.3, 0.0), -1.0)])
def test_a_clock_offset_and_a_lever_arm_are_found_and_reported_with_the_settings_that_fit(lever, offset_s) -> None:
    """Simulated so (an antenna ahead, beside or behind; GPS time's 18 s against UTC), the fit
    finds the offset to a few hundredths of a second and the lever arm to a few centimetres,
    though an antenna ahead looks like a later clock along the rows. Configured so, nothing is
    reported (measured: 0.12 m residual either way, against 0.65-5.5 m as stamped)."""
    sim = _sim("rtk", lever, offset_s)
    odometry = _drifting(sim)
    check = check_gnss(sim.stamps_ns, odometry, _fix_stamps(sim), sim.fixes.enu)
    assert abs(check.estimated_s - offset_s) < 0.05, check
    assert np.allclose(check.estimated_lever_m[:2], lever[:2], atol=0.08), check
    assert check.disagrees and check.rms_estimated_m < 0.2 < check.rms_applied_m
    warning = check.warning("Keyposes were placed wrong")
    assert ("gnss.time_offset_s:" in warning) == (abs(offset_s) >= 0.2)
    assert ("gnss.lever_arm_m: [" in warning) == (np.hypot(*lever[:2]) >= 0.2)
    told = check_gnss(sim.stamps_ns, odometry, _fix_stamps(sim), sim.fixes.enu, offset_s, lever)
    assert not told.disagrees and told.warning("-") is None
    assert told.rms_applied_m < 1.2 * told.rms_estimated_m  # the free lever arm takes up a little noise


@pytest.mark.parametrize("mode", ["rtk", "standalone"])
def test_fixes_configured_right_are_not_reported_even_wandering_standalone_ones(mode) -> None:
    """Standalone GNSS errors wander over a minute and pull the best fit off (measured: 0.07 s,
    a lever arm 0.4 m behind); the fit is hardly better there, so nothing is reported."""
    sim = _sim(mode)
    check = check_gnss(sim.stamps_ns, _drifting(sim), _fix_stamps(sim), sim.fixes.enu)
    assert check is not None and not check.disagrees, check


def test_a_path_that_cannot_show_an_offset_reports_none() -> None:
    """Straight at constant speed, a clock offset only slides the fixes along the path, which the
    fit's translation takes up: nothing fits better, so nothing is reported, whatever the offset.
    Fixes that no shift tried brings into the run (an hour off) give no check at all."""
    t = np.arange(0.0, 100.0, 0.1)
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, 0, 3] = t  # 1 m/s along x
    scan_ns = START_NS + np.round(t * 1e9).astype(np.int64)
    fix_t = t[::2]
    fix_xy = np.column_stack([fix_t, np.zeros_like(fix_t)]) + np.random.default_rng(0).normal(0, 0.02, (len(fix_t), 2))
    check = check_gnss(scan_ns, poses, scan_ns[::2] + 2 * 10**9, fix_xy)
    assert not check.disagrees and abs(check.rms_applied_m - check.rms_estimated_m) < 0.01
    assert check_gnss(scan_ns, poses, scan_ns[::2] + 3600 * 10**9, fix_xy) is None
    assert SEARCH_S >= 18.0  # GPS time runs 18 s ahead of UTC: a receiver stamping in it is in reach


def test_loop_closure_warns_of_an_offset_clock_and_places_right_once_told(drive) -> None:
    """Through the plugin API: fixes stamped 3 s ahead put row-end keyposes in the next segment,
    and the result says so; with ``gnss.time_offset_s: 3`` they are placed as the truth is."""
    from slam_pr.mapping.config import MapConfig
    from slam_pr.mapping.loop_closure import LoopClosure

    sim, odometry = drive
    cloud = np.random.default_rng(0).uniform(-10, 10, size=(500, 4))
    wrong, warnings = {}, {}
    for told in (0.0, 3.0):
        cfg = MapConfig()
        cfg.descriptor.model = "scancontext"  # fast; descriptors do not matter here
        cfg.submaps.distance = 1.0
        cfg.gnss.time_offset_s = told
        lc = LoopClosure(cfg, _enu(sim))
        for stamp, enu in zip(_fix_stamps(sim, 3.0), sim.fixes.enu):
            lc.add_gnss(int(stamp), enu, None)
        for k in range(sim.num_scans):
            lc.add_pose(odometry[k], cloud, int(sim.stamps_ns[k]))
        result = lc.finish()
        truth = sim.world.segments.label(sim.poses[[s.scans[0] for s in lc.submaps], :2, 3])
        wrong[told] = int(np.sum(lc.segments.labels() != truth))
        warnings[told] = result.gnss_warnings
        assert abs(result.gnss_check.estimated_s - 3.0) < 0.05
        if not told:
            assert f"gnss.time_offset_s: {result.gnss_check.estimated_s:.2f}" in " ".join(result.gnss_warnings)
    assert len(warnings[0.0]) == 1 and warnings[3.0] == []
    assert wrong[0.0] >= 10 and wrong[3.0] <= 1, wrong  # measured: 24 of 82, and 0


def _enu(sim: Simulation):
    """The world's segments as drawn in ENU (the simulated world frame is ENU at its datum)."""
    from slam_pr.segments import Segments

    segments = sim.world.segments
    return Segments(list(segments), frame="enu", meta={**segments.meta, "datum": sim.datum.to_dict()})


def test_placement_takes_the_antenna_lever_arm_off_the_fix(drive) -> None:
    """An antenna mounted 1.5 m ahead of the LiDAR: near a row end its fixes lie in the
    headland while the keypose is still in the row, unless the lever arm is subtracted."""
    sim, odometry = drive
    world = sim.poses[::10]
    lever = np.array([1.5, 0.3, 0.0])
    antenna = world[:, :3, :3] @ lever + world[:, :3, 3]
    truth = sim.world.segments.label(world[:, :2, 3])
    wrong = {}
    for known in (False, True):
        source = GnssSegments(sim.world.segments, GnssParams(lever_arm_m=tuple(lever) if known else (0, 0, 0)))
        for k, pose in enumerate(odometry[::10]):
            source.add(pose)
            source.add_fix(k, antenna[k])
        wrong[known] = int(np.sum(source.labels() != truth))
    assert wrong[True] == 0 and wrong[False] >= 3, wrong


def test_keyposes_beyond_the_reach_of_every_fix_are_left_in_no_segment(drive) -> None:
    """After the last fix (GNSS lost for good) keyposes are placed by the last fit only within
    ``placement_max_reach_m`` of path; beyond it, drift would choose their row."""
    sim, odometry = drive
    world = sim.poses[::10]
    source = GnssSegments(sim.world.segments, GnssParams(placement_max_reach_m=20.0))
    for k, pose in enumerate(odometry[::10]):
        source.add(pose)
        if k < 30:
            source.add_fix(k, world[k, :3, 3])
    path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(odometry[::10, :3, 3], axis=0), axis=1))])
    beyond = path > path[29] + 20.0
    labels = source.labels()
    assert beyond.sum() > 10 and np.all(labels[beyond] == OUTSIDE)
    counts = source.placement_counts()
    assert counts["keyposes_unplaced"] == beyond.sum()
    assert counts["keyposes_placed_by_fit"] == len(labels) - 30 - beyond.sum()
