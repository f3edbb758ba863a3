"""Loop verification: recovers real and simulated loops from poor guesses, rejects false and
degenerate ones, and hands the pose graph an information matrix in GTSAM's order and frame."""

from __future__ import annotations

import re

import numpy as np
import pytest
import small_gicp

from slam_pr.config_io import load_model
from slam_pr.errors import ConfigError
from slam_pr.geometry import invert, transform_points
from slam_pr.mapping.verification import VerificationParams, prepare, verify

# The suite runs on shared cores, where libgomp's spin-waiting makes two threads several times
# slower than one; results do not depend on the thread count.
PARAMS = VerificationParams(num_threads=1)


def rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    out = np.eye(4)
    out[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return out


def moved(T: np.ndarray, translation, yaw_deg: float) -> np.ndarray:
    """T followed by a yaw and a translation, both in T's target frame."""
    delta = rot_z(yaw_deg)
    delta[:3, 3] = translation
    return delta @ T


def pose_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) between two poses."""
    d = invert(a) @ b
    cos = np.clip((np.trace(d[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(np.arccos(cos)))


def translational_information(info: np.ndarray) -> np.ndarray:
    """The information on translation with rotation marginalised out (rotation first)."""
    return info[3:, 3:] - info[3:, :3] @ np.linalg.inv(info[:3, :3]) @ info[:3, 3:]


# -- real data ----------------------------------------------------------------------------

@pytest.mark.parametrize("translation, yaw, hypothesis", [((1.2, -0.9, 0.0), 8.0, 0), ((0.5, 0.5, 0.0), 180.0, 4)])
def test_real_pair_is_recovered_from_a_poor_or_reversed_guess(hdl32, translation, yaw, hypothesis):
    """1.5 m and 8° off, the guess itself converges; turned by 180°, the opposite yaw start wins.
    Either way the reference comes back within 5 cm and 0.5°."""
    target, source, reference = hdl32
    v = verify(target, source, moved(reference, translation, yaw), PARAMS)
    assert v.accepted, v.reason
    assert v.reason == "accepted"
    assert v.hypothesis == hypothesis
    dt, dr = pose_error(reference, v.T_target_source)
    assert dt < 0.05 and dr < 0.5, (dt, dr)
    assert 0.6 < v.overlap <= 1.0 and v.fitness == v.overlap
    assert 0.0 < v.rmse < PARAMS.max_rmse
    assert v.degeneracy > PARAMS.min_degeneracy  # a street: constrained every way
    assert v.seconds > 0.0


# -- simulated orchard --------------------------------------------------------------------

@pytest.fixture(scope="module")
def orchard():
    """Three sweeps of the small orchard: a revisit in the other direction and a far place."""
    from slam_pr.sim.sequence import START_NS, Simulation
    from tests.conftest import small_config

    sim = Simulation(small_config())
    xy, heading = sim.poses[:, :2, 3], np.degrees(np.arctan2(sim.poses[:, 1, 0], sim.poses[:, 0, 0]))
    gap = np.linalg.norm(xy[:, None] - xy[None], axis=2)
    turned = np.abs((heading[:, None] - heading[None] + 180.0) % 360.0 - 180.0) > 170.0
    i, j = np.unravel_index(np.argmin(np.where(turned, gap, np.inf)), gap.shape)
    same_way = np.abs((heading - heading[i] + 180.0) % 360.0 - 180.0) < 10.0
    far = int(np.argmax(np.where(same_way, gap[i], -1.0)))
    assert gap[i, j] < 1.5 and gap[i, far] > 15.0
    clouds = {k: sim.lidar.sweep(sim.trajectory, int(k), START_NS).deskewed()[:, :3] for k in (i, j, far)}
    return sim.poses, clouds, int(i), int(j), far


def test_opposite_direction_revisit_is_recovered(orchard):
    """Two sweeps of one place driven both ways, from a guess 2.5 m off along the row and 3° off
    in yaw: the ground truth comes back within 0.2 m and 1°, and the loop is accepted. (The
    registration moved the guess by more than ``ambiguity_m``, but the guess registered on its
    own does not fit: drift corrected is not an ambiguity.)"""
    poses, clouds, i, j, _ = orchard
    truth = invert(poses[i]) @ poses[j]
    along_row = poses[i][:3, :3].T @ np.array([1.0, 0.0, 0.0])  # world x, in the target frame
    v = verify(clouds[i], clouds[j], moved(truth, 2.5 * along_row, 3.0), PARAMS)
    assert v.accepted, v.reason
    dt, dr = pose_error(truth, v.T_target_source)
    assert dt < 0.2 and dr < 1.0, (dt, dr)
    assert v.overlap > 0.6


def test_a_correction_beyond_the_limit_is_rejected(orchard):
    """The registration may move the source origin at most max_correction from the guess."""
    poses, clouds, i, j, _ = orchard
    truth = invert(poses[i]) @ poses[j]
    params = PARAMS.model_copy(update={"max_correction": 1.0})
    v = verify(clouds[i], clouds[j], moved(truth, (1.5, 1.5, 0.0), 0.0), params)
    assert pose_error(truth, v.T_target_source)[0] < 0.2  # registered, but too far from the guess
    assert not v.accepted and v.reason == "correction 2.1 m > 1.0 m" and v.failed == ("correction",)


def test_different_places_are_not_a_loop(orchard):
    """Two places 15+ m apart, claimed to be one: the registration snaps to the look-alike rows,
    but too few points match closely, so the loop is rejected and the reason says why."""
    _, clouds, i, _, far = orchard
    v = verify(clouds[i], clouds[far], np.eye(4), PARAMS)
    assert not v.accepted
    assert "overlap" in v.reason and v.overlap < PARAMS.min_overlap and "overlap" in v.failed


def test_the_thread_count_does_not_change_the_verdicts_or_the_pose(orchard):
    """slam-pr verifies on two threads by default (the odometry waits meanwhile), the suite on
    one: both accept the revisit driven the other way and reject the far place, and register the
    revisit to poses a fraction of a loop's error apart (their sums run in another order)."""
    poses, clouds, i, j, far = orchard
    truth = invert(poses[i]) @ poses[j]
    guess = moved(truth, (1.0, -0.5, 0.0), 3.0)
    assert VerificationParams().num_threads == 2
    one, two = (verify(clouds[i], clouds[j], guess, PARAMS.model_copy(update={"num_threads": n})) for n in (1, 2))
    assert one.accepted and two.accepted, (one.reason, two.reason)
    assert one.hypothesis == two.hypothesis
    dt, dr = pose_error(one.T_target_source, two.T_target_source)
    assert dt < 0.005 and dr < 0.05, (dt, dr)  # a loop's error is 2 cm (median)
    assert two.overlap == pytest.approx(one.overlap, abs=0.01)
    one, two = (verify(clouds[i], clouds[far], np.eye(4), PARAMS.model_copy(update={"num_threads": n})) for n in (1, 2))
    assert not one.accepted and not two.accepted and one.failed == two.failed


