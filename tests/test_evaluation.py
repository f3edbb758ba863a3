"""``slam-pr evaluate``: the metrics on hand-built trajectories with known answers, the loop
verdicts and recall on a hand-built run, and the whole command on a short simulated run (mapped
through ``LoopClosure.add_pose`` with a heading-biased odometry, no KISS-ICP), checked against
evo's own command-line path on the same TUM files."""

from __future__ import annotations

import csv
import itertools
import json
import shutil
from types import SimpleNamespace

import numpy as np
import pytest

from slam_pr.errors import InputError
from slam_pr.evaluation import evaluate_run, load_reference
from slam_pr.evaluation import loops as L
from slam_pr.evaluation import metrics as M
from slam_pr.evaluation.report import markdown
from slam_pr.geometry import invert, pose_matrix, rpy_to_matrix
from slam_pr.io.tum import read_tum

T0_NS = 1_700_000_000_000_000_000
DT_NS = 100_000_000


def pose(x=0.0, y=0.0, z=0.0, yaw_deg=0.0, roll_deg=0.0, pitch_deg=0.0) -> np.ndarray:
    return pose_matrix(np.array([x, y, z]), rpy_to_matrix(*np.radians([roll_deg, pitch_deg, yaw_deg])))


def stamps(n: int) -> np.ndarray:
    return T0_NS + DT_NS * np.arange(n, dtype=np.int64)


def chain(steps) -> np.ndarray:
    """Poses from the identity, each the previous one times a step."""
    out = [np.eye(4)]
    for s in steps:
        out.append(out[-1] @ s)
    return np.array(out)


def straight(n: int, step: float = 0.5) -> np.ndarray:
    return chain([pose(step)] * (n - 1))


def lap(n: int = 400) -> np.ndarray:
    """A winding, gently undulating drive (not on one line, not in one plane)."""
    k = np.arange(n - 1)
    out = chain([pose(0.5, yaw_deg=3.0 * np.sin(0.05 * i)) for i in k])
    out[:, 2, 3] = 0.3 * np.sin(0.03 * np.arange(n))
    return out


def heading_biased(truth: np.ndarray, deg_per_m: float) -> np.ndarray:
    """The truth's steps with a yaw of ``deg_per_m`` per metre added after each."""
    steps = [invert(a) @ b for a, b in zip(truth[:-1], truth[1:])]
    return truth[0] @ chain([s @ pose(yaw_deg=deg_per_m * np.linalg.norm(s[:3, 3])) for s in steps])


def measure(ref: np.ndarray, est: np.ndarray, positions_only: bool = False, **kw) -> M.TrajectoryMetrics:
    s = stamps(len(ref))
    return M.evaluate_trajectory("est", s, ref[:, :3, 3], None if positions_only else ref, s, est, **kw)


# --- the metrics on hand-built trajectories ------------------------------------------------


def test_the_reference_itself_and_a_rigidly_moved_copy_have_no_error():
    ref = lap()
    moved = np.einsum("ij,njk->nik", pose(40.0, -12.0, 3.0, yaw_deg=130.0, roll_deg=4.0), ref)
    for est in (ref, moved):
        m = measure(ref, est)
        assert m.ate["rmse"] == pytest.approx(0.0, abs=1e-9) and m.ate["max"] == pytest.approx(0.0, abs=1e-9)
        assert m.rpe["1m"]["max"] == pytest.approx(0.0, abs=1e-9) and m.rpe["1m"]["pairs"] > 100
        assert m.rpe["10m"]["max"] == pytest.approx(0.0, abs=1e-9) and m.rpe["10m"]["pairs"] > 100
        assert m.drift["translation_pct"] == pytest.approx(0.0, abs=1e-7)
        assert m.drift["rotation_deg_per_m"] == pytest.approx(0.0, abs=1e-4)  # arccos near 1
    # The alignment found is the inverse of the motion applied.
    np.testing.assert_allclose(measure(ref, moved).alignment @ moved[7], ref[7], atol=1e-9)
    # Unaligned, the moved copy is far off: the alignment is what removed the error.
    assert np.linalg.norm(moved[:, :3, 3] - ref[:, :3, 3], axis=1).min() > 10.0


def test_ate_is_the_residual_left_after_a_rigid_alignment():
    # Cube corners; the estimate is off by +-d in z with a sign (x*y*z) uncorrelated with the
    # positions, so the best alignment is the identity and every residual is exactly d. Then
    # the whole estimate is moved rigidly, which the alignment undoes.
    d = 0.1
    corners = np.array(list(itertools.product([-1.0, 1.0], repeat=3))) * 5.0
    ref = np.array([pose(*c, yaw_deg=10.0 * k) for k, c in enumerate(corners)])
    est = ref.copy()
    est[:, 2, 3] += d * np.sign(corners.prod(axis=1))
    est = np.einsum("ij,njk->nik", pose(3.0, -7.0, 1.0, yaw_deg=40.0, roll_deg=5.0), est)
    for positions_only in (False, True):  # a GNSS-like reference gives the same ATE
        m = measure(ref, est, positions_only)
        assert m.ate["rmse"] == pytest.approx(d, abs=1e-9)
        assert m.ate["mean"] == pytest.approx(d, abs=1e-9) and m.ate["max"] == pytest.approx(d, abs=1e-9)
        np.testing.assert_allclose(m.errors, d, atol=1e-9)


