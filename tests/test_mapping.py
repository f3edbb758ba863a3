"""The mapping pipeline end to end: loops found and correct, drift removed, the segment constraint
keeps false candidates away from verification, and ``slam-pr map`` writes its outputs.

Most tests feed :class:`LoopClosure` through ``add_pose`` with the simulator's ground-truth
deskewed sweeps and an odometry that drifts by construction (a heading bias and a scale error),
which is fast (no KISS-ICP) and gives a known drift to remove. One test runs the CLI, with KISS-ICP,
on a short bag.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from slam_pr.geometry import invert, rotation_angle_deg, rpy_to_matrix
from slam_pr.mapping.config import MapConfig
from slam_pr.mapping.loop_closure import LoopClosure
from slam_pr.mapping.segment_source import FileSegments
from slam_pr.mapping.verification import TESTS
from slam_pr.sim.sequence import START_NS
from conftest import ate, small_config

STRIDE = 2  # every other sweep: 5 Hz is plenty for sub-maps and halves the simulation


def drifting_odometry(truth: np.ndarray, yaw_per_m: float = np.radians(0.1), scale: float = 1.0) -> np.ndarray:
    """Ground truth with a heading bias (and optionally a scale error) accumulated step by step.

    A uniform scale error is not a test of loop closure: loops are local relative poses, which a
    uniformly scaled map satisfies, and SE(3)-aligned ATE keeps it."""
    out = [truth[0]]
    for a, b in zip(truth[:-1], truth[1:]):
        step = invert(a) @ b
        step[:3, 3] *= scale
        yaw = yaw_per_m * np.linalg.norm(step[:3, 3])
        bias = np.eye(4)
        bias[:3, :3] = rpy_to_matrix(0.0, 0.0, yaw)
        out.append(out[-1] @ step @ bias)
    return np.array(out)


@pytest.fixture(scope="module")
def sweeps(small_sim):
    """(stamps, ground-truth poses in the first scan's frame, deskewed (N, 4) clouds)."""
    indices = range(0, small_sim.num_scans, STRIDE)
    clouds, stamps, poses = [], [], []
    for k in indices:
        s = small_sim.lidar.sweep(small_sim.trajectory, k, START_NS)
        clouds.append(s.deskewed())
        stamps.append(s.stamp_ns)
        poses.append(s.pose)
    poses = np.array(poses)
    return np.array(stamps), invert(poses[0]) @ poses, clouds, poses[0]


def run(sweeps, small_sim, config: MapConfig, with_segments: bool = True) -> tuple[LoopClosure, np.ndarray]:
    stamps, truth, clouds, first = sweeps
    odometry = drifting_odometry(truth)
    segments = FileSegments(small_sim.world.segments, first) if with_segments else None
    lc = LoopClosure(config, segments)
    for stamp, pose, cloud in zip(stamps, odometry, clouds):
        lc.add_pose(pose, cloud, int(stamp))
    return lc, odometry


def loop_errors(lc: LoopClosure, truth: np.ndarray, accepted: bool = True) -> np.ndarray:
    """(L, 2) translation (m) and rotation (deg) error of each (accepted) loop against truth."""
    errors = []
    for loop in lc.loops:
        if loop.accepted != accepted:
            continue
        t = invert(truth[loop.match_scan]) @ truth[loop.query_scan]
        d = invert(t) @ loop.T_match_query
        errors.append([np.linalg.norm(d[:3, 3]), rotation_angle_deg(d[:3, :3])])
    return np.array(errors).reshape(-1, 2)


@pytest.fixture(scope="module")
def mapped(sweeps, small_sim):
    lc, odometry = run(sweeps, small_sim, MapConfig())
    return lc, odometry, lc.finish()


def test_loops_are_found_and_every_accepted_loop_is_correct(mapped, sweeps) -> None:
    lc, _, result = mapped
    truth = sweeps[1]
    errors = loop_errors(lc, truth)
    assert len(errors) >= 5, f"only {len(errors)} loops accepted of {len(lc.loops)} verified"
    assert errors[:, 0].max() < 0.5 and errors[:, 1].max() < 2.0, errors.max(axis=0)
    # Loops join different passes of the same row, run both ways.
    assert all(loop.query_segment == loop.match_segment for loop in lc.loops)


def test_loop_closure_removes_most_of_the_drift(mapped, sweeps) -> None:
    _, odometry, result = mapped
    truth = sweeps[1]
    before, after = ate(odometry, truth), ate(result.poses, truth)
    assert before > 0.25, before  # the injected drift is there
    # The loops measure the heading drift (0.1 deg/m) and the final pass lets the odometry turn
    # by it: with the configured rotation sigma the map kept about half of the drift.
    assert result.odometry_rot_sigma["measured_from_loops"] >= 5
    assert result.odometry_rot_sigma["deg_per_sqrt_m"] > 2 * result.odometry_rot_sigma["configured"]
    assert after < 0.2 * before, (before, after)
    assert result.poses.shape == odometry.shape and np.isfinite(result.poses).all()


def test_loops_across_an_odometry_jump_put_the_trajectory_back(sweeps, small_sim) -> None:
    """KISS-ICP losing track jumps: here 0.8 m and 12 degrees in one scan, every pose after it
    carried along (1.2 m ATE). The jump is reported; the odometry factor across it is loosened and
    loops across it may correct the guess by the jump, so the revisits pull the rest back."""
    stamps, truth, clouds, first = sweeps
    at = len(truth) // 2
    jump = np.eye(4)
    jump[:3, :3] = rpy_to_matrix(0.0, 0.0, np.radians(12.0))
    jump[0, 3] = 0.8
    odometry = truth.copy()
    odometry[at:] = truth[at - 1] @ jump @ invert(truth[at - 1]) @ truth[at:]
    lc = LoopClosure(MapConfig(), FileSegments(small_sim.world.segments, first))
    for stamp, pose, cloud in zip(stamps, odometry, clouds):
        lc.add_pose(pose, cloud, int(stamp))
    result = lc.finish()
    reported = {j["scan"]: j for j in lc.odometry_jumps()}
    assert at in reported and reported[at]["translation_m"] == pytest.approx(0.8, abs=0.05)
    assert reported[at]["stamp_ns"] == stamps[at] and result.counts["odometry_jumps"] == len(reported)
    # The sub-map before the jump's holds no jump itself but is withdrawn from loops too (it may
    # hold a lag the jump caught up with), after it was described and indexed. No sub-map out
    # of loops takes part in any verification.
    withdrawn = lc.submaps[lc.scan_submap[at] - 1]
    assert not set(withdrawn.scans) & set(reported) and not withdrawn.loop_ready
    out = {s.index for s in lc.submaps if not s.loop_ready}
    assert all(loop.query not in out and loop.match not in out for loop in lc.loops)
    assert result.counts["unreliable_submaps"] == sum(not s.reliable for s in lc.submaps)
    errors = loop_errors(lc, truth)
    assert len(errors) >= 5 and errors[:, 0].max() < 0.5 and errors[:, 1].max() < 2.0
    spanning = [loop for loop in lc.loops if loop.accepted
                and min(loop.query_scan, loop.match_scan) < at <= max(loop.query_scan, loop.match_scan)]
    assert spanning, "no accepted loop joins the two sides of the jump"
    before, after = ate(odometry, truth), ate(result.poses, truth)
    assert before > 1.0 and after < 0.1 * before, (before, after)


def test_the_segment_constraint_keeps_false_candidates_from_verification(sweeps, small_sim) -> None:
    """A false candidate is a place more than 5 m away. With candidates from any segment, more
    of them reach verification than with the constraint on. The constraint acts on the ranked
    candidates whatever ranked them; Scan Context ranks them in 1 ms a sub-map instead of 0.4 s
    (measured 2026-12-24 with world seeds 0 and 1: 2 against 5 and 6 false candidates; the
    default model: 2 against 3 and 4)."""
    truth = sweeps[1]

    def false_candidates(same_segment: bool) -> int:
        cfg = MapConfig()
        cfg.descriptor.model = "scancontext"
        cfg.candidates.same_segment = same_segment
        cfg.candidates.top_k = 3
        lc, _ = run(sweeps, small_sim, cfg)
        lc.finish()
        far = [np.linalg.norm(truth[loop.match_scan][:3, 3] - truth[loop.query_scan][:3, 3]) > 5.0 for loop in lc.loops]
        return sum(far)

    assert false_candidates(True) < false_candidates(False)


def test_an_odometry_drifting_past_the_turn_test_is_warned_of_and_mapped_once_it_is_raised(sweeps, small_sim) -> None:
    """A heading drift of 0.3 deg/m (ATE about 0.9 m) turns every revisit's guess further than
    the turn test allows (3 deg + 0.02 deg/m): all loops are rejected, and the result warns that
    they were rejected for their turn alone and names the setting. With
    ``verification.rotation_drift`` raised to that drift the loops are accepted, they measure the
    drift, and the map keeps under a tenth of the odometry's error."""
    stamps, truth, clouds, first = sweeps
    odometry = drifting_odometry(truth, np.radians(0.3))
    results = {}
    for allowed in (0.02, 0.3):
        cfg = MapConfig()
        cfg.verification.rotation_drift = allowed
        lc = LoopClosure(cfg, FileSegments(small_sim.world.segments, first))
        for stamp, pose, cloud in zip(stamps, odometry, clouds):
            lc.add_pose(pose, cloud, int(stamp))
        results[allowed] = lc.finish()
    tight, raised = results[0.02], results[0.3]
    assert tight.counts["accepted"] == 0 and tight.rejected_by["turn"] >= 5
    assert len(tight.warnings) == 1 and "verification.rotation_drift" in tight.warnings[0]
    assert raised.counts["accepted"] >= 5 and raised.warnings == []
    assert raised.odometry_rot_sigma["deg_per_sqrt_m"] > 5 * raised.odometry_rot_sigma["configured"]
    before, after = ate(odometry, truth), ate(raised.poses, truth)
    assert before > 0.5 and after < 0.1 * before, (before, after)


def test_rejected_loops_are_counted_by_the_tests_they_failed(sweeps, small_sim) -> None:
    """With an overlap no real loop reaches, every verified loop is rejected: each is counted
    under "overlap", and under every other test its reason names."""
    cfg = MapConfig()
    cfg.descriptor.model = "scancontext"
    cfg.verification.min_overlap = 0.99
    lc, _ = run(sweeps, small_sim, cfg)
    result = lc.finish()
    reasons = [loop.reason for loop in lc.loops]
    assert reasons and not any(loop.accepted for loop in lc.loops) and result.counts["rejected"] == len(reasons)
    assert list(result.rejected_by) == list(TESTS) and result.rejected_by["overlap"] == len(reasons)
    for test, message in (("rmse", "rmse "), ("turn", "turn "), ("correction", "correction "), ("ambiguous", "ambiguous")):
        assert result.rejected_by[test] == sum(message in reason for reason in reasons), test


def test_a_false_loop_that_passes_verification_is_counted_as_the_graphs_outlier(sweeps, small_sim, monkeypatch) -> None:
    """Verification is made to pass one loop registered 12 m off across the rows. The Cauchy
    kernel of the final optimisation gives it a weight under OUTLIER_WEIGHT, the true loops keep
    theirs, and the counts say one accepted loop was treated as an outlier. (On this odometry,
    drifting 0.1°/m, a loop planted 3 m off keeps a weight of 0.43, 6 m off 0.14: see
    docs/mapping.md, stage 6.)"""
    import slam_pr.mapping.loop_closure as lc_module
    from slam_pr.mapping.pose_graph import OUTLIER_WEIGHT

    real, planted = lc_module.verify, []

    def verify_one_wrong(target, source, init, params, **kw):
        v = real(target, source, init, params, **kw)
        if v.accepted and not planted and kw["path_distance"] > 60.0:
            planted.append(True)
            v.T_target_source = v.T_target_source @ np.array([[1, 0, 0, 0], [0, 1, 0, 12.0], [0, 0, 1, 0], [0, 0, 0, 1]])
        return v

    monkeypatch.setattr(lc_module, "verify", verify_one_wrong)
    lc, _ = run(sweeps, small_sim, MapConfig())
    result = lc.finish()
    weights = sorted(loop.weight for loop in lc.loops if loop.accepted)
    assert planted and result.counts["outlier_loops"] == 1
    assert weights[0] < OUTLIER_WEIGHT < weights[1], weights


def test_stage_timings_count_each_second_once(sweeps, small_sim) -> None:
    """The scan that finishes a sub-map describes, queries and verifies it inside the sub-map
    stage. Each second counts in one stage only, so the stages add up to no more than the run."""
    import time

    from slam_pr.mapping.descriptors import Describer, DescriptorParams

    class SlowDescriber(Describer):
        def describe(self, cloud):
            time.sleep(0.05)
            return super().describe(cloud)

    stamps, truth, clouds, first = sweeps
    half = len(stamps) // 2
    lc = LoopClosure(MapConfig(), FileSegments(small_sim.world.segments, first),
                     describer=SlowDescriber(DescriptorParams(model="scancontext")))
    t0 = time.perf_counter()
    for stamp, pose, cloud in zip(stamps[:half], truth[:half], clouds[:half]):
        lc.add_pose(pose, cloud, int(stamp))
    result = lc.finish()
    wall = time.perf_counter() - t0
    assert len(lc.submaps) >= 5 and result.timings["descriptors"] >= 0.05 * (len(lc.submaps) - 1)
    assert sum(result.timings.values()) <= wall


def test_segments_derived_from_the_trajectory_also_close_loops(sweeps, small_sim) -> None:
    lc, odometry = run(sweeps, small_sim, MapConfig(), with_segments=False)
    result = lc.finish()
    errors = loop_errors(lc, sweeps[1])
    assert len(errors) >= 3 and errors[:, 0].max() < 0.5
    assert ate(result.poses, sweeps[1]) < ate(odometry, sweeps[1])


def test_the_cli_maps_a_bag_and_writes_every_output(small_bag, tmp_path) -> None:
    from typer.testing import CliRunner

    from slam_pr.cli import app
    from slam_pr.io.tum import read_tum

    out = tmp_path / "map"
    res = CliRunner().invoke(app, ["map", str(small_bag.bag), "--out", str(out), "--quiet",
                                   "--segments", str(small_bag.out_dir / "segments.json")])
    assert res.exit_code == 0, res.output
    for name in ("odometry.tum", "trajectory.tum", "loops.csv", "graph.g2o", "map.ply", "map.png", "config.yaml",
                 "run.json"):
        assert (out / name).is_file(), name
    stamps, _ = read_tum(out / "trajectory.tum")
    truth_stamps, _ = read_tum(small_bag.out_dir / "ground_truth.tum")
    assert np.array_equal(stamps, truth_stamps)  # one pose per scan, at header.stamp, to the ns
    with open(out / "loops.csv") as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames[:4] == ["query", "match", "query_scan", "match_scan"]
        rows = list(reader)
    rejected = [row for row in rows if row["accepted"] == "0"]
    assert all(row["failed"] == "" for row in rows if row["accepted"] == "1")
    assert (out / "map.ply").read_bytes().startswith(b"ply\nformat binary_little_endian")
    assert (out / "map.png").read_bytes().startswith(b"\x89PNG")
    run = json.loads((out / "run.json").read_text())
    assert run["odometry_jumps"] == [] and run["counts"]["odometry_jumps"] == 0
    assert "odometry jumps" not in res.output
    assert run["counts"]["scans_without_times"] == 0 and run["warnings"] == []
    assert run["smoothing"]["half_width_s"] == 0.3  # "auto" with KISS-ICP
    # driving straight from rest, no sweep turns away from its predicted motion (in turns some do:
    # test_odometry_submaps), so none is deskewed again
    assert run["counts"]["redeskewed_scans"] == 0
    # rejected loops are counted, and tallied by the tests they failed (each test in run.json)
    assert run["counts"]["rejected"] == len(rejected) and list(run["rejected_by"]) == list(TESTS)
    assert ("loops rejected" in res.output) == bool(rejected)
    # loops.csv names each rejected loop's failed tests, and they add up to run.json's tally
    failed = [test for row in rejected for test in row["failed"].split("+")]
    assert all(failed) and {t: failed.count(t) for t in TESTS} == run["rejected_by"]


def test_a_bag_without_per_point_times_is_mapped_with_a_warning_that_it_was_not_deskewed(small_sim, tmp_path) -> None:
    """Clouds without a time field (a driver that drops it, a filter that strips it) cannot be
    deskewed; ``slam-pr info`` says so, the map is still made, and run.json and the console say
    which scans went undeskewed."""
    from numpy.lib import recfunctions

    from slam_pr.io.bag import bag_info
    from slam_pr.io.bag_writer import BagWriter
    from slam_pr.mapping.map_bag import map_bag

    bag = tmp_path / "untimed.bag"
    with BagWriter(bag, "ros1") as writer:
        for scan, _ in zip(small_sim.sweeps(), range(12)):
            writer.write_pointcloud("/points", recfunctions.drop_fields(scan.records, "time", usemask=False),
                                    scan.stamp_ns, "velodyne")
    assert "point fields: x y z intensity ring (no per-point time (t, time, timestamp, offset_time): the scans " \
        "cannot be deskewed)" in bag_info(bag).format()
    cfg = MapConfig()
    cfg.descriptor.model = "scancontext"
    run = map_bag(bag, tmp_path / "map", config=cfg).run
    assert run["counts"]["scans"] == run["counts"]["scans_without_times"] == 12
    assert len(run["warnings"]) == 1 and "untimed.bag: topic /points: 12 of 12 scans have no per-point time" in \
        run["warnings"][0] and "without deskewing" in run["warnings"][0]
    cfg.odometry.deskew = False  # asked for: nothing to warn of
    assert map_bag(bag, tmp_path / "map", config=cfg).run["warnings"] == []


def test_the_cli_reports_where_the_odometry_jumped(small_bag, tmp_path) -> None:
    """With a jump threshold below KISS-ICP's scan-to-scan noise every departure counts: the
    summary says so, and run.json lists each jump with its scan's stamp."""
    from typer.testing import CliRunner

    from slam_pr.cli import app
    from slam_pr.io.tum import read_tum

    config = tmp_path / "strict.yaml"
    config.write_text("submaps:\n  max_jump: 0.001\n  max_jump_deg: 0.001\n")
    out = tmp_path / "map"
    res = CliRunner().invoke(app, ["map", str(small_bag.bag), "--out", str(out), "--quiet", "--config", str(config)])
    assert res.exit_code == 0, res.output
    jumps = json.loads((out / "run.json").read_text())["odometry_jumps"]
    stamps, _ = read_tum(out / "odometry.tum")
    assert len(jumps) >= 5 and all(stamps[j["scan"]] == j["stamp_ns"] for j in jumps)
    assert all(j["translation_m"] > 0.001 or j["rotation_deg"] > 0.001 for j in jumps)
    assert "odometry jumps" in res.output and "suspect" in res.output


def test_an_interrupted_map_leaves_no_output_under_its_final_names(small_bag, tmp_path) -> None:
    from slam_pr.mapping.map_bag import map_bag

    out = tmp_path / "map"
    out.mkdir()
    (out / "trajectory.tum").write_text("an earlier run's result\n")
    (out / "run.json").write_text('{"counts": {}, "timings_s": {}}\n')

    def interrupt(done: int, total: int, info: str = "") -> None:
        if done == 10:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        map_bag(small_bag.bag, out, progress=interrupt)
    assert sorted(p.name for p in out.iterdir()) == ["run.json", "trajectory.tum"]
    assert (out / "trajectory.tum").read_text() == "an earlier run's result\n"


def test_a_new_run_replaces_the_earlier_runs_outputs_as_one_set(mapped, tmp_path, monkeypatch) -> None:
    """The folder holds one run's files: a write that fails half-way (a full disk) leaves the
    earlier run's as they were, and a run that has no segments.json removes the earlier one's."""
    import os

    import slam_pr.mapping.outputs as outputs

    lc, _, result = mapped
    out = tmp_path / "map"
    outputs.write_outputs(out, lc, result, {"run": 1})
    assert (out / "segments.json").exists()
    (out / "report.md").write_text("the earlier run's evaluation\n")
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    real_replace = os.replace

    failed = []

    def disk_full_at_map_ply(src, dst):
        if Path(dst) == out / "map.ply" and not failed:
            failed.append(src)
            raise OSError(28, "No space left on device")
        real_replace(src, dst)

    monkeypatch.setattr(outputs.os, "replace", disk_full_at_map_ply)
    with pytest.raises(OSError, match="No space left"):
        outputs.write_outputs(out, lc, result, {"run": 2})
    monkeypatch.setattr(outputs.os, "replace", real_replace)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # no staging folder left either

    (out / "map.ply").unlink()
    (out / "map.ply").mkdir()  # a folder where a file goes: refused before anything moves
    with pytest.raises(IsADirectoryError, match="map.ply"):
        outputs.write_outputs(out, lc, result, {"run": 2})
    (out / "map.ply").rmdir()

    monkeypatch.setattr(lc.segments, "polygons", lambda: None)  # this run has no polygons
    outputs.write_outputs(out, lc, result, {"run": 3})
    assert not (out / "segments.json").exists() and not (out / "report.md").exists()
    assert json.loads((out / "run.json").read_text())["run"] == 3


@pytest.mark.parametrize(
    "args, message",
    [
        (["--topic", "/nope"], "/nope"),
        (["--config", "missing.yaml"], "missing.yaml"),
        (["--config", "binary.yaml"], "binary.yaml: not a UTF-8 text file"),
        (["--segments", "binary.json"], "binary.json: not a UTF-8 text file"),
        (["--descriptor", "no_such_model"], "no_such_model"),
        (["--config", "device.yaml"], "descriptor: device 'gpu0'"),
        (["--config", "near.yaml"], "no scan has the 100 points within range"),
    ],
)
def test_bad_map_input_is_one_clear_error_line(small_bag, tmp_path, slam_pr_cli, args, message) -> None:
    (tmp_path / "binary.yaml").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    (tmp_path / "binary.json").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    (tmp_path / "device.yaml").write_text("descriptor:\n  device: gpu0\n")
    (tmp_path / "near.yaml").write_text("odometry:\n  min_range: 1.0\n  max_range: 1.01\n")  # no point in range
    out = tmp_path / "map"
    res = slam_pr_cli("map", small_bag.bag, "--out", out, "-q", *args, cwd=tmp_path)
    assert res.returncode == 1, res.stderr
    assert message in res.stderr and "Traceback" not in res.stderr
    assert not out.exists() or not any(out.iterdir())


def test_a_new_run_replaces_the_outputs_whole_and_drops_the_old_evaluation(small_bag, tmp_path, monkeypatch) -> None:
    """Writing fails (a full disk) on the last file: the folder keeps the earlier run, whole.
    A run that succeeds removes the earlier run's evaluation, which describes the old trajectory."""
    import slam_pr.mapping.outputs as outputs
    from slam_pr.mapping.map_bag import map_bag

    out = tmp_path / "map"
    out.mkdir()
    earlier = {"trajectory.tum": "an earlier run\n", "run.json": '{"counts": {}, "timings_s": {}}\n',
               "evaluation.json": "{}\n", "notes.txt": "mine\n"}
    for name, text in earlier.items():
        (out / name).write_text(text)
    write_text = outputs.atomic_write_text

    def disk_full_at_run_json(path, text):
        if Path(path).name == "run.json":
            raise OSError(28, "No space left on device", str(path))
        write_text(path, text)

    monkeypatch.setattr(outputs, "atomic_write_text", disk_full_at_run_json)
    with pytest.raises(OSError):
        map_bag(small_bag.bag, out)
    assert {p.name: p.read_text() for p in out.iterdir()} == earlier  # nothing new, nothing staged left
    monkeypatch.setattr(outputs, "atomic_write_text", write_text)
    map_bag(small_bag.bag, out)
    names = {p.name for p in out.iterdir()}
    assert "evaluation.json" not in names and (out / "notes.txt").read_text() == "mine\n"
    assert (out / "trajectory.tum").read_text() != "an earlier run\n" and not any(n.startswith(".") for n in names)


def test_map_refuses_to_replace_files_that_no_earlier_run_wrote(small_bag, tmp_path) -> None:
    """A folder with a user's own odometry.tum (and no run.json of an earlier run) is not a map
    folder: map stops before reading the bag, unless told to overwrite."""
    from slam_pr.errors import ConfigError
    from slam_pr.mapping.map_bag import _check_out_dir, map_bag

    out = tmp_path / "mine"
    out.mkdir()
    (out / "odometry.tum").write_text("my own odometry\n")
    with pytest.raises(ConfigError, match="holds odometry.tum, but no run.json of an earlier slam-pr map run; "
                                          "pass --overwrite"):
        map_bag(small_bag.bag, out)
    assert [p.name for p in out.iterdir()] == ["odometry.tum"]
    _check_out_dir(out, (), overwrite=True)
    (out / "notes").mkdir()
    (out / "run.json").write_text('{"counts": {}, "timings_s": {}}')  # an earlier run's folder
    _check_out_dir(out, ())


def test_map_refuses_an_output_folder_inside_a_ros2_bag(tmp_path) -> None:
    from slam_pr.errors import ConfigError
    from slam_pr.mapping.map_bag import map_bag
    from slam_pr.sim.sequence import simulate

    bag = simulate(small_config(max_scans=3, format="ros2"), tmp_path / "sim").bag
    for out in (bag, bag / "map"):
        with pytest.raises(ConfigError, match="inside the bag folder"):
            map_bag(bag, out)
    with pytest.raises(ConfigError, match="metadata.yaml: exists and is not a folder"):
        map_bag(bag, bag / "metadata.yaml")
    assert sorted(p.name for p in bag.iterdir()) == sorted(["metadata.yaml", *(p.name for p in bag.glob("*.db3"))])


def test_gnss_factors_asked_for_without_a_usable_fix_is_an_error(small_bag, tmp_path, monkeypatch) -> None:
    import slam_pr.io.gnss as gnss
    from slam_pr.errors import InputError
    from slam_pr.mapping.map_bag import map_bag

    monkeypatch.setattr(gnss, "navsatfix_covariance_enu", lambda cov, kind: None)  # every covariance unknown
    config = MapConfig.model_validate({"graph": {"gnss": True}})
    with pytest.raises(InputError, match="topic /gnss.*graph.gnss is on, but none of its"):
        map_bag(small_bag.bag, tmp_path / "map", config)
    assert not (tmp_path / "map").exists()


def test_a_non_finite_descriptor_is_an_error_naming_the_model() -> None:
    from slam_pr.errors import ConfigError
    from slam_pr.mapping.descriptors import DescriptorParams, Describer

    describer = Describer(DescriptorParams(model="scancontext"))
    describer.model.describe = lambda cloud: np.full(8, np.nan, np.float32)
    with pytest.raises(ConfigError, match="scancontext.*non-finite descriptor for a cloud of 200 points"):
        describer.describe(np.random.default_rng(0).normal(size=(200, 4)))


def gnss_only_loop_closure() -> LoopClosure:
    """GNSS factors on, and no loop candidates: whatever the map gains, GNSS gave it."""
    cfg = MapConfig()
    cfg.graph.gnss = True
    cfg.candidates.top_k = 1
    cfg.candidates.max_distance = 1e-12
    return LoopClosure(cfg)


def test_gnss_factors_remove_drift_without_any_loop(sweeps, small_sim) -> None:
    stamps, truth, clouds, _ = sweeps
    lc = gnss_only_loop_closure()  # GNSS alone must do it
    fixes = small_sim.fixes
    odometry = drifting_odometry(truth)
    for stamp, enu, cov in zip(fixes.stamps_ns + START_NS, fixes.enu, fixes.covariance):
        lc.add_gnss(int(stamp), enu, cov)
    for stamp, pose, cloud in zip(stamps, odometry, clouds):
        lc.add_pose(pose, cloud, int(stamp))
    result = lc.finish()
    assert result.counts["accepted"] == 0 and result.counts["gnss_factors"] >= 10
    assert ate(result.poses, truth) < 0.5 * ate(odometry, truth)


@pytest.mark.parametrize("arrival", ["all_first", "streamed"])
def test_each_keypose_takes_only_its_nearest_fix_however_fast_the_receiver(sweeps, arrival) -> None:
    """A 20 Hz receiver puts up to four fixes within ``gnss.max_fix_gap_s`` (0.1 s) of a keypose.
    The keypose takes the nearest one, as one factor: here that one is exact and the others
    (0.1 and 0.05 s before it, 0.05 s after) each 3 m off in a random direction, so taking the
    first, or all of them, would pull the map about by metres. So whether the fixes all come
    first or each as its time comes, between the scans (as from a bag)."""
    stamps, truth, clouds, first = sweeps
    lc = gnss_only_loop_closure()
    odometry = drifting_odometry(truth)
    world = (first @ truth)[:, :3, 3]  # the world frame is ENU; the antenna at the LiDAR's origin
    rng = np.random.default_rng(5)
    cov = np.diag([1e-4, 1e-4, 1e-4])
    fixes = []
    for stamp, xyz in zip(stamps, world):
        for dt_ms in (-100, -50, 0, 50):
            turn = rng.uniform(0.0, 2.0 * np.pi)
            off = np.zeros(3) if dt_ms == 0 else 3.0 * np.array([np.cos(turn), np.sin(turn), 0.0])
            fixes.append((int(stamp) + dt_ms * 1_000_000, xyz + off))

    def give_fixes(until_ns: float) -> None:  # in time order, as a bag holds them
        while fixes and fixes[0][0] <= until_ns:
            lc.add_gnss(*fixes.pop(0), cov)

    if arrival == "all_first":
        give_fixes(np.inf)
    for stamp, pose, cloud in zip(stamps, odometry, clouds):
        give_fixes(stamp)
        lc.add_pose(pose, cloud, int(stamp))
    give_fixes(np.inf)
    result = lc.finish()
    assert result.counts["gnss_factors"] == result.counts["submaps"]  # one each: every keypose has its fix
    assert ate(result.poses, truth) < 0.1 * ate(odometry, truth), (ate(result.poses, truth), ate(odometry, truth))


def test_a_fix_taken_before_its_keypose_constrains_where_the_robot_was_then(sweeps, small_sim) -> None:
    """Every fix here is exact, but stamped 0.1 s (the most ``gnss.max_fix_gap_s`` allows) before
    the keypose it is given to: 13 cm behind a robot at 1.3 m/s, in whichever direction the row
    is driven. Taken as the keypose's own position, the fixes pulled the demo orchard's map 6.5 cm
    back along each row on average (ATE 0.022 -> 0.067 m); carried along the odometry to the
    fix's stamp, they agree with it."""
    stamps, truth, clouds, _ = sweeps
    lc = gnss_only_loop_closure()
    lag_ns = 100_000_000
    fix_times = (stamps - lag_ns - START_NS) * 1e-9
    enu = small_sim.trajectory.poses(fix_times)[:, :3, 3]  # the world frame is ENU; antenna at the LiDAR
    speed = np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1) / np.diff(stamps * 1e-9)
    assert np.median(speed) * lag_ns * 1e-9 > 0.1  # the fix is over 10 cm behind the keypose
    for stamp, fix, pose, cloud in zip(stamps, enu, truth, clouds):
        lc.add_gnss(int(stamp) - lag_ns, fix, np.diag([1e-4, 1e-4, 1e-4]))
        lc.add_pose(pose, cloud, int(stamp))
    result = lc.finish()
    assert result.counts["gnss_factors"] == result.counts["submaps"]
    assert ate(result.poses, truth) < 0.01, ate(result.poses, truth)