# -- synthetic geometry -------------------------------------------------------------------

def corridor(rng: np.random.Generator, T_world_frame: np.ndarray, n: int = 40_000) -> np.ndarray:
    """Two noisy walls 3.5 m apart and the ground between, along world x, nothing else; seen
    from a frame at T_world_frame and cropped to 25 m around it."""
    x = rng.uniform(-40.0, 40.0, n)
    kind = rng.integers(0, 3, n)
    y = np.where(kind == 0, rng.uniform(-1.75, 1.75, n), np.where(kind == 1, -1.75, 1.75))
    z = np.where(kind == 0, 0.0, rng.uniform(0.0, 3.0, n))
    world = np.stack([x, y, z], axis=1) + rng.normal(0.0, 0.02, (n, 3))
    local = transform_points(invert(T_world_frame), world)
    return local[np.linalg.norm(local, axis=1) < 25.0]


@pytest.mark.parametrize("yaw", [0.0, 90.0])
def test_corridor_is_rejected_as_degenerate_along_its_axis(yaw):
    """Nothing fixes a shift along the corridor: the loop is rejected as degenerate, and the
    reason names the corridor's axis (target x)."""
    rng = np.random.default_rng(3)
    truth = moved(rot_z(yaw), (0.4, 0.1, 0.0), 0.0)
    v = verify(corridor(rng, np.eye(4)), corridor(rng, truth), moved(truth, (1.0, 0.0, 0.0), 0.0), PARAMS)
    assert not v.accepted
    assert v.degeneracy < PARAMS.reject_degeneracy
    assert "degenerate along (1.00, 0.00, 0.00) of the target frame" in v.reason, v.reason