def test_a_scale_error_is_its_drift_percentage_and_its_rpe():
    ref = straight(401)  # 200 m along x in 0.5 m steps
    est = ref.copy()
    est[:, :3, 3] *= 1.02
    drift = M.kitti_drift(ref, ref[:, :3, 3], est, lengths=(10, 20, 50, 100, 500), step_m=1.0)
    for length in ("10", "20", "50", "100"):
        assert drift["per_length"][length]["translation_pct"] == pytest.approx(2.0, abs=1e-9)
        assert drift["per_length"][length]["rotation_deg_per_m"] == pytest.approx(0.0, abs=1e-9)
    # Segments start every metre (0 .. 199 m); a 10 m one fits from the starts at 0 .. 190 m.
    assert drift["per_length"]["10"]["segments"] == 191 and drift["per_length"]["100"]["segments"] == 101
    assert drift["skipped_lengths"] == [500] and "500" not in drift["per_length"]
    assert drift["translation_pct"] == pytest.approx(2.0, abs=1e-9) and drift["segments"] == 191 + 181 + 151 + 101
    # RPE: 2 % of the pair's span. Every pose with delta m of path after it pairs exactly; near the
    # end a shorter span within 10 % of delta still pairs (evo's tolerance): 9.5 and 9 m for 10 m.
    for delta, expected, tail in ((1.0, 0.02, 0), (10.0, 0.2, 2)):
        r = M.rpe(ref, ref[:, :3, 3], est, np.eye(4), delta)
        assert r["max"] == pytest.approx(expected, abs=1e-9) and r["median"] == pytest.approx(expected, abs=1e-9)
        assert r["pairs"] == len(ref) - int(2 * delta) + tail
        assert r["mean"] == pytest.approx((expected * (r["pairs"] - tail) + 0.02 * (9.5 + 9.0) * (tail > 0)) / r["pairs"])
    assert M.rpe(ref, ref[:, :3, 3], est, np.eye(4), 300.0)["pairs"] == 0  # longer than the path


def test_fixes_between_the_scans_are_compared_with_the_estimate_at_their_own_stamps():
    # A 10 Hz estimate that is exactly right, and 5 Hz fixes, exact too, stamped 30 ms after
    # every other scan (a receiver on its own clock phase). The robot runs back and forth at up
    # to 2 m/s, so the pose 30 ms away is up to 6 cm off, in a direction no rigid fit removes.
    def position(t):
        return np.stack([20.0 * np.sin(0.1 * t), 0.5 * t, 0.2 * np.sin(0.3 * t)], axis=-1)

    est_stamps = T0_NS + 100_000_000 * np.arange(600, dtype=np.int64)
    est = np.tile(np.eye(4), (600, 1, 1))
    est[:, :3, 3] = position((est_stamps - T0_NS) * 1e-9)
    fix_stamps = T0_NS + 30_000_000 + 200_000_000 * np.arange(299, dtype=np.int64)
    fixes = position((fix_stamps - T0_NS) * 1e-9)
    m = M.evaluate_trajectory("est", fix_stamps, fixes, None, est_stamps, est)
    assert len(m.association) == 299 and m.association.max_dt_s == pytest.approx(0.03)
    assert m.ate["rmse"] < 1e-3, m.ate
    # The poses nearest in stamp, as evo pairs them, are centimetres off, aligned or not.
    near = est[m.association.est_index]
    aligned = np.einsum("ij,njk->nik", M.umeyama(near[:, :3, 3], fixes), near)
    assert M.ate(M._poses_of(fixes), aligned)[0]["rmse"] > 0.02


def test_a_map_too_small_by_a_constant_factor_is_its_scale_error_and_nothing_else():
    # Odometry biased towards the poses already mapped shrinks the whole map; the rigid fit
    # counts that as ATE, the Sim(3) fit says it is all scale.
    ref = lap()
    shrunk = ref.copy()
    shrunk[:, :3, 3] *= 1.0 - 500e-6
    moved = np.einsum("ij,njk->nik", pose(5.0, 2.0, 1.0, yaw_deg=30.0), shrunk)
    m = measure(ref, moved)
    assert m.scale["error_ppm"] == pytest.approx(-500.0, abs=1e-3)
    assert m.scale["ate_rmse_m"] == pytest.approx(0.0, abs=1e-9) and m.ate["rmse"] > 0.01
    assert measure(ref, ref).scale["error_ppm"] == pytest.approx(0.0, abs=1e-6)
    # An error that is not a scale stays in the scale-fitted ATE too.
    bumpy = ref.copy()
    bumpy[:, 2, 3] += 0.05 * np.sign(np.sin(0.7 * np.arange(len(ref))))
    b = measure(ref, bumpy)
    assert abs(b.scale["error_ppm"]) < 500 and b.scale["ate_rmse_m"] == pytest.approx(b.ate["rmse"], rel=0.05)