def test_map_bag_reads_gnss_fixes_when_the_graph_uses_them(small_bag, tmp_path) -> None:
    from slam_pr.mapping.map_bag import map_bag

    cfg = MapConfig()
    cfg.graph.gnss = True
    run = map_bag(small_bag.bag, tmp_path / "map", cfg)
    assert run.run["counts"]["gnss_factors"] >= 1
    assert run.result.poses.shape[0] == run.run["counts"]["scans"]


def test_the_global_map_keeps_one_point_per_voxel_of_all_submaps() -> None:
    """Overlapping sub-maps (every pass sees the same rows) fold into one point per 0.25 m voxel,
    whatever the order they are folded in."""
    from types import SimpleNamespace

    from slam_pr.mapping.outputs import global_map

    rng = np.random.default_rng(1)
    walls = lambda n: np.column_stack(  # noqa: E731 - two row walls, 30 m long
        [rng.uniform(0, 30, n), rng.choice([-2.0, 2.0], n) + rng.normal(0, 0.01, n), rng.uniform(0, 3, n)]
    )
    subs = [SimpleNamespace(cloud=walls(20000).astype(np.float32)) for _ in range(120)]
    shifted = np.array([np.eye(4)] * 120)
    shifted[:, 0, 3] = 0.5 * np.arange(120)  # each sub-map half a metre further along
    world = np.concatenate([s.cloud.astype(np.float64) + [0.5 * k, 0, 0] for k, s in enumerate(subs)])
    voxels = np.unique(np.floor(world / 0.25).astype(np.int64), axis=0)
    out = global_map(SimpleNamespace(submaps=subs), shifted, 0.25)
    assert len(np.unique(np.floor(out / 0.25).astype(np.int64), axis=0)) == len(out)  # one point per voxel
    assert abs(len(out) - len(voxels)) <= 0.01 * len(voxels)  # every occupied voxel kept


