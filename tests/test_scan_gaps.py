"""Missing scans (a recorder dropping messages): found from the stamps, bridged by the odometry,
kept out of sub-map clouds and weighed by the pose graph; and simulated."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import small_config
from slam_pr.geometry import invert, pose_matrix, rpy_to_matrix
from slam_pr.mapping.odometry import PLAIN_KISS_ICP, Odometry, OdometryParams
from slam_pr.mapping.pose_graph import GraphParams, PoseGraph
from slam_pr.mapping.scan_clock import ScanClock
from slam_pr.mapping.submaps import SubmapBuilder, SubmapParams
from slam_pr.sim.config import RecordingParams
from slam_pr.sim.sequence import START_NS, Simulation


def _pose(x: float, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    return pose_matrix(np.array([x, y, 0.0]), rpy_to_matrix(0.0, 0.0, yaw))


def test_the_clock_finds_gaps_through_stamp_jitter() -> None:
    rng = np.random.default_rng(0)
    steps = np.full(120, 100_000_000) + rng.integers(-3_000_000, 3_000_000, 120)  # 10 Hz, +-3 ms
    steps[40] += 900_000_000  # 9 scans lost: a 1 s step
    steps[90] += 200_000_000  # 2 lost
    clock = ScanClock()
    found = [clock.step(int(t)) for t in np.cumsum(steps)]
    periods = [f.periods for f in found]
    gaps = [i for i, p in enumerate(periods) if p != 1.0]
    assert gaps == [40, 90]
    assert periods[40] == pytest.approx(10.0, abs=0.1) and periods[90] == pytest.approx(3.0, abs=0.1)
    assert found[40].gap_s == pytest.approx(0.9, abs=0.01) and found[39].gap_s == 0.0
    assert clock.gaps == 2 and clock.longest_gap_s == pytest.approx(1.0, abs=0.01)
    assert clock.missing_s == pytest.approx(0.9 + 0.2, abs=0.02)


def test_a_change_of_scan_rate_is_a_new_period_not_a_run_of_gaps() -> None:
    """10 Hz, then 5 Hz (a recorder keeping every other sweep, or a driver reconfigured), with
    a real 1 s gap inside, then 10 Hz again. The first steps at 5 Hz look like gaps until five in
    a row agree; then they are taken back, and only the real gap is counted."""
    steps = [100_000_000] * 60 + [200_000_000] * 60 + [100_000_000] * 60
    steps[90] = 1_200_000_000  # 5 sweeps at 5 Hz lost
    clock = ScanClock()
    found = [clock.step(int(t)) for t in np.cumsum(steps)]
    flagged = [i for i, f in enumerate(found) if f.periods != 1.0]
    assert flagged == [60, 61, 62, 63, 90], flagged  # bridged as 2 periods each until the 5th agreed
    assert found[90].periods == pytest.approx(6.0) and found[90].gap_s == pytest.approx(1.0)
    assert clock.gaps == 1 and clock.rate_changes == 2
    assert clock.missing_s == pytest.approx(1.0) and clock.longest_gap_s == pytest.approx(1.2)
    assert clock.period_s == pytest.approx(0.1)


def test_loop_closure_counts_a_rate_change_and_keeps_its_submaps_whole() -> None:
    """Mapped at 10 Hz then 5 Hz: one rate change, no gap, and only the four steps before the
    change was recognised count as short gaps (as 25 would, until the median turned, without
    it); short gaps stay inside their sub-maps."""
    from slam_pr.mapping.config import MapConfig
    from slam_pr.mapping.loop_closure import LoopClosure

    rng = np.random.default_rng(0)
    lc = LoopClosure(MapConfig())
    stamp, x = 0, 0.0
    for i in range(120):
        step = 100_000_000 if i < 40 else 200_000_000
        stamp += step
        x += 1.3 * step * 1e-9
        lc.add_pose(_pose(x), rng.uniform(-20.0, 20.0, (2000, 3)), stamp)
    result = lc.finish()
    assert result.counts["scan_rate_changes"] == 1 and result.counts["gaps"] == 0
    assert sum(s.gap_before_s + s.gaps_inside_s for s in lc.submaps) == pytest.approx(0.4, abs=0.01)
    assert all(s.gap_before_s == 0.0 for s in lc.submaps[:-1]) and not any(s.settling for s in lc.submaps)


def _odometry_error(sweeps, lost: set[int], bridge: bool, scans: int | None = None) -> float:
    """The worst position error over the first ``scans`` sweeps (all), those in ``lost`` left out."""
    sweeps, truth = sweeps
    # not bridged: plain KISS-ICP, with its own motion model too
    params = OdometryParams() if bridge else OdometryParams(bridge_gaps=False, **PLAIN_KISS_ICP)
    odo, clock, err = Odometry(params), ScanClock(), []
    for i, (stamp, points, times) in enumerate(sweeps[:scans]):
        if i not in lost:
            pose = odo.register(points, times, None, clock.step(stamp).periods).pose
            err.append(np.linalg.norm(pose[:3, 3] - truth[i][:3, 3]))
    return max(err)


@pytest.fixture(scope="module")
def clean_error(orchard_sweeps) -> float:
    """The bridging odometry's worst error with every scan there."""
    return _odometry_error(orchard_sweeps, set(), True)