def test_a_heading_bias_is_its_rotation_drift():
    deg_per_m, step = 0.5, 0.5
    ref = straight(401, step)
    est = heading_biased(ref, deg_per_m)
    theta = np.radians(deg_per_m * step)

    def chord_error(n: int) -> float:
        """|translation of n biased steps - n straight steps|: the k-th step is turned by k theta."""
        k = np.arange(n)
        t = step * np.array([np.cos(k * theta).sum(), np.sin(k * theta).sum()])
        return float(np.linalg.norm(t - [n * step, 0.0]))

    drift = M.kitti_drift(ref, ref[:, :3, 3], est, lengths=(10, 20, 50))
    for length in (10, 20, 50):
        got = drift["per_length"][str(length)]
        assert got["rotation_deg_per_m"] == pytest.approx(deg_per_m, rel=1e-7)
        assert got["translation_pct"] == pytest.approx(100.0 * chord_error(int(length / step)) / length, rel=1e-7)
    r = M.rpe(ref, ref[:, :3, 3], est, np.eye(4), 1.0)
    assert r["mean"] == pytest.approx(chord_error(2), rel=1e-7) and r["max"] == pytest.approx(chord_error(2), rel=1e-7)


def test_a_position_only_reference_gives_the_same_translation_figures_and_no_rotation_ones():
    # Same orientations as the reference (after a rigid motion) and positions 1 % too far: the
    # full-pose and the position-only definitions agree exactly on this case.
    ref = lap()
    est = ref.copy()
    est[:, :3, 3] *= 1.01
    est = np.einsum("ij,njk->nik", pose(5.0, 8.0, -1.0, yaw_deg=-70.0), est)
    full, pos = measure(ref, est), measure(ref, est, positions_only=True)
    np.testing.assert_allclose(pos.alignment, full.alignment, atol=1e-9)
    assert pos.ate["rmse"] == pytest.approx(full.ate["rmse"], rel=1e-9) and full.ate["rmse"] > 0.1
    for key in ("1m", "10m"):
        assert pos.rpe[key]["mean"] == pytest.approx(full.rpe[key]["mean"], rel=1e-6)
    assert pos.drift["translation_pct"] == pytest.approx(full.drift["translation_pct"], rel=1e-6)
    assert full.drift["translation_pct"] < 1.0 + 1e-9  # a chord is never longer than the path
    assert full.drift["rotation_deg_per_m"] == pytest.approx(0.0, abs=1e-4)
    assert pos.drift["rotation_deg_per_m"] is None


def test_poses_pair_by_nearest_stamp_within_the_tolerance():
    ref_stamps = stamps(100)  # 10 Hz for 10 s
    est_stamps = np.concatenate([ref_stamps[::2] + 20_000_000,  # 5 Hz, 20 ms late
                                 ref_stamps[-1] + 1_000_000_000 * np.arange(1, 6)])  # after the reference ends
    a = M.associate(ref_stamps, est_stamps, 0.05)
    assert len(a) == 50 and a.to_dict()["estimate_poses"] == 55
    np.testing.assert_array_equal(a.ref_index, np.arange(0, 100, 2))
    np.testing.assert_array_equal(a.est_index, np.arange(50))
    assert a.max_dt_s == pytest.approx(0.02, abs=1e-9)
    assert len(M.associate(ref_stamps, est_stamps, 0.01)) == 0
    ref = lap(100)
    with pytest.raises(ValueError, match="only 0 of 55 poses"):
        M.evaluate_trajectory("est", ref_stamps, ref[:, :3, 3], ref, est_stamps, lap(55), tolerance_s=0.01)


# --- loops -----------------------------------------------------------------------------------


def out_and_back(back_y: float = 1.0):
    """31 poses 1 m apart out along x (0 .. 30 m), then 30 back (29 .. 0 m) at y = back_y (the
    turn is one diagonal step). With 3 m sub-maps, sub-map k starts at scan 3k, at x = 3k
    (k <= 10) or 60 - 3k (k >= 11), after about 3k m of path."""
    x = np.r_[np.arange(31.0), 29.0 - np.arange(30.0)]
    y = np.r_[np.zeros(31), np.full(30, back_y)]
    poses = np.array([pose(a, b) for a, b in zip(x, y)])
    return stamps(len(poses)), poses