def test_describer_uses_its_threads_without_changing_the_callers():
    """descriptor.threads holds during a description only: torch's thread count is process-wide."""
    import torch

    from slam_pr.mapping.descriptors import Describer, DescriptorParams

    seen = []

    class Probe:
        def describe(self, cloud):
            seen.append(torch.get_num_threads())
            return np.zeros(4, np.float32)

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        d = Describer(DescriptorParams(model="scancontext", threads=1))
        d.model = Probe()
        d.describe(np.zeros((100, 4), np.float32))
        assert seen == [1]
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_the_plugin_api_refuses_input_it_would_get_wrong() -> None:
    """Mistakes a ROS node makes, each an error at the call that makes it rather than a wrong
    trajectory later: a stamp in float seconds, absolute per-point times, a misaligned intensity
    array, raw scans mixed with poses from another odometry, a setting assigned out of range."""
    from pydantic import ValidationError

    rng = np.random.default_rng(0)
    points = rng.uniform(-20, 20, (3000, 3))
    stamp = 1_750_000_000 * 10**9
    lc = LoopClosure(MapConfig.model_validate({"descriptor": {"model": "scancontext"}}))
    with pytest.raises(TypeError, match="integer number of nanoseconds.*float 1750000000.5"):
        lc.process_scan(points, None, 1_750_000_000.5)  # header.stamp.to_sec()
    with pytest.raises(ValueError, match="relative to stamp_ns.*absolute times"):
        lc.process_scan(points, np.full(len(points), 1_750_000_000.05), stamp)
    with pytest.raises(ValueError, match="3000 points but intensity of shape"):
        lc.process_scan(points, None, stamp, np.zeros(len(points) - 1))
    lc.process_scan(points, np.linspace(-0.1, 0.0, len(points)), stamp)
    with pytest.raises(ValueError, match="fed with process_scan.*add_pose\\(\\) cannot be mixed"):
        lc.add_pose(np.eye(4), points, stamp + 10**8)
    assert lc.finish().poses.shape == (1, 4, 4)
    with pytest.raises(RuntimeError, match="finish"):
        lc.add_gnss(stamp, np.zeros(3), np.eye(3))

    nothing = LoopClosure(MapConfig.model_validate({"descriptor": {"model": "scancontext"}})).finish()
    assert nothing.poses.shape == (0, 4, 4) and nothing.counts["scans"] == 0  # shut down before the first scan

    cfg = MapConfig()
    with pytest.raises(ValidationError, match="voxel_size"):
        cfg.odometry.voxel_size = -1.0
    cfg.odometry.max_range = 10.0
    with pytest.raises(ValidationError, match="min_range .* must be below max_range"):
        cfg.odometry.min_range = 15.0