@pytest.mark.parametrize("yaw, weak, strong", [(0.0, 0, 1), (90.0, 1, 0)])
def test_corridor_information_along_the_axis_is_down_weighted_in_the_source_frame(yaw, weak, strong):
    """With rejection off (as degenerate, and as ambiguous: in a featureless corridor the guess
    fits wherever it lands), the loop is accepted but its information along the corridor is at
    least 100x below that across it. The information is in the source frame (GTSAM's tangent of
    T_target_source): with the source turned by 90°, the weak axis is the source's y."""
    rng = np.random.default_rng(4)
    truth = moved(rot_z(yaw), (0.4, 0.1, 0.0), 0.0)
    params = PARAMS.model_copy(update={"reject_degeneracy": 0.0, "ambiguity_m": 50.0})
    v = verify(corridor(rng, np.eye(4)), corridor(rng, truth), moved(truth, (1.0, 0.0, 0.0), 0.0), params)
    assert v.accepted, v.reason
    _, dr = pose_error(truth, v.T_target_source)
    assert abs(truth[1, 3] - v.T_target_source[1, 3]) < 0.05 and dr < 0.5  # across and turning: fixed
    info = translational_information(v.information)
    assert info[weak, weak] * 100.0 < info[strong, strong]


def room(rng: np.random.Generator, n: int = 60_000) -> tuple[np.ndarray, np.ndarray]:
    """Points (1 cm noise, uniform per area) on the floor and walls of a 10 x 8 m room, and each
    point's plane normal. Axis-aligned: small_gicp's PLANE_ICP weights each axis of the residual
    by the normal's component, which is point-to-plane only for normals along an axis."""
    planes = [  # (origin, u, v, extent u, extent v)
        ((-5, -4, 0), (1, 0, 0), (0, 1, 0), 10, 8),
        ((-5, -4, 0), (0, 1, 0), (0, 0, 1), 8, 3),
        ((5, -4, 0), (0, 1, 0), (0, 0, 1), 8, 3),
        ((-5, -4, 0), (1, 0, 0), (0, 0, 1), 10, 3),
        ((-5, 4, 0), (1, 0, 0), (0, 0, 1), 10, 3),
    ]
    area = np.array([eu * ev for *_, eu, ev in planes], float)
    which = rng.choice(len(planes), n, p=area / area.sum())
    points, normals = np.empty((n, 3)), np.empty((n, 3))
    for k, (origin, u, v, eu, ev) in enumerate(planes):
        m = which == k
        u, v = np.array(u, float), np.array(v, float)
        normal = np.cross(u, v)
        s, t = rng.uniform(0, eu, m.sum()), rng.uniform(0, ev, m.sum())
        points[m] = np.array(origin, float) + s[:, None] * u + t[:, None] * v + rng.normal(0, 0.01, (m.sum(), 1)) * normal
        normals[m] = normal
    return points, normals


def test_information_is_rotation_first_in_the_source_tangent_space():
    """For point-to-plane ICP, the information's shape must be sum J^T J with the residual
    n . (T Exp(xi) p - q), xi = (rotation, translation): J = (p x m, m), m = R^T n. A room, where
    rotation information dwarfs translation, tells that apart from translation-first or from a
    target-frame tangent. The matrix is also symmetric positive semi-definite."""
    rng = np.random.default_rng(5)
    world, _ = room(rng)
    truth = moved(rot_z(30.0), (2.0, -1.5, 0.2), 0.0)
    src, normals = room(rng)
    source = transform_points(invert(truth), src)
    no_cap = {"min_sigma_rotation": 1e-6, "min_sigma_translation": 1e-6}
    params = PARAMS.model_copy(update={"method": "plane", "yaw_hypotheses": 1, **no_cap})
    v = verify(world, source, moved(truth, (0.2, 0.1, 0.0), 2.0), params)
    assert v.accepted, v.reason
    info = v.information
    assert info.shape == (6, 6) and np.allclose(info, info.T)
    assert np.linalg.eigvalsh(info).min() >= -1e-9 * np.abs(info).max()

    # The fine stage's source points (voxel centroids: denser on planes oblique to the grid),
    # each with the normal of the plane its nearest raw point lies on.
    points = small_gicp.voxelgrid_sampling(source, params.fine_voxel, 1).points()[:, :3]
    nearest, _ = small_gicp.KdTree(source).batch_nearest_neighbor_search(points)
    m = normals[np.asarray(nearest)] @ truth[:3, :3]  # R^T n, row-wise
    J = np.concatenate([np.cross(points, m), m], axis=1)
    expected = J.T @ J

    def shape_error(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.linalg.norm(a / np.linalg.norm(a) - b / np.linalg.norm(b)))

    swap = np.roll(np.eye(6), 3, axis=0)  # translation first
    Ad = np.eye(6)  # target-frame tangent: xi_target = Ad(T) xi_source
    Ad[:3, :3] = Ad[3:, 3:] = truth[:3, :3]
    x, y, z = truth[:3, 3]
    Ad[3:, :3] = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]]) @ truth[:3, :3]
    target_frame = np.linalg.inv(Ad).T @ expected @ np.linalg.inv(Ad)
    assert shape_error(info, expected) < 0.05
    assert shape_error(info, swap @ expected @ swap.T) > 0.5
    assert shape_error(info, target_frame) > 0.2
    assert np.trace(info[:3, :3]) > 5.0 * np.trace(info[3:, 3:])