def loop_row(query: int, match: int, ref: np.ndarray, accepted: int = 1, error_x: float = 0.0) -> dict:
    T = invert(ref[3 * match]) @ ref[3 * query]  # T_match_query of the two keyposes
    return {"query": str(query), "match": str(match), "query_scan": str(3 * query), "match_scan": str(3 * match),
            "query_stamp": str(T0_NS + DT_NS * 3 * query), "match_stamp": str(T0_NS + DT_NS * 3 * match),
            "accepted": str(accepted), "x": f"{T[0, 3] + error_x:.4f}", "y": f"{T[1, 3]:.4f}", "z": f"{T[2, 3]:.4f}",
            "yaw_deg": f"{L.yaw_deg(T):.3f}"}


def test_precision_and_recall_on_a_hand_built_run():
    s, ref = out_and_back()
    rows = [
        loop_row(16, 4, ref),  # true, at a revisit query (x = 12 both)
        loop_row(12, 1, ref),  # true (21 m apart, registered right) but no revisit at sub-map 12
        dict(loop_row(17, 3, ref, error_x=1.0), weight="0.0200"),  # accepted, 1 m off: false; the graph's outlier
        loop_row(18, 2, ref, accepted=0),  # rejected, registered right
    ]
    lookup = L.StampLookup(s, ref, 50_000_000)
    kw = dict(submap_distance=3.0, submap_max_scans=100, exclude_recent=30.0)
    got = L.loop_metrics(rows, lookup, s, ref[:, :3, 3], **kw)
    assert (got.accepted, got.true_accepted, got.false_accepted) == (3, 2, 1)
    assert got.precision == pytest.approx(2 / 3) and got.false_weights == [0.02]
    # Revisit queries: sub-maps 15 .. 20 (x = 15 .. 0 on the way back, 1 m beside the sub-map
    # at the same x on the way out, which is 30 m or more of path earlier). Sub-map 14 (x = 18)
    # is 30 m after x = 4 at the most: no earlier keypose within 3 m.
    assert got.revisit_queries == 6 and got.revisit_queries_found == 1 and got.recall == pytest.approx(1 / 6)
    assert got.true_loops_outside_revisits == 1 and got.rejected_but_right == 1
    # When revisits must be in the query's segment and the two legs are different segments,
    # nothing is a revisit.
    split = L.loop_metrics(rows, lookup, s, ref[:, :3, 3], **kw, segment_of=lambda p: (p[:, 1] > 0.5).astype(int))
    assert split.revisit_queries == 0 and split.recall is None and split.precision == pytest.approx(2 / 3)
    # A row whose keypose scans are not the rebuilt sub-maps' is noticed, not miscounted.
    bad = L.loop_metrics([dict(rows[0], query_scan="47")], lookup, s, ref[:, :3, 3], **kw)
    assert bad.recall is None and any("rebuilt" in n for n in bad.notes)


def test_sub_maps_are_rebuilt_by_distance_and_by_scan_count():
    firsts, path = L.keyposes(out_and_back(back_y=0.0)[1][:, :3, 3], 3.0, 100)
    np.testing.assert_array_equal(firsts, np.arange(0, 61, 3))
    np.testing.assert_allclose(path, np.arange(0, 61, 3))
    standing = np.zeros((250, 3))
    np.testing.assert_array_equal(L.keyposes(standing, 3.0, 100)[0], [0, 100, 200])


def test_yaw_errors_wrap_and_the_thresholds_are_inclusive():
    T = pose(1.0, yaw_deg=179.0)
    d_t, d_yaw = L.relative_error(T, [1.0, 0.0, 0.0], -179.0)
    assert d_t == pytest.approx(0.0) and d_yaw == pytest.approx(2.0)
    assert not L.is_false_loop(0.5, 2.0) and L.is_false_loop(0.51, 0.0) and L.is_false_loop(0.0, 2.01)


# --- a short simulated run --------------------------------------------------------------------

STRIDE = 4  # every 4th sweep of an OS-16: sub-maps still get several scans, and it is quick


