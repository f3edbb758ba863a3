"""A GNSS clock seconds off the scans' shows in the fit of the odometry's path onto the fixes, and
is reported; a lever arm and a reach limit keep GNSS placement honest."""

from __future__ import annotations

import numpy as np
import pytest

from slam_pr.geometry import invert
from slam_pr.mapping.gnss_clock import SEARCH_S, check_clock
from slam_pr.mapping.segment_source import OUTSIDE, GnssParams, GnssSegments
from slam_pr.sim.sequence import START_NS, Simulation
from tests.conftest import small_config
from tests.test_mapping import drifting_odometry


def _sim(mode: str) -> Simulation:
    cfg = small_config()
    return Simulation(cfg.model_copy(update={"gnss": cfg.gnss.model_copy(update={"mode": mode})}))


@pytest.fixture(scope="module")
def drive():
    """The small orchard (84 s: two rows each way, U-turns) with RTK fixes at 5 Hz, and an
    odometry whose heading drifts 0.05 deg/m, in the first scan's frame."""
    sim = _sim("rtk")
    return sim, drifting_odometry(invert(sim.poses[0]) @ sim.poses, np.radians(0.05))


def _fix_stamps(sim: Simulation, offset_s: float) -> np.ndarray:
    """The fixes' stamps on a GNSS clock ``offset_s`` ahead of the scans'."""
    return sim.fixes.stamps_ns + START_NS + round(offset_s * 1e9)


@pytest.mark.parametrize("offset_s", [-2.0, 0.3, 3.0, 18.0])
def test_an_offset_gnss_clock_is_found_to_hundredths_of_a_second_and_reported(drive, offset_s) -> None:
    sim, odometry = drive
    stamps = _fix_stamps(sim, offset_s)
    check = check_clock(sim.stamps_ns, odometry[:, :2, 3], stamps, sim.fixes.enu)
    assert abs(check.estimated_s - offset_s) < 0.03, check
    assert check.disagrees and f"{check.estimated_s:+.2f} s off" in check.warning("Keyposes were placed wrong")
    told = check_clock(sim.stamps_ns, odometry[:, :2, 3], stamps, sim.fixes.enu, applied_s=offset_s)
    assert not told.disagrees and told.warning("-") is None and abs(told.estimated_s - offset_s) < 0.03
    assert told.rms_applied_m < 1.05 * told.rms_estimated_m < 0.6 * check.rms_applied_m  # shifted as told, they fit


@pytest.mark.parametrize("mode", ["rtk", "standalone"])
def test_clocks_that_agree_are_not_reported_even_with_wandering_standalone_fixes(mode) -> None:
    """Standalone GNSS errors wander over a minute and bias the best shift by a few tenths of a
    second; the fit is hardly better there, so nothing is reported."""
    sim = _sim(mode)
    check = check_clock(sim.stamps_ns, (invert(sim.poses[0]) @ sim.poses)[:, :2, 3], _fix_stamps(sim, 0.0),
                        sim.fixes.enu)
    assert check is not None and not check.disagrees, check


def test_a_path_that_cannot_show_an_offset_reports_none() -> None:
    """Straight at constant speed, a clock offset only slides the fixes along the path, which the
    fit's translation takes up: no shift fits better, so none is reported, whatever the offset.
    Fixes that no shift tried brings into the run (an hour off) give no check at all."""
    t = np.arange(0.0, 100.0, 0.1)
    xy = np.column_stack([t, np.zeros_like(t)])  # 1 m/s along x
    scan_ns = START_NS + np.round(t * 1e9).astype(np.int64)
    fix_t = t[::2]
    fix_xy = np.column_stack([fix_t, np.zeros_like(fix_t)]) + np.random.default_rng(0).normal(0, 0.02, (len(fix_t), 2))
    check = check_clock(scan_ns, xy, scan_ns[::2] + 2 * 10**9, fix_xy)
    assert not check.disagrees and abs(check.rms_applied_m - check.rms_estimated_m) < 0.01
    assert check_clock(scan_ns, xy, scan_ns[::2] + 3600 * 10**9, fix_xy) is None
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
        warnings[told] = result.warnings
        assert abs(result.gnss_clock.estimated_s - 3.0) < 0.1
    assert len(warnings[0.0]) == 1 and "gnss.time_offset_s: 3.0" in warnings[0.0][0] and warnings[3.0] == []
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
