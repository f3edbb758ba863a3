"""Loop verification: register two sub-maps from a rough guess and decide whether the loop is real.

:func:`verify` aligns the query sub-map (source) to the matched one (target), both (N, 3) clouds in
their own keypose frames, from the odometry's relative pose, which may be metres off. Each cloud
is downsampled once per resolution, with its covariances, normals and KdTree.

1. Coarse: GICP at ``coarse_voxel`` (2 m) with a wide correspondence distance (6 m), whose basin
   takes in metres of drift, even across a row, from ``yaw_hypotheses`` starts: the guess turned
   about the source's z by ``360° h / yaw_hypotheses`` (h = 0 is the guess itself). Orchard
   revisits usually drive the row the other way, and an odometry without a good yaw leaves a local
   registration in the wrong basin. Each result is scored by the fraction of ``mid_voxel`` source
   points with a target point within ``mid_voxel``; a turned start must beat the guess by
   ``hypothesis_margin``, because rows look alike both ways.
2. The winner is registered again at ``coarse_voxel``, then at ``mid_voxel``.
3. Fine: GICP, or small_gicp's point-to-plane ICP (``PLANE_ICP``, whose residual is the
   point-to-point one weighted axis by axis by the target normal), at ``fine_voxel``.

What comes back (:class:`Verification`):

* ``overlap``: fraction of the fine source points with a target point within ``inlier_distance``
  after the fine stage (``fitness`` is the same number: Open3D's convention). The distance is
  about the fine voxel: a neighbouring row or another stretch of the same row, onto which a false
  loop snaps, matches well at half a metre but not at a quarter.
* ``rmse``: RMS distance of those inliers to their nearest target points, metres.
* ``information``: 6x6, rotation first, in the tangent space of GTSAM's
  ``BetweenFactorPose3(target, source, T_target_source)``: a perturbation
  ``T_target_source @ Exp(xi)``, so in the source frame. small_gicp's Hessian ``H`` is in that
  space and order already (its optimiser updates ``T @ Exp([omega, v])``), but it sums over
  thousands of correlated correspondences in the units of the residual model. So ``H`` is divided
  by the a-posteriori variance factor ``k^2 = 2 E / (m n)`` (``E`` the final error, ``n`` the
  inliers, ``m`` the residual's dimensions: 3 for GICP, 1 point-to-plane) and by ``n``, and
  multiplied by ``effective_points``: the loop counts as that many independent points with the
  observed spread. Where it would then claim a standard deviation below
  ``min_sigma_translation`` or ``min_sigma_rotation``, it is scaled down as a whole.
* ``degeneracy``: ``lambda_min / lambda_max`` of the translational information with rotation
  marginalised out (Schur complement). Along an orchard row it is small: the scene looks the same
  shifted along it. GICP's regularised covariances keep about 1/1000 of the weight in a surface's
  plane, so a featureless corridor scores about 0.005, not 0. Below ``reject_degeneracy`` the loop
  is rejected; below ``min_degeneracy`` each weak eigen-direction keeps the fraction
  ``(ratio / min_degeneracy)^2`` of its information, so the pose graph takes the loop across the
  row and hardly along it.

Ambiguity: where the registration moved the source origin more than ``ambiguity_m`` from the
guess, the guess is also registered on its own (middle and fine stages from it). If that ends
more than ``ambiguity_m`` from the winner and fits as well as a loop must (overlap and RMSE),
the two sub-maps fit in two places: rows whose plants, posts or trusses repeat along them, and a
coarse stage whose wide correspondences pull partly overlapping sub-maps onto each other.
Measured in the simulated greenhouse (OS-64, ground thinned in the odometry): two sub-maps 9.9 m
apart registered 5.9 m apart at overlap 0.83, where the odometry's guess, 2 cm from the truth,
fits at 0.71. Overlap alone cannot choose, so such a loop is rejected. The check runs only for a
loop that passes every other test.

A loop is accepted unless it is degenerate, the overlap is below ``min_overlap``, the RMSE above
``max_rmse``, the source origin moved more than ``max_correction`` from the guess, it is
ambiguous, or (given the path between the keyposes) it turned the guess by more than the
odometry can have drifted; ``reason`` lists every failed test, and ``failed`` names them
(:data:`TESTS`).

small_gicp runs on OpenMP: on cores busy with other processes, libgomp's spin-waiting makes two
threads several times slower than one unless ``OMP_WAIT_POLICY=passive``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import small_gicp
from pydantic import Field, model_validator

from slam_pr.config_io import StrictModel
from slam_pr.geometry import rotation_angle_deg, turn_z


#: The tests a loop can fail, as :attr:`Verification.failed` names them.
TESTS = ("points", "correspondences", "degenerate", "overlap", "rmse", "correction", "turn", "ambiguous")


class VerificationParams(StrictModel):
    """Settings of :func:`verify`."""

    coarse_voxel: float = Field(2.0, gt=0.1, le=10.0, description="m, voxel of the yaw-hypothesis stage")
    coarse_max_correspondence: float = Field(6.0, gt=0.0, le=50.0, description="m, coarse correspondence distance")
    mid_voxel: float = Field(0.75, gt=0.05, le=5.0, description="m, voxel of the middle stage and of scoring the hypotheses")
    mid_max_correspondence: float = Field(2.0, gt=0.0, le=20.0, description="m, correspondence distance of the middle stage")
    fine_voxel: float = Field(0.25, gt=0.02, le=2.0, description="m, voxel of the fine stage, the overlap and the RMSE")
    fine_max_correspondence: float = Field(0.6, gt=0.0, le=5.0, description="m, correspondence distance of the fine stage")
    method: Literal["gicp", "plane"] = Field("gicp", description="fine stage: small_gicp GICP or point-to-plane ICP")
    num_neighbors: int = Field(10, ge=5, le=50, description="points per covariance and normal estimate")
    yaw_hypotheses: int = Field(8, ge=1, le=72, description="coarse starts spread over 360° of yaw; 1 = the guess only")
    hypothesis_margin: float = Field(0.05, ge=0.0, le=1.0, description="scored fraction by which a turned start must win")
    coarse_iterations: int = Field(8, ge=1, le=500, description="iterations per yaw start")
    max_iterations: int = Field(30, ge=1, le=500, description="iterations of each registration of the winner")
    min_points: int = Field(100, ge=10, description="points each cloud needs, before and after fine downsampling")
    inlier_distance: float = Field(0.25, gt=0.0, le=5.0, description="m, an inlier's largest final distance")
    min_overlap: float = Field(0.5, ge=0.0, le=1.0, description="fraction of source points that must be inliers")
    max_rmse: float = Field(0.15, gt=0.0, le=5.0, description="m, largest RMS distance of the inliers")
    max_correction: float = Field(10.0, gt=0.0, description="m, largest move of the source origin from the guess")
    rotation_floor: float = Field(3.0, gt=0.0, le=180.0, description="deg, heading correction always allowed")
    rotation_drift: float = Field(
        0.02, ge=0.0, le=10.0, description="deg per m of path between the two keyposes, allowed on top of the floor"
    )
    ambiguity_m: float = Field(
        0.5, gt=0.0, le=50.0, description="m, a registration moving the guess further than this is checked against the "
                                          "guess registered on its own: if that fits too, elsewhere, the loop is rejected",
    )
    min_degeneracy: float = Field(0.05, ge=0.0, le=1.0, description="λmin/λmax below this: weak directions down-weighted")
    reject_degeneracy: float = Field(0.01, ge=0.0, le=1.0, description="λmin/λmax below this: the loop is rejected")
    effective_points: float = Field(50.0, gt=0.0, description="independent points the loop's information is worth")
    min_sigma_translation: float = Field(0.01, gt=0.0, description="m, least translational standard deviation claimed")
    min_sigma_rotation: float = Field(
        0.5, gt=0.0, description="deg, least rotational standard deviation claimed (loops between sub-maps of "
                                 "headland turns were measured 0.4-1.4 deg off where the Hessian claimed 0.1)",
    )
    num_threads: int = Field(
        2, ge=1, le=256, description="threads of small_gicp: the odometry waits while loops are verified, so its cores "
                                     "are free (two took a third off verifying, 2026-12-25). More than one sums in a "
                                     "varying order, so loops vary by < 1 mm from run to run; 1 repeats them to the bit",
    )

    @model_validator(mode="after")
    def _ordered(self) -> VerificationParams:
        if self.reject_degeneracy > self.min_degeneracy:
            raise ValueError(f"reject_degeneracy {self.reject_degeneracy} > min_degeneracy {self.min_degeneracy}")
        if not self.fine_voxel <= self.mid_voxel <= self.coarse_voxel:
            voxels = f"{self.fine_voxel}, {self.mid_voxel}, {self.coarse_voxel}"
            raise ValueError(f"voxels must grow fine <= mid <= coarse, got {voxels}")
        return self


@dataclass
class Verification:
    """The outcome of :func:`verify` (the module docstring defines each number)."""

    accepted: bool
    reason: str  # "accepted", or every failed test, "; "-separated
    failed: tuple[str, ...] = ()  # the names of the failed tests (TESTS), in the order of ``reason``
    T_target_source: np.ndarray = field(default_factory=lambda: np.eye(4))  # (4, 4); the guess if unregistered
    rmse: float = float("nan")  # m
    overlap: float = 0.0  # 0..1
    fitness: float = 0.0  # = overlap
    information: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))  # rotation first
    degeneracy: float = 0.0  # lambda_min / lambda_max of the translational information
    hypothesis: int = 0  # winning yaw start; 0 = the guess
    seconds: float = 0.0


@dataclass
class _Cloud:
    cloud: small_gicp.PointCloud
    tree: small_gicp.KdTree

    @classmethod
    def of(cls, points: np.ndarray, voxel: float, p: VerificationParams) -> _Cloud:
        cloud = small_gicp.voxelgrid_sampling(points, voxel, p.num_threads)
        tree = small_gicp.KdTree(cloud, p.num_threads)
        small_gicp.estimate_normals_covariances(cloud, tree, p.num_neighbors, p.num_threads)
        return cls(cloud, tree)

    def points(self) -> np.ndarray:
        return self.cloud.points()[:, :3]


@dataclass(frozen=True)
class Prepared:
    """A cloud as :func:`verify` registers it (:func:`prepare`): downsampled at the fine, mid and
    coarse voxels, each with its kd-tree and GICP covariances; the coarser ones are None where
    too few points are left for a loop. About half of a verification is this preparation, and a
    query verifies several candidates with the same cloud, so the loop closure prepares it once."""

    points: int  # before downsampling
    settings: tuple  # what made it: the three voxels, the covariances' neighbours, the least points
    fine: _Cloud | None
    mid: _Cloud | None
    coarse: _Cloud | None


def prepare(points: np.ndarray, params: VerificationParams = VerificationParams(), name: str = "points") -> Prepared:
    """``points`` (N, 3) prepared for :func:`verify` with ``params``' voxels. Raises ValueError for
    a wrong shape or non-finite values (naming the cloud ``name``)."""
    p = params
    points = _check(points, name)
    settings = _preparation(p)
    if len(points) < p.min_points:
        return Prepared(len(points), settings, None, None, None)
    fine = _Cloud.of(points, p.fine_voxel, p)
    if fine.cloud.size() < p.min_points:
        return Prepared(len(points), settings, fine, None, None)
    mid = _Cloud.of(fine.points(), p.mid_voxel, p)
    return Prepared(len(points), settings, fine, mid, _Cloud.of(mid.points(), p.coarse_voxel, p))


def _preparation(p: VerificationParams) -> tuple:
    return p.fine_voxel, p.mid_voxel, p.coarse_voxel, p.num_neighbors, p.min_points


def _check(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array of points, got shape {points.shape}")
    points = points.astype(np.float64, copy=False)
    bad = int((~np.isfinite(points).all(axis=1)).sum())
    if bad:
        raise ValueError(f"{name} has {bad} non-finite (NaN or inf) points")
    return points


def _distances(target: _Cloud, source: _Cloud, T: np.ndarray, threads: int) -> np.ndarray:
    """Distance of each source point, moved by T, to its nearest target point."""
    _, sq = target.tree.batch_nearest_neighbor_search(source.points() @ T[:3, :3].T + T[:3, 3], threads)
    return np.sqrt(np.asarray(sq, dtype=np.float64))


def _fit(target: _Cloud, source: _Cloud, T: np.ndarray, p: VerificationParams) -> tuple[float, float]:
    """Overlap (fraction of source points within ``inlier_distance`` of the target) and RMSE of
    those inliers, with the source moved by T."""
    d = _distances(target, source, T, p.num_threads)
    inliers = d[d < p.inlier_distance]
    return len(inliers) / len(d), float(np.sqrt(np.mean(inliers**2))) if len(inliers) else float("nan")


def _align(target: _Cloud, source: _Cloud, init: np.ndarray, distance: float, iterations: int,
           p: VerificationParams, kind: str = "GICP") -> small_gicp.RegistrationResult:
    return small_gicp.align(
        target.cloud, source.cloud, target.tree, init, registration_type=kind,
        max_correspondence_distance=distance, num_threads=p.num_threads, max_iterations=iterations,
    )


def _information(result: small_gicp.RegistrationResult, p: VerificationParams) -> tuple[np.ndarray, float, np.ndarray]:
    """The loop's information (see the module docstring), its degeneracy ratio and its weakest
    translation direction (source frame)."""
    weak = np.array([1.0, 0.0, 0.0])
    if result.num_inliers < 6 or result.error <= 0.0:
        return np.zeros((6, 6)), 0.0, weak
    dims = 3 if p.method == "gicp" else 1
    info = np.asarray(result.H, dtype=np.float64) * (dims * p.effective_points / (2.0 * result.error))
    rot, trans = slice(0, 3), slice(3, 6)

    def marginal(keep: slice, out: slice) -> np.ndarray:
        return info[keep, keep] - info[keep, out] @ np.linalg.pinv(info[out, out]) @ info[out, keep]

    excess = max(np.linalg.eigvalsh(marginal(trans, rot))[-1] * p.min_sigma_translation**2,
                 np.linalg.eigvalsh(marginal(rot, trans))[-1] * np.radians(p.min_sigma_rotation) ** 2)
    info = info / max(excess, 1.0)
    values, vectors = np.linalg.eigh(marginal(trans, rot))
    if values[-1] <= 0.0:
        return info, 0.0, weak
    ratios = np.clip(values, 0.0, None) / values[-1]
    if p.min_degeneracy > 0.0:
        scale = np.eye(6)
        scale[trans, trans] = vectors @ np.diag(np.minimum(1.0, ratios / p.min_degeneracy)) @ vectors.T
        info = scale @ info @ scale  # the translational marginal's eigenvalues times min(1, ratio/min)^2
    return 0.5 * (info + info.T), float(ratios[0]), vectors[:, 0]


def verify(
    target: np.ndarray | Prepared,
    source: np.ndarray | Prepared,
    init_T_target_source: np.ndarray,
    params: VerificationParams = VerificationParams(),
    path_distance: float | None = None,
    jump_m: float = 0.0,
    jump_deg: float = 0.0,
) -> Verification:
    """Register ``source`` to ``target`` from ``init_T_target_source`` and judge the loop.

    ``target``, ``source``: (N, 3) points, each in its own keypose frame, or either of them as
    :func:`prepare` made it with the same settings. Raises ValueError for a wrong shape or
    non-finite values, or a cloud prepared with other settings; too few points is a rejection,
    not an error.
    ``path_distance``: metres driven between the two keyposes. When given, the rotation the
    registration adds to the guess may be at most ``rotation_floor + rotation_drift * path``: an
    odometry does not lose more heading than that between revisits, and a sub-map distorted by an
    odometry failure registers with a consistent wrong turn of several degrees (seen in the
    simulated greenhouse: 7.5 deg at 0.70 overlap). ``jump_m``, ``jump_deg``: the odometry's jumps on
    that path (``submaps.py``), by which the guess may be off on top: added to ``max_correction``
    and to the rotation allowed."""
    start = time.perf_counter()
    p = params
    clouds = []
    for name, cloud in (("target", target), ("source", source)):
        if not isinstance(cloud, Prepared):
            cloud = prepare(cloud, p, name)
        elif cloud.settings != _preparation(p):
            raise ValueError(f"{name} was prepared with other settings: (fine, mid, coarse voxel, neighbours, "
                             f"least points) {cloud.settings}, the parameters have {_preparation(p)}")
        clouds.append(cloud)
    init = np.asarray(init_T_target_source, dtype=np.float64)
    if init.shape != (4, 4) or not np.isfinite(init).all():
        raise ValueError(f"init_T_target_source must be a finite 4x4 matrix, got shape {init.shape}")

    def rejected(reason: str) -> Verification:
        return Verification(False, reason, ("points",), init.copy(), seconds=time.perf_counter() - start)

    for name, c in zip(("target", "source"), clouds):
        if c.fine is None:
            return rejected(f"{name} has {c.points} points < {p.min_points}")
    for name, c in zip(("target", "source"), clouds):
        if c.mid is None:
            return rejected(f"{name} has {c.fine.cloud.size()} points after {p.fine_voxel} m downsampling < {p.min_points}")
    fine, mid, coarse = ([c.fine for c in clouds], [c.mid for c in clouds], [c.coarse for c in clouds])

    scores, poses = [], []
    for h in range(p.yaw_hypotheses):
        turned = init @ turn_z(2.0 * np.pi * h / p.yaw_hypotheses)
        T = _align(*coarse, turned, p.coarse_max_correspondence, p.coarse_iterations, p).T_target_source
        scores.append(float(np.mean(_distances(*mid, T, p.num_threads) < p.mid_voxel)))
        poses.append(T)
    best = int(np.argmax(scores))
    if scores[best] < scores[0] + p.hypothesis_margin:
        best = 0
    T = _align(*coarse, poses[best], p.coarse_max_correspondence, p.max_iterations, p).T_target_source
    T = _align(*mid, T, p.mid_max_correspondence, p.max_iterations, p).T_target_source
    fine_kind = "GICP" if p.method == "gicp" else "PLANE_ICP"
    result = _align(*fine, T, p.fine_max_correspondence, p.max_iterations, p, fine_kind)
    T = np.asarray(result.T_target_source, dtype=np.float64)
    overlap, rmse = _fit(*fine, T, p)
    information, degeneracy, weak = _information(result, p)
    correction = float(np.linalg.norm(T[:3, 3] - init[:3, 3]))

    failed: list[tuple[str, str]] = []  # (test, message)
    if not information.any():
        failed.append(("correspondences", "the fine registration found no correspondences"))
    elif degeneracy < p.reject_degeneracy:
        along = T[:3, :3] @ weak
        along = np.round(along * np.sign(along[np.argmax(np.abs(along))]), 2) + 0.0  # + 0.0: no "-0.00"
        failed.append(("degenerate", f"degenerate along ({along[0]:.2f}, {along[1]:.2f}, {along[2]:.2f}) of the target "
                                     f"frame: eigenvalue ratio {degeneracy:.4f} < {p.reject_degeneracy}"))
    if overlap < p.min_overlap:
        failed.append(("overlap", f"overlap {overlap:.2f} < {p.min_overlap:.2f}"))
    if not rmse <= p.max_rmse:
        failed.append(("rmse", f"rmse {rmse:.3f} m > {p.max_rmse} m"))
    if correction > p.max_correction + jump_m:
        failed.append(("correction", f"correction {correction:.1f} m > {p.max_correction + jump_m:.1f} m"))
    if path_distance is not None:
        turn = rotation_angle_deg(init[:3, :3].T @ T[:3, :3])
        allowed = p.rotation_floor + p.rotation_drift * path_distance + jump_deg
        if turn > allowed:
            jumped = f" and {jump_deg:.1f} deg of odometry jumps" if jump_deg else ""
            failed.append(("turn", f"turn {turn:.1f} deg > {allowed:.1f} deg allowed after {path_distance:.0f} m{jumped}"))
    if not failed and correction > p.ambiguity_m:  # costs two registrations: only for an otherwise good loop
        local = _align(*mid, init, p.mid_max_correspondence, p.max_iterations, p).T_target_source
        local = _align(*fine, local, p.fine_max_correspondence, p.max_iterations, p, fine_kind).T_target_source
        local = np.asarray(local, dtype=np.float64)
        apart = float(np.linalg.norm(local[:3, 3] - T[:3, 3]))
        local_overlap, local_rmse = _fit(*fine, local, p)
        if apart > p.ambiguity_m and local_overlap >= p.min_overlap and local_rmse <= p.max_rmse:
            failed.append(("ambiguous", f"ambiguous: the guess registered on its own fits {apart:.1f} m away "
                                        f"(overlap {local_overlap:.2f} against {overlap:.2f})"))
    return Verification(
        accepted=not failed, reason="; ".join(m for _, m in failed) or "accepted",
        failed=tuple(t for t, _ in failed), T_target_source=T, rmse=rmse, overlap=overlap,
        fitness=overlap, information=information, degeneracy=degeneracy, hypothesis=best,
        seconds=time.perf_counter() - start,
    )