# -- inputs and settings ------------------------------------------------------------------

def test_clouds_prepared_once_verify_as_the_points_do(orchard):
    """A sub-map prepared once (downsampled, kd-trees, covariances) serves every loop it takes
    part in: verifying the prepared clouds gives exactly what the points give, in either role.
    A cloud prepared with other settings is refused, not registered at the wrong scale."""
    poses, clouds, i, j, far = orchard
    truth = invert(poses[i]) @ poses[j]
    prepared = {k: prepare(c, PARAMS) for k, c in clouds.items()}
    for a, b, guess in ((i, j, moved(truth, [1.0, 0.5, 0.0], 3.0)), (j, i, invert(truth)), (i, far, np.eye(4))):
        raw, ready = verify(clouds[a], clouds[b], guess, PARAMS), verify(prepared[a], prepared[b], guess, PARAMS)
        assert (ready.accepted, ready.reason) == (raw.accepted, raw.reason)
        assert np.array_equal(ready.T_target_source, raw.T_target_source)
        assert np.array_equal(ready.information, raw.information) and ready.overlap == raw.overlap
    coarse = PARAMS.model_copy(update={"fine_voxel": 0.5})
    with pytest.raises(ValueError, match=r"target was prepared with other settings: .* \(0.25, 0.75, 2.0, 10, 100\)"):
        verify(prepared[i], clouds[j], truth, coarse)
    with pytest.raises(ValueError, match="source was prepared with other settings"):
        verify(clouds[i], prepared[j], truth, PARAMS.model_copy(update={"num_neighbors": 20}))


def test_non_finite_or_misshapen_points_raise():
    """NaNs and wrong shapes are the caller's bug: a ValueError that names the problem."""
    good = np.random.default_rng(6).uniform(-10, 10, (5000, 3))
    bad = good.copy()
    bad[7, 1] = np.nan
    with pytest.raises(ValueError, match="source has 1 non-finite"):
        verify(good, bad, np.eye(4), PARAMS)
    with pytest.raises(ValueError, match=r"target must be an \(N, 3\) array"):
        verify(good[:, :2], good, np.eye(4), PARAMS)
    with pytest.raises(ValueError, match="init_T_target_source"):
        verify(good, good, np.eye(3), PARAMS)


def test_too_few_points_is_a_rejection_not_an_error():
    """A sparse sub-map is a loop that cannot be verified: rejected, with the count."""
    rng = np.random.default_rng(7)
    cloud = rng.uniform(-10, 10, (5000, 3))
    v = verify(cloud, cloud[:40], np.eye(4), PARAMS)
    assert not v.accepted and v.reason == "source has 40 points < 100" and v.failed == ("points",)
    assert np.array_equal(v.T_target_source, np.eye(4)) and not v.information.any()
    clump = rng.uniform(0.0, 0.1, (5000, 3))  # many points, one voxel
    v = verify(clump, cloud, np.eye(4), PARAMS)
    assert not v.accepted and re.fullmatch(r"target has \d points after 0.25 m downsampling < 100", v.reason)
    for target, source, raw in ((cloud, cloud[:40], "source has 40 points < 100"), (clump, cloud, v.reason)):
        ready = verify(prepare(target, PARAMS), prepare(source, PARAMS), np.eye(4), PARAMS)  # the same, prepared
        assert not ready.accepted and ready.reason == raw and ready.failed == ("points",)


def test_settings_are_strict_and_ordered():
    """Unknown keys and contradictory thresholds are configuration errors."""
    with pytest.raises(ConfigError, match="nope"):
        load_model(VerificationParams, {"nope": 1})
    with pytest.raises(ConfigError, match="reject_degeneracy"):
        load_model(VerificationParams, {"reject_degeneracy": 0.2, "min_degeneracy": 0.1})
    with pytest.raises(ConfigError, match="voxels"):
        load_model(VerificationParams, {"fine_voxel": 1.0})