def test_odometry_bridges_a_one_second_gap_where_plain_kiss_icp_loses_a_metre(orchard_sweeps, clean_error) -> None:
    """1.3 m driven in the gap: KISS-ICP's one-period guess lags by a trunk spacing and ICP
    settles on the wrong trunk; the bridged guess keeps the odometry as good as without a gap.
    Along the row for 4 m after the gap (100 sweeps), against the clean run's worst of all 200."""
    lost = set(range(60, 70))
    bridged = _odometry_error(orchard_sweeps, lost, True, scans=100)
    plain = _odometry_error(orchard_sweeps, lost, False, scans=100)
    assert bridged < max(0.2, 1.5 * clean_error), (bridged, clean_error)
    assert plain > 0.5 > bridged, (plain, bridged)


def test_scattered_single_drops_are_bridged_as_well(orchard_sweeps, clean_error) -> None:
    """A third of the scans lost, most one at a time (a recorder under load): bridged, the
    odometry stays as good as with every scan; plain KISS-ICP lags after each drop."""
    rng = np.random.default_rng(0)
    lost = {int(i) for i in np.flatnonzero(rng.uniform(size=len(orchard_sweeps[0])) < 0.3) if i > 10}
    bridged, plain = _odometry_error(orchard_sweeps, lost, True), _odometry_error(orchard_sweeps, lost, False)
    assert bridged < max(0.2, 1.5 * clean_error), (bridged, clean_error)
    assert plain > 1.5 * bridged, (plain, bridged)


def test_a_gap_starts_a_settling_submap_without_marking_a_jump() -> None:
    """The scans right after a gap make a short sub-map of their own, kept out of loops (the
    odometry settles over them); the next sub-map starts at a settled scan and takes loops."""
    done: list = []
    builder = SubmapBuilder(SubmapParams(distance=3.0), done.append)
    x = 0.0
    for i in range(40):
        gap = 1.0 if i == 15 else 0.0
        x += 0.1 + 1.3 * gap  # the robot drove on while its scans were lost
        builder.add(i, _pose(x), np.column_stack([np.random.default_rng(i).uniform(-10, 10, (300, 3)), np.zeros(300)]), gap)
    builder.flush()
    starts = [s.scans[0] for s in done]
    assert 15 in starts
    after = done[starts.index(15)]
    assert after.gap_before_s == 1.0 and all(s.gap_before_s == 0.0 for s in done if s is not after)
    assert all(s.reliable for s in done) and builder.jumps == []
    assert after.scans == list(range(15, 15 + SubmapParams().gap_settle_scans))
    assert after.settling and not after.loop_ready
    assert [s.loop_ready for s in done if s is not after] == [True] * (len(done) - 1)
    assert after.scans[-1] + 1 in starts


def test_a_scan_dropped_here_and_there_stays_inside_its_submap() -> None:
    """Single dropped scans (0.1 s gaps) are bridged as well as no gap: the sub-maps keep their
    3 m and stay ready for loops, and each keeps the seconds bridged inside it."""
    done: list = []
    builder = SubmapBuilder(SubmapParams(distance=3.0), done.append)
    for i in range(60):
        gap = 0.1 if i % 7 == 3 else 0.0
        builder.add(i, _pose(0.1 * i), np.column_stack([np.random.default_rng(i).uniform(-10, 10, (300, 3)), np.zeros(300)]), gap)
    builder.flush()
    assert [len(s.scans) for s in done] == [30, 30]
    assert [round(s.gaps_inside_s, 2) for s in done] == [0.4, 0.5] and all(s.gap_before_s == 0.0 for s in done)
    assert all(s.loop_ready for s in done)