def test_a_folder_of_scan_files_maps_like_a_bag(tmp_path, slam_pr_cli) -> None:
    """A HORTO point_cloud/ folder (or any folder of .bin/.ply/.pcd with timestamps.txt): one
    pose per file at the folder's stamps, and a bad file named, or skipped with --skip-bad."""
    import shutil

    from slam_pr.io.tum import read_tum
    from slam_pr.sim.sequence import simulate

    sim = simulate(small_config(max_scans=40), tmp_path / "sim", horto=True)
    folder = tmp_path / "scans"
    shutil.copytree(sim.out_dir / "horto" / "point_cloud", folder)
    shutil.copy(sim.out_dir / "horto" / "point_cloud_timestamp.txt", folder / "timestamps.txt")
    stamps, _ = read_tum(sim.out_dir / "ground_truth.tum")

    def run(*args):
        return slam_pr_cli("map", folder, "-q", *args)

    res = run("--out", tmp_path / "map", "--descriptor", "scancontext")
    assert res.returncode == 0, res.stderr
    got, poses = read_tum(tmp_path / "map" / "trajectory.tum")
    np.testing.assert_array_equal(got, stamps)
    assert json.loads((tmp_path / "map" / "run.json").read_text())["warnings"] == []  # untimed by nature: no warning
    assert np.isfinite(poses).all()
    (folder / "0000007.bin").write_bytes(b"\0" * 20)  # truncated
    res = run("--out", tmp_path / "bad", "--descriptor", "scancontext")
    assert res.returncode == 1 and "0000007.bin: 20 bytes is not a whole number" in res.stderr
    assert "Traceback" not in res.stderr
    res = run("--out", tmp_path / "skipped", "--descriptor", "scancontext", "--skip-bad")
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "skipped" / "run.json").read_text())["counts"]["skipped_messages"] == 1