def test_a_turn_beyond_the_odometry_drift_is_rejected_when_the_path_is_known() -> None:
    """A cloud registered from a guess 8 degrees off is correct, but after 50 m of path an
    odometry has not lost 8 degrees of heading: with the path given, the loop is refused."""
    rng = np.random.default_rng(3)
    room = np.concatenate([
        np.column_stack([rng.uniform(-15, 15, 4000), np.full(4000, 6.0), rng.uniform(0, 3, 4000)]),
        np.column_stack([np.full(4000, 12.0), rng.uniform(-6, 6, 4000), rng.uniform(0, 3, 4000)]),
        np.column_stack([rng.uniform(-15, 15, 4000), rng.uniform(-6, 6, 4000), np.zeros(4000)]),
        np.column_stack([rng.uniform(-3, 3, 3000), np.full(3000, -6.0), rng.uniform(0, 3, 3000)]),
    ])
    guess = np.eye(4)
    c, s_ = np.cos(np.radians(8)), np.sin(np.radians(8))
    guess[:2, :2] = [[c, -s_], [s_, c]]
    p = VerificationParams(num_threads=1)
    free = verify(room, room, guess, p)
    assert free.accepted and abs(free.T_target_source[:3, :3] - np.eye(3)).max() < 0.01
    gated = verify(room, room, guess, p, path_distance=50.0)
    assert not gated.accepted and "turn" in gated.reason
    assert verify(room, room, guess, p, path_distance=400.0).accepted  # 3 + 0.02 * 400 = 11 deg


def glasshouse_row(rng: np.random.Generator) -> np.ndarray:
    """A glasshouse path, 120 m along world x: floor, two plant walls 3.2 m apart, and a truss
    every 4 m (two columns and a cross beam), so that it looks the same shifted by 4 m."""
    n = 40_000
    parts = [np.column_stack([rng.uniform(-60, 60, n), rng.uniform(-1.6, 1.6, n), np.zeros(n)])]
    for y in (-1.6, 1.6):
        parts.append(np.column_stack([rng.uniform(-60, 60, n), y + rng.normal(0, 0.05, n), rng.uniform(0, 3, n)]))
    for x in np.arange(-60.0, 60.0, 4.0):
        for y in (-2.4, 2.4):
            parts.append(np.column_stack([x + rng.normal(0, 0.05, 300), y + rng.normal(0, 0.05, 300),
                                          rng.uniform(0, 4, 300)]))
        parts.append(np.column_stack([x + rng.normal(0, 0.05, 400), rng.uniform(-2.4, 2.4, 400),
                                      4 + rng.normal(0, 0.05, 400)]))
    points = np.concatenate(parts)
    return points + rng.normal(0, 0.01, points.shape)


def glasshouse_sub_maps(apart: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two sub-maps of :func:`glasshouse_row`, keyposes ``apart`` metres along it, each cropped to
    10 m around its keypose: (target, source, T_target_source)."""
    world = glasshouse_row(np.random.default_rng(0))
    truth = np.eye(4)
    truth[0, 3] = apart
    source = transform_points(invert(truth), world)
    return world[np.linalg.norm(world[:, :2], axis=1) < 10.0], source[np.linalg.norm(source[:, :2], axis=1) < 10.0], truth


def test_sub_maps_that_fit_in_two_places_are_rejected_as_ambiguous() -> None:
    """Two sub-maps 6 m apart along a glasshouse path, cropped to 10 m around each keypose, from
    the true guess: the coarse stage pulls them onto each other and snaps one truss (4 m) off,
    where they overlap more than at the truth. Registered on its own, the guess fits too, so the
    loop is rejected as ambiguous; with the check off the false loop would be accepted."""
    target, source, truth = glasshouse_sub_maps(6.0)
    unchecked = verify(target, source, truth, PARAMS.model_copy(update={"ambiguity_m": 50.0}))
    assert unchecked.accepted, unchecked.reason  # the trap: a false loop one truss off
    assert abs(pose_error(truth, unchecked.T_target_source)[0] - 4.0) < 0.1
    v = verify(target, source, truth, PARAMS)
    assert not v.accepted and v.failed == ("ambiguous",)
    assert re.fullmatch(r"ambiguous: the guess registered on its own fits 4\.0 m away \(overlap 0\.\d\d against 0\.\d\d\)",
                        v.reason), v.reason


def test_a_drifted_guess_within_half_a_truss_period_is_a_correction_not_an_ambiguity() -> None:
    """Two sub-maps 0.5 m apart on the same glasshouse path, from a guess 1.5 m off along it:
    registered on its own the guess comes back to the truth, not to the next truss, so the loop
    is accepted and right. (From 2.5 m off, past half the 4 m period, it would fit a truss away:
    docs/mapping.md, stage 5.)"""
    target, source, truth = glasshouse_sub_maps(0.5)
    v = verify(target, source, moved(truth, (1.5, 0.0, 0.0), 0.0), PARAMS)
    assert v.accepted, v.reason
    assert pose_error(truth, v.T_target_source)[0] < 0.05