@pytest.fixture(scope="module")
def mapped(tmp_path_factory):
    """A map folder written by ``write_outputs`` and the world-frame ground truth as TUM."""
    from conftest import small_config

    from slam_pr.io.tum import write_tum
    from slam_pr.mapping.config import MapConfig
    from slam_pr.mapping.loop_closure import LoopClosure
    from slam_pr.mapping.outputs import write_outputs
    from slam_pr.mapping.segment_source import FileSegments
    from slam_pr.sim.config import SensorParams
    from slam_pr.sim.sequence import START_NS, Simulation

    sim = Simulation(small_config(sensor=SensorParams(name="os16")))
    clouds, stamp_list, world = [], [], []
    for k in range(0, sim.num_scans, STRIDE):
        s = sim.lidar.sweep(sim.trajectory, k, START_NS)
        clouds.append(s.deskewed())
        stamp_list.append(s.stamp_ns)
        world.append(s.pose)
    world, stamp_arr = np.array(world), np.array(stamp_list, dtype=np.int64)
    truth = invert(world[0]) @ world  # the map frame: the first scan's
    lc = LoopClosure(MapConfig(), FileSegments(sim.world.segments, world[0]))
    for st, p, c in zip(stamp_arr, heading_biased(truth, 0.1), clouds):
        lc.add_pose(p, c, int(st))
    result = lc.finish()
    root = tmp_path_factory.mktemp("evaluation")
    write_outputs(root / "map", lc, result, {})
    write_tum(root / "ground_truth.tum", stamp_arr, world)
    return SimpleNamespace(dir=root / "map", gt=root / "ground_truth.tum", root=root, lc=lc, truth=truth, world=world,
                           stamps=stamp_arr, datum=sim.datum)


@pytest.fixture(scope="module")
def evaluated(mapped):
    return evaluate_run(mapped.dir, mapped.gt, out_dir=mapped.root / "report")


def test_ate_and_rpe_agree_with_evos_own_path_on_the_tum_files(mapped, evaluated):
    from evo.core import sync
    from evo.core.metrics import PoseRelation, Unit
    from evo.main_ape import ape
    from evo.main_rpe import rpe
    from evo.tools.file_interface import read_tum_trajectory_file

    assert evaluated.alignment == "SE(3)"
    for name, ours in (("trajectory.tum", evaluated.optimised), ("odometry.tum", evaluated.odometry)):
        ref, est = sync.associate_trajectories(read_tum_trajectory_file(str(mapped.gt)),
                                               read_tum_trajectory_file(str(mapped.dir / name)), max_diff=0.05)
        assert len(ours.association) == ref.num_poses == len(mapped.stamps)
        stats = ape(ref, est, PoseRelation.translation_part, align=True).stats
        for key in ("rmse", "mean", "max"):
            assert ours.ate[key] == pytest.approx(stats[key], rel=1e-6, abs=1e-9), (name, key)
        ref, est = sync.associate_trajectories(read_tum_trajectory_file(str(mapped.gt)),
                                               read_tum_trajectory_file(str(mapped.dir / name)), max_diff=0.05)
        stats = rpe(ref, est, PoseRelation.translation_part, delta=10.0, delta_unit=Unit.meters, all_pairs=True,
                    pairs_from_reference=True).stats
        assert ours.rpe["10m"]["rmse"] == pytest.approx(stats["rmse"], rel=1e-6), name
    # The before/after figures are the two files' (not swapped): the injected drift is in the odometry.
    assert evaluated.ate_before > 0.2 > evaluated.ate_after
    assert evaluated.odometry.drift["rotation_deg_per_m"] == pytest.approx(0.1, rel=0.25)
    assert evaluated.optimised.drift["skipped_lengths"] == [100.0]  # longer than the ~90 m path


def true_loops_from_the_mapper(mapped) -> int:
    """Accepted loops within 0.5 m / 2 deg yaw of the truth, from the in-memory Loop objects."""
    n = 0
    for loop in mapped.lc.loops:
        if loop.accepted:
            t = invert(mapped.truth[loop.match_scan]) @ mapped.truth[loop.query_scan]
            yaw = abs(L.wrap_deg(L.yaw_deg(loop.T_match_query) - L.yaw_deg(t)))
            n += np.linalg.norm(t[:3, 3] - loop.T_match_query[:3, 3]) <= 0.5 and yaw <= 2.0
    return n