def test_a_query_prepares_its_cloud_once_for_all_its_candidates(sweeps, small_sim, monkeypatch) -> None:
    """Preparing a cloud (downsampling, kd-trees, covariances) is about half of a verification,
    and a query verifies each of its candidates until one is accepted: its own cloud is prepared
    once for all of them. (A heading drift past the turn test rejects every loop, so each query
    verifies all its candidates.)"""
    import slam_pr.mapping.loop_closure as lc_module
    from slam_pr.mapping.verification import prepare

    made = []
    monkeypatch.setattr(lc_module, "prepare", lambda cloud, params, name: made.append(name) or prepare(cloud, params, name))
    stamps, truth, clouds, first = sweeps
    cfg = MapConfig()
    cfg.descriptor.model = "scancontext"
    lc = LoopClosure(cfg, FileSegments(small_sim.world.segments, first))
    for stamp, pose, cloud in zip(stamps, drifting_odometry(truth, np.radians(0.3)), clouds):
        lc.add_pose(pose, cloud, int(stamp))
    lc.finish()
    queries = {loop.query for loop in lc.loops}
    assert len(lc.loops) >= 2 * len(queries) > 0  # several candidates a query
    assert sorted(made) == sorted(f"sub-map {q}" for q in queries)  # one preparation a query


def test_one_verification_thread_makes_a_run_reproducible_to_the_bit(sweeps, small_sim) -> None:
    """SLAM ground truth must be remade exactly from the same bag and config. Verification's
    parallel sums (small_gicp on two threads) move a loop by a fraction of a millimetre from run to
    run, which can flip a candidate at a threshold; on one thread, and with poses given (no
    KISS-ICP, whose own parallel sums differ by 1e-14 m), two runs agree to the bit."""
    cfg = MapConfig()
    cfg.verification.num_threads = 1
    runs = []
    for _ in range(2):
        lc, _ = run(sweeps, small_sim, cfg)
        runs.append((lc.loops, lc.finish()))
    (loops_a, a), (loops_b, b) = runs
    assert len(loops_a) == len(loops_b) >= 5
    for x, y in zip(loops_a, loops_b):
        assert (x.query, x.match, x.accepted, x.reason) == (y.query, y.match, y.accepted, y.reason)
        assert np.array_equal(x.T_match_query, y.T_match_query) and (x.fitness, x.overlap) == (y.fitness, y.overlap)
    assert np.array_equal(a.poses, b.poses)