def test_the_graph_puts_a_bridge_error_into_the_gap_not_into_the_rows() -> None:
    """Ten keyposes 3 m apart; the odometry across a gap before keypose 5 is 1 m short, and a
    loop from 0 to 9 says where 9 truly is. Told of the gap, the graph moves the keyposes after
    it as a block; not told, it spreads the metre over every step."""
    truth = [_pose(3.0 * k) for k in range(10)]
    odom = [_pose(3.0 * k - (1.0 if k >= 5 else 0.0)) for k in range(10)]
    info = np.diag([1 / np.radians(0.5) ** 2] * 3 + [1 / 0.05**2] * 3)

    def solve(gap_s: float) -> np.ndarray:
        g = PoseGraph(GraphParams())
        for k, o in enumerate(odom):
            g.add_keypose(o, gap_s if k == 5 else 0.0)
        g.add_loop(0, 9, invert(truth[0]) @ truth[9], info)
        poses = g.optimize()
        return np.array([np.linalg.norm(p[:3, 3] - t[:3, 3]) for p, t in zip(poses, truth)])

    told, untold = solve(2.0), solve(0.0)
    assert told.max() < 0.1, told
    assert untold.max() > 0.3, untold
    with pytest.raises(ValueError, match="gap_s"):
        PoseGraph(GraphParams()).add_keypose(np.eye(4), -1.0)


def test_recording_gaps_drop_whole_sweeps_with_their_stamps_and_poses() -> None:
    full = Simulation(small_config())
    sim = Simulation(small_config(recording=RecordingParams(gaps=2, gap_length=1.0)))
    period = full.spec.period_ns
    assert set(sim.stamps_ns) < set(full.stamps_ns)
    lost = full.num_scans - sim.num_scans
    assert 10 <= lost <= 20 and sim.lost_scans == lost  # two runs of 10 sweeps, which may overlap
    steps = np.diff(sim.stamps_ns)
    assert steps.max() >= 11 * period and np.sum(steps // period - 1) == lost
    j = int(np.argmax(steps)) + 1  # the first sweep after a gap
    scan = sim.lidar.sweep(sim.trajectory, int(sim.sweep_indices[j]), START_NS)
    assert scan.stamp_ns == sim.stamps_ns[j]
    assert np.allclose(scan.pose, sim.poses[j])


def test_loop_closure_counts_bridges_and_splits_at_each_gap(orchard_sweeps) -> None:
    from slam_pr.mapping.config import MapConfig
    from slam_pr.mapping.loop_closure import LoopClosure

    scans, _ = orchard_sweeps
    lost = set(range(30, 35)) | set(range(60, 70))
    lc = LoopClosure(MapConfig())
    described = []
    describe = lc.describer.describe
    lc.describer.describe = lambda cloud: described.append(len(described)) or describe(cloud)
    kept = [i for i in range(100) if i not in lost]
    for i in kept:
        stamp, points, times = scans[i]
        lc.process_scan(points, times, stamp)
    result = lc.finish()
    assert result.counts["gaps"] == 2 and result.counts["bridged_scans"] == 2
    assert result.counts["longest_gap_ms"] == pytest.approx(1100, abs=5)
    after = {kept.index(35), kept.index(70)}  # the first scans after the gaps, as mapped
    starts = {s.scans[0]: s for s in lc.submaps}
    assert after <= set(starts)
    assert [round(starts[k].gap_before_s, 2) for k in sorted(after)] == [0.5, 1.0]
    assert result.counts["settling_submaps"] == 2
    assert len(described) == len(lc.submaps) - 2  # the two settling sub-maps take no loop


def test_the_cli_reports_the_gaps_of_a_bag_and_maps_it_as_well(tmp_path) -> None:
    """A bag with half a second of sweeps missing: ``slam-pr map`` says so, bridges it, and its
    odometry stays as close to the ground truth as without the gap."""
    from typer.testing import CliRunner

    from slam_pr.cli import app
    from slam_pr.io.tum import read_tum
    from slam_pr.sim.sequence import simulate

    sim = simulate(small_config(max_scans=140, recording=RecordingParams(gaps=1, gap_length=0.5)), tmp_path / "sim")
    assert sim.lost_scans == 5
    res = CliRunner().invoke(app, ["map", str(sim.bag), "--out", str(tmp_path / "map")])
    assert res.exit_code == 0, res.output
    assert "gaps in the scans" in res.output and "1 (longest 0.6 s), 1 bridged" in res.output
    assert "scan rate changes" not in res.output
    stamps, odometry = read_tum(tmp_path / "map" / "odometry.tum")
    truth_stamps, truth = read_tum(sim.out_dir / "ground_truth.tum")
    assert np.array_equal(stamps, truth_stamps)
    err = np.linalg.norm((invert(truth[0]) @ truth)[:, :3, 3] - odometry[:, :3, 3], axis=1)
    assert err.max() < 0.2, err.max()