def test_loop_precision_counts_a_wrong_row_as_false(mapped, evaluated, tmp_path):
    base = evaluated.loops
    assert base.accepted == sum(loop.accepted for loop in mapped.lc.loops) >= 3
    assert base.true_accepted == true_loops_from_the_mapper(mapped)
    assert base.recall is not None and base.revisit_queries >= 3
    # The sub-maps rebuilt from odometry.tum (for recall) are the mapper's.
    _, odometry = read_tum(mapped.dir / "odometry.tum")
    firsts = L.keyposes(odometry[:, :3, 3], mapped.lc.config.submaps.distance, mapped.lc.config.submaps.max_scans)[0]
    assert firsts.tolist() == [s.scans[0] for s in mapped.lc.submaps]

    broken = tmp_path / "map"
    shutil.copytree(mapped.dir, broken)
    with open(broken / "loops.csv", newline="") as fh:
        reader = csv.DictReader(fh)
        columns, rows = reader.fieldnames, list(reader)
    wrong = next(i for i, r in enumerate(rows) if r["accepted"] == "1")
    rows[wrong]["yaw_deg"] = f"{float(rows[wrong]['yaw_deg']) + 5.0:.3f}"  # 5 degrees off
    with open(broken / "loops.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, columns)
        writer.writeheader()
        writer.writerows(rows)
    ev = evaluate_run(broken, mapped.gt, write_report=False)
    got = ev.loops
    assert got.accepted == base.accepted
    assert (got.true_accepted, got.false_accepted) == (base.true_accepted - 1, base.false_accepted + 1)
    assert got.precision == pytest.approx((base.true_accepted - 1) / base.accepted)
    assert got.accepted_loops[0]["false"] is True and got.accepted_loops[0]["dyaw_deg"] == pytest.approx(5.0, abs=0.1)
    assert got.false_weights == sorted(base.false_weights + [float(rows[wrong]["weight"])])  # what the graph made of it
    # The summary and report.md name the false loop's weight, as the graph left it.
    weight = f"{float(rows[wrong]['weight']):.2f}"
    assert weight in got.false_weights_text.split(", ")
    assert f"robust weights {got.false_weights_text})" in markdown(ev)
    assert f"robust weights: {got.false_weights_text}" in ev.summary()["loops"]


def test_the_report_has_valid_figures_json_and_table(evaluated, mapped):
    from PIL import Image

    out = mapped.root / "report"
    for name in ("top_view.png", "translation_error.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
        with Image.open(out / name) as im:
            assert im.size[0] >= 800 and im.size[1] >= 400, (name, im.size)
            pixels = np.asarray(im.convert("L"), dtype=float)
        assert pixels.std() > 10.0, name  # something was drawn
    data = json.loads((out / "evaluation.json").read_text())
    assert data["headline"]["ate_after_m"] == pytest.approx(evaluated.ate_after)
    assert data["headline"]["precision"] == pytest.approx(evaluated.precision)
    assert data["alignment"] == "SE(3)" and data["reference"]["kind"] == "poses"
    assert {"ate_m", "scale", "rpe_translation_m", "drift", "precision", "recall"} <= set(data["definitions"])
    assert data["trajectories"]["odometry"]["association"]["matched"] == len(mapped.stamps)
    assert data["trajectories"]["optimised"]["scale"]["factor"] == pytest.approx(evaluated.optimised.scale["factor"])
    md = (out / "report.md").read_text()
    for needle in ("| ATE RMSE m |", "| scale error ppm (Sim(3) fit) |", "| RPE 10m RMSE m |", "| drift translation % |", "| precision |",
                   "| recall |", "(top_view.png)", "(translation_error.png)"):
        assert needle in md, needle
    assert f"| {evaluated.ate_after:.3f} |" in md
    assert not [p.name for p in out.iterdir() if p.name.startswith(".")]  # no temporary files left


@pytest.fixture(scope="module")
def reference_bag(mapped):
    """A ROS 1 bag with the ground truth as /ground_truth and as GNSS fixes on /gnss, one per scan."""
    from slam_pr.io.bag_writer import BagWriter
    from slam_pr.io.gnss import enu_to_geodetic

    path = mapped.root / "reference.bag"
    lat, lon, alt = enu_to_geodetic(mapped.world[:, :3, 3], mapped.datum)
    with BagWriter(path, "ros1") as bag:
        for k, s in enumerate(mapped.stamps):
            bag.write_odometry("/ground_truth", int(s), "world", "lidar", mapped.world[k])
            bag.write_navsatfix("/gnss", int(s), "gnss", lat[k], lon[k], alt[k], np.eye(3) * 1e-4, 2)
    return path


def test_a_bag_reference_by_odometry_or_by_gnss(mapped, evaluated, reference_bag):
    odom = evaluate_run(mapped.dir, reference_bag, write_report=False)
    assert odom.reference.topic == "/ground_truth" and odom.alignment == "SE(3)"
    assert odom.ate_after == pytest.approx(evaluated.ate_after, rel=1e-6)
    assert odom.loops.true_accepted == evaluated.loops.true_accepted
    gnss = evaluate_run(mapped.dir, reference_bag, topic="/gnss", out_dir=mapped.root / "gnss_report")
    assert gnss.alignment == "translation only" and gnss.reference.datum is not None
    assert gnss.loops is None and any("positions only" in n for n in gnss.notes)
    # Exact fixes at the scans' stamps: the same figures as the full poses, in another ENU frame.
    assert gnss.ate_before == pytest.approx(evaluated.ate_before, abs=1e-3)
    assert gnss.ate_after == pytest.approx(evaluated.ate_after, abs=1e-3)
    assert gnss.optimised.drift["rotation_deg_per_m"] is None
    assert json.loads((mapped.root / "gnss_report" / "evaluation.json").read_text())["alignment"] == "translation only"


def test_a_reference_of_a_body_frame_is_moved_to_the_lidar_by_the_extrinsic(mapped, evaluated, tmp_path, slam_pr_cli,
                                                                           reference_bag):
    """Reference poses of a base_link 0.8 m behind and 0.6 m below the LiDAR, turned by 90° about
    z: compared as they are, the lever arm shows as metres of error where the robot turns;
    moved to the LiDAR with the extrinsic (either form), the figures are the LiDAR truth's."""
    from slam_pr.errors import ConfigError
    from slam_pr.io.tum import parse_pose
    from slam_pr.geometry import matrix_to_quat
    from slam_pr.io.tum import write_tum

    T_body_lidar = pose(0.8, 0.0, 0.6, yaw_deg=90.0)
    body = tmp_path / "base_link.tum"
    write_tum(body, mapped.stamps, mapped.world @ invert(T_body_lidar))
    raw = evaluate_run(mapped.dir, body, write_report=False)
    assert raw.ate_after > evaluated.ate_after + 0.1
    q = matrix_to_quat(T_body_lidar[:3, :3])
    for text in ("0.8 0 0.6 0 0 90", "0.8 0 0.6 " + " ".join(f"{v:.12f}" for v in q)):
        moved = evaluate_run(mapped.dir, body, extrinsic=parse_pose(text), write_report=False)
        assert moved.ate_after == pytest.approx(evaluated.ate_after, abs=1e-6)
        assert moved.ate_before == pytest.approx(evaluated.ate_before, abs=1e-6)
        assert moved.loops.true_accepted == evaluated.loops.true_accepted
        assert any("moved to the LiDAR" in n for n in moved.notes)
    res = slam_pr_cli("evaluate", str(mapped.dir), "-r", str(body), "--extrinsic", "0.8 0 0.6 0 0 90",
                      "-o", str(tmp_path / "report"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    report = json.loads((tmp_path / "report" / "evaluation.json").read_text())
    assert report["headline"]["ate_after_m"] == pytest.approx(evaluated.ate_after, abs=1e-6)
    assert report["settings"]["extrinsic"][0][3] == pytest.approx(0.8)
    for bad in ("0.8 0 0.6", "a b c d e f", "0 0 0 0 0 0 0"):
        with pytest.raises(ConfigError, match="--extrinsic"):
            parse_pose(bad, "--extrinsic")
    res = slam_pr_cli("evaluate", str(mapped.dir), "-r", str(body), "--extrinsic", "1 2", cwd=tmp_path)
    assert res.returncode == 1 and len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    with pytest.raises(ConfigError, match="positions only.*gnss.lever_arm_m"):  # fixes have no body frame
        evaluate_run(mapped.dir, reference_bag, topic="/gnss", extrinsic=T_body_lidar, write_report=False)

    # A bag's reference names its body frame; where it is not the LiDAR's (run.json), a warning says so.
    from slam_pr.io.bag_writer import BagWriter

    named = shutil.copytree(mapped.dir, tmp_path / "named")
    (named / "run.json").write_text(json.dumps({"frame_id": "lidar"}))
    body_bag = tmp_path / "body.bag"
    with BagWriter(body_bag, "ros1") as bag:
        for k, st in enumerate(mapped.stamps):
            bag.write_odometry("/ground_truth", int(st), "world", "base_link", mapped.world[k] @ invert(T_body_lidar))
    (warning,) = evaluate_run(named, body_bag, write_report=False).warnings
    assert "poses of base_link, the map of the LiDAR (lidar)" in warning and "--extrinsic" in warning
    assert not evaluate_run(named, body_bag, extrinsic=T_body_lidar, write_report=False).warnings
    assert not evaluate_run(named, reference_bag, write_report=False).warnings  # its Odometry is of "lidar"


def test_references_with_nothing_usable_are_clear_errors(tmp_path, mapped):
    from slam_pr.io.bag_writer import BagWriter
    from slam_pr.io.tum import write_tum

    with pytest.raises(InputError, match="reference not found") as e:
        load_reference(tmp_path / "nope.tum")
    assert "nope.tum" in str(e.value)
    tf_only = tmp_path / "tf.bag"
    with BagWriter(tf_only, "ros1") as bag:
        for k in range(3):
            bag.write_tf("/tf", T0_NS + k * DT_NS, "map", "base_link", pose(float(k)))
    with pytest.raises(InputError, match="no nav_msgs/msg/Odometry or sensor_msgs/msg/NavSatFix topic") as e:
        load_reference(tf_only)
    assert "tf.bag" in str(e.value) and "/tf" in str(e.value) and "--reference-tf PARENT CHILD" in str(e.value)
    with pytest.raises(InputError, match="carries tf2_msgs/msg/TFMessage: name the reference's two frames") as e:
        load_reference(tf_only, "/tf")
    assert "topic /tf" in str(e.value)
    ref = load_reference(tf_only, tf_frames=("map", "base_link"))  # the poses of base_link in map
    assert ref.source == "tf2_msgs/TFMessage map -> base_link" and ref.frame == "map" and ref.has_orientation
    np.testing.assert_allclose(ref.positions[:, 0], [0.0, 1.0, 2.0])
    with pytest.raises(InputError, match=r"tf.bag: topic /tf: no transform from base_link to map"):
        load_reference(tf_only, tf_frames=("base_link", "map"))
    short = tmp_path / "short.tum"
    write_tum(short, stamps(2), np.array([pose(), pose(1.0)]))
    with pytest.raises(InputError, match="only 2 usable poses"):
        load_reference(short)
    with pytest.raises(InputError, match="applies to a bag"):
        load_reference(mapped.gt, "/ground_truth")
    with pytest.raises(InputError, match=r"a reference TF \(map -> base_link\) applies to a bag"):
        load_reference(mapped.gt, tf_frames=("map", "base_link"))
    # A reference from another time: nothing pairs, and the message says so.
    later = tmp_path / "later.tum"
    write_tum(later, mapped.stamps + 3_600_000_000_000, mapped.world)
    with pytest.raises(InputError, match="only 0 of") as e:
        evaluate_run(mapped.dir, later, write_report=False)
    assert "trajectory.tum" in str(e.value)


def test_the_cli_reports_and_fails_in_one_line(mapped, tmp_path, slam_pr_cli):
    from typer.testing import CliRunner

    from slam_pr.cli import app

    out = tmp_path / "report"
    res = CliRunner().invoke(app, ["evaluate", str(mapped.dir), "-r", str(mapped.gt), "--out", str(out)],
                             env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    assert "ATE before -> after" in res.output and str(out / "report.md") in res.output
    assert (out / "report.md").is_file() and (out / "evaluation.json").is_file()

    no_trajectory = tmp_path / "incomplete"
    no_trajectory.mkdir()
    shutil.copy(mapped.dir / "odometry.tum", no_trajectory)
    for args, message in ((["-r", str(tmp_path / "missing.tum")], "missing.tum"), (["-r", str(mapped.gt)], "trajectory.tum")):
        folder = mapped.dir if message == "missing.tum" else no_trajectory
        res = slam_pr_cli("evaluate", folder, *args, cwd=tmp_path)
        assert res.returncode == 1, res.stderr
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and message in lines[0] and "Traceback" not in res.stderr, res.stderr


def test_a_gnss_reference_is_taken_as_the_map_took_its_fixes(mapped, tmp_path):
    """Fixes stamped 2 s ahead of the scans: evaluated as stamped the figures are metres off,
    and a warning names the shift; with the map's ``gnss.time_offset_s`` they are the truth's.
    An antenna 1 m ahead of the LiDAR: the trajectories are compared at the antenna; left out,
    the warning says where the antenna is."""
    import shutil

    import yaml

    from slam_pr.config_io import load_model
    from slam_pr.evaluation.reference import GNSS_SOURCE, Reference
    from slam_pr.mapping.config import MapConfig

    lever = np.array([1.0, 0.0, 0.0])
    truth = evaluate_run(mapped.dir, mapped.gt, write_report=False)
    antenna = mapped.world[:, :3, :3] @ lever + mapped.world[:, :3, 3]
    fixes = Reference(mapped.stamps + 2 * 10**9, antenna, None, "fixes.bag", "/gnss", GNSS_SOURCE, "ENU")
    run = shutil.copytree(mapped.dir, tmp_path / "map")
    for offset, arm in ((0.0, lever), (2.0, (0.0, 0.0, 0.0)), (2.0, lever)):
        cfg = load_model(MapConfig, run / "config.yaml")
        cfg.gnss.time_offset_s, cfg.gnss.lever_arm_m = offset, tuple(arm)
        (run / "config.yaml").write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
        ev = evaluate_run(run, fixes, write_report=False)
        if offset == 0.0:
            assert len(ev.warnings) == 1 and ev.gnss_check.disagrees and abs(ev.gnss_check.estimated_s - 2.0) < 0.1
            assert f"gnss.time_offset_s: {ev.gnss_check.estimated_s:.2f}" in ev.warnings[0]
            assert ev.ate_after > 5 * truth.ate_after
        elif not any(arm):  # 1 m off, turned with the robot: the fit finds where the antenna is
            assert ev.ate_after > truth.ate_after + 0.2
            assert len(ev.warnings) == 1 and abs(ev.gnss_check.estimated_lever_m[0] - 1.0) < 0.1
            assert "gnss.lever_arm_m: [1.0" in ev.warnings[0] or "gnss.lever_arm_m: [0.9" in ev.warnings[0]
        else:
            assert ev.warnings == [] and ev.ate_after == pytest.approx(truth.ate_after, abs=0.01)
            assert ev.ate_before == pytest.approx(truth.ate_before, abs=0.01)
