"""Pose graph: loops undo drift, false loops are tolerated by the robust kernel, iSAM2 agrees with
batch LM, GNSS aligns and corrects, corrections spread smoothly to scans, g2o export, bad input.

The scene: a serpentine through three 40 m orchard rows, then back along the headlands, driven
twice, with a keypose every 3 m. Odometry drifts by a heading bias (0.05 deg/m) and a 0.5% scale
error, so the end is about 8 m off.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from conftest import ate
from slam_pr.geometry import invert, matrix_to_quat, pose_matrix, rpy_to_matrix
from slam_pr.mapping.pose_graph import (
    ALIGN_KEY,
    OUTLIER_WEIGHT,
    GraphParams,
    PoseGraph,
    gnss_position_factor,
    spread_corrections,
)

ROW_Y = (0.0, 3.5, 7.0)
ROW_LENGTH = 40.0
# One lap: rows 0, 1, 2 in a serpentine, then back to the start along the headlands.
LAP = np.array(
    [(0, 0), (40, 0), (40, 3.5), (0, 3.5), (0, 7), (40, 7), (46, 7), (46, -4), (-6, -4), (-6, 0), (0, 0)], float
)
LOOP_INFO = np.diag([1 / np.radians(0.5) ** 2] * 3 + [1 / 0.05**2] * 3)  # 0.5 deg, 5 cm


def ground_truth(laps: int = 2, step: float = 3.0):
    """Keyposes every ``step`` m: poses (K,4,4), segment id (rows 0..2, headlands >= 10), lap."""
    seg = np.diff(LAP, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.r_[0.0, np.cumsum(seg_len)]
    s = np.arange(0.0, laps * cum[-1] - 1e-9, step)
    u = s % cum[-1]
    k = np.searchsorted(cum, u, side="right") - 1
    xy = LAP[k] + seg[k] / seg_len[k, None] * (u - cum[k])[:, None]
    yaw = np.arctan2(seg[k, 1], seg[k, 0])
    z = 0.2 * np.sin(xy[:, 0] / 6.0)  # gentle ground undulation
    poses = pose_matrix(np.c_[xy, z], rpy_to_matrix(0 * yaw, 0 * yaw, yaw))
    row = np.full(len(s), -1)
    for r, y in enumerate(ROW_Y):
        row[(np.abs(xy[:, 1] - y) < 1e-9) & (xy[:, 0] > -1e-9) & (xy[:, 0] < ROW_LENGTH + 1e-9)] = r
    segment = np.where(row >= 0, row, 10 + k)
    return poses, segment, (s // cum[-1]).astype(int)


def drift(gt: np.ndarray, rng, yaw_bias_deg_per_m: float = 0.05, scale: float = 0.005) -> np.ndarray:
    """Odometry: ground-truth increments with a heading bias, a scale error and a little noise."""
    odom = [gt[0]]
    for k in range(1, len(gt)):
        d = invert(gt[k - 1]) @ gt[k]
        bias = pose_matrix(np.zeros(3), rpy_to_matrix(0, 0, np.radians(yaw_bias_deg_per_m) * np.linalg.norm(d[:3, 3])))
        d[:3, 3] *= 1 + scale
        noise = pose_matrix(rng.normal(0, 0.005, 3), rpy_to_matrix(*rng.normal(0, np.radians(0.05), 3)))
        odom.append(odom[-1] @ bias @ d @ noise)
    return np.array(odom)


def true_loops(gt, segment, lap, rng):
    """Each keypose of a later lap to the nearest keypose of the same segment in an earlier lap
    within 2 m; T_i_j from ground truth with 2 cm / 0.2 deg noise."""
    pos = gt[:, :3, 3]
    loops = []
    for j in np.flatnonzero(lap > 0):
        cand = np.flatnonzero((lap < lap[j]) & (segment == segment[j]))
        d = np.linalg.norm(pos[cand] - pos[j], axis=1)
        if len(cand) and d.min() < 2.0:
            i = cand[np.argmin(d)]
            noise = pose_matrix(rng.normal(0, 0.02, 3), rpy_to_matrix(*rng.normal(0, np.radians(0.2), 3)))
            loops.append((int(i), int(j), invert(gt[i]) @ gt[j] @ noise))
    return loops


def false_loops(gt, segment, count, rng):
    """Pairs on different rows at least 10 m apart, with a plausible relative pose: within a metre,
    facing the same or the opposite way, as a place-recognition mistake would claim."""
    pos = gt[:, :3, 3]
    on_rows = np.flatnonzero(segment < len(ROW_Y))
    loops = []
    while len(loops) < count:
        i, j = sorted(rng.choice(on_rows, 2, replace=False))
        if segment[i] != segment[j] and np.linalg.norm(pos[i] - pos[j]) >= 10.0:
            yaw = rng.choice([0.0, np.pi]) + rng.normal(0, 0.05)
            loops.append((int(i), int(j), pose_matrix(np.r_[rng.uniform(-1, 1, 2), 0.0], rpy_to_matrix(0, 0, yaw))))
    return loops


def build(odom, loops, params=None, incremental=False) -> PoseGraph:
    g = PoseGraph(params or GraphParams())
    for o in odom:
        g.add_keypose(o)
        if incremental:
            g.update()
    for i, j, t in loops:
        g.add_loop(i, j, t, LOOP_INFO)
        if incremental:
            g.update()
    return g


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    gt, segment, lap = ground_truth()
    odom = drift(gt, rng)
    loops = true_loops(gt, segment, lap, rng)
    wrong = false_loops(gt, segment, round(0.1 * len(loops)), rng)
    clean = build(odom, loops)
    clean.optimize()
    return dict(gt=gt, segment=segment, lap=lap, odom=odom, loops=loops, wrong=wrong, clean=clean)


def test_the_scene_drifts_metres_and_has_loops(scene) -> None:
    gt, odom = scene["gt"], scene["odom"]
    assert len(gt) > 120 and len(scene["loops"]) > 40 and len(scene["wrong"]) >= 4
    assert np.linalg.norm(odom[-1, :3, 3] - gt[-1, :3, 3]) > 4.0
    assert ate(odom, gt) > 1.0


def test_loop_closure_cuts_the_trajectory_error_by_far_more_than_half(scene) -> None:
    odom_ate, loop_ate = ate(scene["odom"], scene["gt"]), ate(scene["clean"].poses(), scene["gt"])
    assert loop_ate < 0.2 * odom_ate, (odom_ate, loop_ate)
    # The first keypose keeps its prior: the optimised map frame is the odometry frame.
    np.testing.assert_allclose(scene["clean"].poses()[0], scene["odom"][0], atol=1e-6)


def test_ten_percent_false_loops_leave_the_robust_result_as_good_and_break_least_squares(scene) -> None:
    gt, odom, loops, wrong = scene["gt"], scene["odom"], scene["loops"], scene["wrong"]
    clean_ate = ate(scene["clean"].poses(), gt)
    robust = build(odom, loops + wrong)
    robust_ate = ate(robust.optimize(), gt)
    plain_ate = ate(build(odom, loops + wrong, GraphParams(loop_kernel="none")).optimize(), gt)
    assert robust_ate <= 1.1 * clean_ate, (clean_ate, robust_ate)
    assert plain_ate > 5 * clean_ate, (clean_ate, plain_ate)
    # The back-end reports the false loops: their robust weight is far below every true loop's.
    w = robust.loop_weights()
    assert robust.num_loops == len(loops) + len(wrong) == len(w)
    assert w[len(loops) :].max() < 0.001 < 0.05 < w[: len(loops)].min()
    assert np.all(robust.loop_residuals()[len(loops) :] > 10.0)


def test_a_heading_drift_the_loops_measure_loosens_the_odometry_and_the_map_follows_the_loops() -> None:
    """An odometry whose heading drifts 0.2 deg/m (ten times what the configured sigma of 0.1
    deg per sqrt(m) allows over a 100 m revisit) with the scene's true loops: the loops measure
    the sigma, the final pass uses it, and the map comes much closer to the truth than with the
    configured sigma, which makes the loops bend the rows instead of turning them. With false
    loops among them, the outliers of the second pass stay out of the third."""
    rng = np.random.default_rng(1)
    gt, segment, lap = ground_truth()
    odom = drift(gt, rng, yaw_bias_deg_per_m=0.2)
    loops = true_loops(gt, segment, lap, rng)
    wrong = false_loops(gt, segment, round(0.1 * len(loops)), rng)
    fixed = build(odom, loops, GraphParams(odom_rot_sigma_from_loops=False))
    measured = build(odom, loops)
    fixed_ate, measured_ate = ate(fixed.optimize(), gt), ate(measured.optimize(), gt)
    sigma, n = measured.rot_sigma_from_loops()
    assert n == len(loops) and sigma > 5 * GraphParams().odom_rot_sigma_deg_per_sqrt_m
    assert measured.odom_rot_sigma_deg_per_sqrt_m == sigma and measured.rot_sigma_loops == n
    assert fixed.odom_rot_sigma_deg_per_sqrt_m == GraphParams().odom_rot_sigma_deg_per_sqrt_m
    assert measured_ate < 0.5 * fixed_ate, (fixed_ate, measured_ate)
    robust = build(odom, loops + wrong)
    robust_ate = ate(robust.optimize(), gt)
    assert robust_ate <= 1.1 * measured_ate, (measured_ate, robust_ate)
    assert robust.rot_sigma_loops == len(loops) and robust.loop_weights()[len(loops):].max() < OUTLIER_WEIGHT


def test_an_odometry_without_drift_keeps_the_configured_rotation_sigma() -> None:
    """Loops that agree with the odometry's heading (noise only) measure a sigma below the
    configured one, which is then kept: the measurement only ever loosens the odometry."""
    rng = np.random.default_rng(2)
    gt, segment, lap = ground_truth()
    odom = drift(gt, rng, yaw_bias_deg_per_m=0.0, scale=0.0)
    g = build(odom, true_loops(gt, segment, lap, rng))
    g.optimize()
    sigma, n = g.rot_sigma_from_loops()
    assert n > 40 and sigma < GraphParams().odom_rot_sigma_deg_per_sqrt_m
    assert g.odom_rot_sigma_deg_per_sqrt_m == GraphParams().odom_rot_sigma_deg_per_sqrt_m and g.rot_sigma_loops == 0


def test_isam2_after_every_keypose_and_loop_ends_near_batch_lm(scene) -> None:
    gt, odom, loops, wrong = scene["gt"], scene["odom"], scene["loops"], scene["wrong"]
    same = GraphParams(odom_rot_sigma_from_loops=False)  # the final pass keeps the online noise model
    inc = build(odom, loops, same, incremental=True)
    incremental = inc.poses()
    batch = inc.optimize()
    # Online (Huber) and final (Cauchy) kernels weigh residuals differently, so the two optima
    # differ by decimetres, but iSAM2 has already removed the drift.
    assert np.abs(incremental[:, :3, 3] - batch[:, :3, 3]).max() < 0.3
    assert ate(incremental, gt) < 0.2 * ate(odom, gt) and ate(incremental, gt) < 2.0 * ate(batch, gt)
    np.testing.assert_allclose(inc.poses(), batch)
    # With false loops the convex online kernel bends the map; the final pass straightens it.
    inc = build(odom, loops + wrong, same, incremental=True)
    online = ate(inc.poses(), gt)
    assert ate(inc.optimize(), gt) < online


def test_a_new_keypose_starts_from_the_corrected_previous_one(scene) -> None:
    odom, loops = scene["odom"], scene["loops"]
    g = build(odom[:-1], loops[:-1])
    g.optimize()
    k = g.add_keypose(odom[-1])
    p = g.poses()
    np.testing.assert_allclose(p[k], p[k - 1] @ invert(odom[-2]) @ odom[-1], atol=1e-9)
    g.update()  # after optimize() iSAM2 restarts from the batch solution
    assert np.abs(g.poses()[:-1, :3, 3] - p[:-1, :3, 3]).max() < 0.01


def test_gnss_with_an_unknown_enu_frame_corrects_drift_and_finds_the_alignment(scene) -> None:
    gt, odom = scene["gt"], scene["odom"]
    rng = np.random.default_rng(5)
    t_enu_map = pose_matrix(np.array([120.0, -40.0, 3.0]), rpy_to_matrix(0, 0, np.radians(30.0)))
    sigma = np.array([0.1, 0.1, 0.2])
    g = PoseGraph(GraphParams(gnss=True))
    for k, o in enumerate(odom):
        g.add_keypose(o)
        if k % 3 == 0:
            enu = t_enu_map[:3, :3] @ gt[k, :3, 3] + t_enu_map[:3, 3] + rng.normal(0, sigma)
            if k == 60:
                enu += [15.0, -10.0, 0.0]  # one multipath outlier, for the Huber kernel
            g.add_gnss(k, enu, np.diag(sigma**2))
            if k == 0:
                assert g.gnss_alignment() is None and g.num_gnss == 0  # buffered: one fix
        g.update()
    assert g.num_gnss == len(range(0, len(odom), 3))
    est = g.optimize()
    assert ate(est, gt) < 0.25 * ate(odom, gt)
    found = g.gnss_alignment()
    err = invert(t_enu_map) @ found
    assert np.linalg.norm(found[:3, 3] - t_enu_map[:3, 3]) < 0.5
    assert np.degrees(2 * np.arcsin(np.linalg.norm(matrix_to_quat(err[:3, :3])[:3]))) < 2.5
    # In ENU, through the found alignment, the keyposes are where they truly are.
    in_enu = est[:, :3, 3] @ found[:3, :3].T + found[:3, 3]
    truth = gt[:, :3, 3] @ t_enu_map[:3, :3].T + t_enu_map[:3, 3]
    assert np.sqrt(np.mean(np.sum((in_enu - truth) ** 2, axis=1))) < 0.3


def test_gnss_factor_jacobians_match_numerical_derivatives() -> None:
    a = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, -0.2, 0.5), [3.0, 1.0, 2.0])
    x = gtsam.Pose3(gtsam.Rot3.RzRyRx(-0.3, 0.1, 1.2), [10.0, -4.0, 1.0])
    values = gtsam.Values()
    values.insert(ALIGN_KEY, a)
    values.insert(7, x)
    unit = gtsam.noiseModel.Unit.Create(3)
    f = gnss_position_factor(ALIGN_KEY, 7, np.array([1.0, 2.0, 3.0]), np.array([0.3, -0.2, 1.1]), unit)
    analytic, _ = f.linearize(values).jacobian()
    numeric = []
    for key, pose in ((ALIGN_KEY, a), (7, x)):
        for c in range(6):
            step = np.zeros(6)
            step[c] = 1e-6
            plus, minus = gtsam.Values(values), gtsam.Values(values)
            plus.update(key, pose.retract(step))
            minus.update(key, pose.retract(-step))
            numeric.append((f.unwhitenedError(plus) - f.unwhitenedError(minus)) / 2e-6)
    np.testing.assert_allclose(analytic, np.array(numeric).T, atol=1e-6)


def test_spread_interpolates_translation_linearly_and_rotation_by_slerp() -> None:
    # Two keyposes 4 m apart along x; scans every 0.5 m. Keypose 1 is corrected by +1 m in y and
    # 10 deg of yaw about itself; halfway the correction is half of each.
    scans = pose_matrix(np.c_[np.arange(0, 6.01, 0.5), np.zeros((13, 2))], np.tile(np.eye(3), (13, 1, 1)))
    owner = (np.arange(13) >= 8).astype(int)
    keys = scans[[0, 8]]
    opt = keys.copy()
    opt[1] = pose_matrix(np.array([4.0, 1.0, 0.0]), rpy_to_matrix(0, 0, np.radians(10.0)))
    out = spread_corrections(scans, owner, keys, opt)
    np.testing.assert_allclose(out[[0, 8]], opt, atol=1e-12)  # a scan at a keypose gets its pose
    corr = out @ invert(scans)
    halfway = corr[4]
    c1 = opt[1] @ invert(keys[1])
    np.testing.assert_allclose(halfway[:3, 3], 0.5 * c1[:3, 3], atol=1e-12)
    np.testing.assert_allclose(halfway[:3, :3], rpy_to_matrix(0, 0, np.radians(5.0)), atol=1e-12)
    np.testing.assert_allclose(corr[9:], np.broadcast_to(c1, (4, 4, 4)), atol=1e-12)  # after the last


def test_spread_has_no_jumps_at_sub_map_borders(scene) -> None:
    odom_keys, opt = scene["odom"], scene["clean"].poses()
    # Six scans per sub-map, the keypose first, spaced evenly along the odometry path.
    scans, owner = [], []
    for k in range(len(odom_keys) - 1):
        delta = invert(odom_keys[k]) @ odom_keys[k + 1]
        rotvec = gtsam.Rot3.Logmap(gtsam.Rot3(delta[:3, :3]))
        for t in np.arange(6) / 6.0:
            scans.append(odom_keys[k] @ pose_matrix(t * delta[:3, 3], gtsam.Rot3.Expmap(t * rotvec).matrix()))
            owner.append(k)
    scans, owner = np.array(scans + [odom_keys[-1]]), np.array(owner + [len(odom_keys) - 1])
    out = spread_corrections(scans, owner, odom_keys, opt)
    np.testing.assert_allclose(out[::6], opt, atol=1e-9)  # scans at keyposes get their poses

    def jumps(poses):  # how far the corrections of consecutive scans disagree, at the scan
        corr = poses @ invert(scans)
        p = np.c_[scans[1:, :3, 3], np.ones(len(scans) - 1)][..., None]
        return np.linalg.norm((corr[1:] @ p - corr[:-1] @ p)[:, :3, 0], axis=1)

    piecewise = opt[owner] @ invert(odom_keys[owner]) @ scans  # each scan its own keypose's correction
    assert jumps(out).max() < 0.25 * jumps(piecewise).max()
    assert jumps(out).max() < 0.05


def test_spread_with_zero_correction_changes_nothing(scene) -> None:
    odom = scene["odom"]
    scans = odom.repeat(3, axis=0) @ pose_matrix(np.array([0.4, 0.0, 0.0]), np.eye(3))
    owner = np.arange(len(odom)).repeat(3)
    np.testing.assert_allclose(spread_corrections(scans, owner, odom, odom), scans, atol=1e-12)


def test_g2o_export_has_every_keypose_and_edge_and_reads_back(scene, tmp_path) -> None:
    g = scene["clean"]
    path = tmp_path / "sub" / "graph.g2o"
    g.write_g2o(path)
    lines = path.read_text().splitlines()
    assert sum(line.startswith("VERTEX_SE3:QUAT") for line in lines) == g.num_keyposes
    assert sum(line.startswith("EDGE_SE3:QUAT") for line in lines) == g.num_keyposes - 1 + g.num_loops
    assert [p.name for p in path.parent.iterdir()] == ["graph.g2o"]  # no temporary left behind
    graph, values = gtsam.readG2o(str(path), True)
    assert graph.size() == g.num_keyposes - 1 + g.num_loops and values.size() == g.num_keyposes
    np.testing.assert_allclose([values.atPose3(k).matrix() for k in range(g.num_keyposes)], g.poses(), atol=1e-12)
    # The loop information comes back as it went in (rotation first, in GTSAM's order).
    last_loop = graph.at(graph.size() - 1)
    np.testing.assert_allclose(last_loop.noiseModel().information(), LOOP_INFO, rtol=1e-9)


def test_bad_input_is_a_clear_value_error() -> None:
    g = PoseGraph()
    g.add_keypose(np.eye(4))
    g.add_keypose(pose_matrix(np.array([3.0, 0, 0]), np.eye(3)))
    with pytest.raises(ValueError, match="keypose 5 does not exist"):
        g.add_loop(0, 5, np.eye(4), LOOP_INFO)
    with pytest.raises(ValueError, match="two different keyposes"):
        g.add_loop(1, 1, np.eye(4), LOOP_INFO)
    with pytest.raises(ValueError, match="not positive semi-definite"):
        g.add_loop(0, 1, np.eye(4), np.diag([1.0, 1, 1, 1, 1, -5]))
    with pytest.raises(ValueError, match="not symmetric"):
        g.add_loop(0, 1, np.eye(4), LOOP_INFO + np.triu(np.ones((6, 6)), 1) * 10)
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        g.add_loop(0, 1, bad, LOOP_INFO)
    with pytest.raises(ValueError, match="NaN"):
        g.add_keypose(bad)
    with pytest.raises(ValueError, match="not a rigid transform"):
        g.add_keypose(np.diag([2.0, 1, 1, 1]))
    with pytest.raises(ValueError, match="GNSS is off"):
        g.add_gnss(0, np.zeros(3), np.eye(3))
    assert g.num_keyposes == 2 and g.num_loops == 0  # nothing half-added


def test_a_rank_deficient_loop_information_is_accepted() -> None:
    # ICP along a featureless row: no information along the row (x) nor in yaw. GTSAM must not throw.
    g = PoseGraph()
    g.add_keypose(np.eye(4))
    g.add_keypose(pose_matrix(np.array([3.0, 0, 0]), np.eye(3)))
    g.add_loop(0, 1, pose_matrix(np.array([3.0, 0, 0]), np.eye(3)), np.diag([1e4, 1e4, 0.0, 0.0, 400.0, 400.0]))
    assert np.all(np.isfinite(g.optimize()))


def test_an_odometry_jump_is_corrected_where_it_happened() -> None:
    """Ten keyposes 3 m apart along a row; between keyposes 4 and 5 the odometry jumped 1 m and
    10 degrees, carrying every later pose along, and loops from 0 to 9 and 2 to 7 say where
    they truly are. Told of the jump, the graph turns the poses after it back as a block (the
    rows stay straight); not told, it bends every odometry step a little and stays off."""
    truth = [pose_matrix([3.0 * k, 0.0, 0.0], np.eye(3)) for k in range(10)]
    jump = pose_matrix([1.0, 0.0, 0.0], rpy_to_matrix(0.0, 0.0, np.radians(10.0)))
    odom = [t if k < 5 else truth[4] @ jump @ invert(truth[4]) @ t for k, t in enumerate(truth)]
    info = np.diag([1 / np.radians(0.5) ** 2] * 3 + [1 / 0.05**2] * 3)

    def solve(jump_m: float, jump_deg: float) -> np.ndarray:
        g = PoseGraph(GraphParams())
        for k, o in enumerate(odom):
            g.add_keypose(o, 0.0, *((jump_m, jump_deg) if k == 5 else (0.0, 0.0)))
        for i, j in ((0, 9), (2, 7)):
            g.add_loop(i, j, invert(truth[i]) @ truth[j], info)
        poses = g.optimize()
        return np.array([np.linalg.norm(p[:3, 3] - t[:3, 3]) for p, t in zip(poses, truth)])

    told, untold = solve(1.0, 10.0), solve(0.0, 0.0)
    assert told.max() < 0.1, told
    assert untold.max() > 0.3, untold
    with pytest.raises(ValueError, match="jump_deg"):
        PoseGraph(GraphParams()).add_keypose(np.eye(4), 0.0, 0.0, float("nan"))
