"""Trajectory metrics against a reference: ATE, RPE and KITTI-style drift.

Association
    Each pose of the sparser of the two trajectories is paired with the pose of the other whose
    stamp is nearest, when the two stamps differ by at most ``tolerance_s`` (default 0.05 s;
    evo's ``sync.matching_time_indices``). Where the two stamps of a pair differ, the estimate is
    taken at the reference's stamp, interpolated between its two poses around it (slerp and
    lerp): 5 Hz GNSS fixes between 10 Hz scans would otherwise be compared with a pose up to
    0.05 s away, 6.5 cm at 1.3 m/s. A scan trajectory and a ground truth written at the same
    ``header.stamp`` match exactly. Unpaired poses take no part in any metric; the counts are
    reported.

Alignment
    The estimate is moved onto the reference by the rigid transform (rotation and translation,
    no scale) that best fits its positions to the reference's in least squares (Umeyama, evo's
    ``PosePath3D.align``). It is fitted on positions in both cases: evo's SE(3) alignment does not
    use orientations. The report calls it ``"SE(3)"`` when the reference has full poses, and
    ``"translation only"`` when the reference has positions only (GNSS): then only translation
    errors exist, and RPE and drift compare displacement vectors in the aligned frame.

ATE
    ``|R p_est + t - p_ref|`` per paired pose after the alignment: RMSE, mean, median, max, std
    (evo ``APE``, ``PoseRelation.translation_part``).

RPE (translation)
    For every reference pose ``i``, the later pose ``j`` whose reference path distance from ``i``
    is nearest ``delta`` m (kept when within 10 % of ``delta``; evo ``RPE`` with
    ``Unit.meters``, ``all_pairs``, pairs chosen on the reference): the norm of the translation
    of ``inv(inv(Q_i) Q_j) inv(P_i) P_j`` (``Q`` reference, ``P`` estimate), metres. With a
    position-only reference: ``|R (p_j - p_i) - (q_j - q_i)|`` (``R`` the alignment's rotation).

Scale
    The same Umeyama fit with a scale (Sim(3), evo's ``umeyama_alignment(..., with_scale=True)``):
    ``factor`` is the ``s`` of ``s R p_est + t``, ``error_ppm`` is ``(1 / s - 1) 1e6`` (positive:
    the estimate is too large; -500 ppm is a map 2.5 cm short over 50 m), and ``ate_rmse_m`` the
    ATE RMSE after that fit. Odometry whose registration is biased towards the poses already
    mapped makes a map too small by a constant factor, which loops cannot see; the SE(3) ATE
    counts it, and this says how much of it is scale.

KITTI drift (as the KITTI odometry devkit, with lengths suited to rows)
    Segments start at the first paired pose of every ``step_m`` (1 m) of reference path and end
    at the first pose at least ``L`` m of reference path further, for ``L`` in ``lengths``
    (default 10, 20, 50, 100 m; a length longer than the path has no segment and is listed as
    skipped). Per segment ``E = inv(inv(Q_i) Q_j) inv(P_i) P_j``: translation error
    ``|t(E)| / L`` and rotation error ``angle(R(E)) / L``. Reported: the mean over all segments
    of all lengths (the devkit's summary), as per cent and degrees per metre, and the same per
    length. With a position-only reference the translation error is the displacement error above
    over ``L``, and there is no rotation error.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from slam_pr.geometry import invert, rotation_angle_deg

DEFAULT_TOLERANCE_S = 0.05
RPE_DELTAS_M = (1.0, 10.0)
RPE_REL_TOL = 0.1
DRIFT_LENGTHS_M = (10.0, 20.0, 50.0, 100.0)
DRIFT_STEP_M = 1.0


@dataclass
class Association:
    """Paired indices into the reference and the estimate, in the estimate's order."""

    ref_index: np.ndarray
    est_index: np.ndarray
    tolerance_s: float
    reference_records: int
    estimate_records: int
    max_dt_s: float

    def __len__(self) -> int:
        return len(self.est_index)

    def to_dict(self) -> dict:
        return {"matched": len(self), "estimate_poses": self.estimate_records,
                "reference_records": self.reference_records, "tolerance_s": self.tolerance_s,
                "max_stamp_difference_s": round(self.max_dt_s, 6)}


def associate(ref_stamps_ns: np.ndarray, est_stamps_ns: np.ndarray, tolerance_s: float = DEFAULT_TOLERANCE_S
              ) -> Association:
    """Pair poses by nearest stamp within ``tolerance_s`` (see the module docstring)."""
    from evo.core.sync import matching_time_indices

    ref = np.asarray(ref_stamps_ns, dtype=np.int64)
    est = np.asarray(est_stamps_ns, dtype=np.int64)
    if len(ref) == 0 or len(est) == 0:
        return Association(np.zeros(0, int), np.zeros(0, int), tolerance_s, len(ref), len(est), 0.0)
    t0 = min(int(ref[0]), int(est[0]))  # seconds from a common origin keep float64's precision
    ref_s, est_s = (ref - t0) * 1e-9, (est - t0) * 1e-9
    if len(est) <= len(ref):
        ei, ri = matching_time_indices(est_s, ref_s, max_diff=tolerance_s)
    else:
        ri, ei = matching_time_indices(ref_s, est_s, max_diff=tolerance_s)
    ri, ei = np.asarray(ri, dtype=np.int64), np.asarray(ei, dtype=np.int64)
    order = np.argsort(ei, kind="stable")
    ri, ei = ri[order], ei[order]
    dt = float(np.abs(ref_s[ri] - est_s[ei]).max()) if len(ei) else 0.0
    return Association(ri, ei, tolerance_s, len(ref), len(est), dt)


def estimate_at(est_stamps_ns: np.ndarray, est_poses: np.ndarray, paired: np.ndarray,
                stamps_ns: np.ndarray) -> np.ndarray:
    """(M, 4, 4): pose ``paired[m]`` of the estimate, or, where its stamp is not ``stamps_ns[m]``,
    the estimate interpolated at that stamp between its two poses around it (extrapolated
    from the first or last two beyond its ends; module docstring, "Association")."""
    from slam_pr.trajectory import PoseInterpolator

    out = est_poses[paired].copy()
    moved = np.flatnonzero(est_stamps_ns[paired] != stamps_ns)
    if len(moved) and len(est_stamps_ns) > 1 and np.all(np.diff(est_stamps_ns) > 0):
        trajectory = PoseInterpolator(est_stamps_ns, est_poses)
        out[moved] = trajectory.at((stamps_ns[moved] - est_stamps_ns[0]) * 1e-9)
    return out


def _path(poses: np.ndarray, seconds: np.ndarray | None = None):
    from evo.core.trajectory import PosePath3D, PoseTrajectory3D

    poses = [np.asarray(p, dtype=np.float64) for p in poses]
    return PosePath3D(poses_se3=poses) if seconds is None else PoseTrajectory3D(poses_se3=poses, timestamps=seconds)


def _poses_of(positions: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses with identity rotation at ``positions``."""
    out = np.tile(np.eye(4), (len(positions), 1, 1))
    out[:, :3, 3] = positions
    return out


def umeyama(est_positions: np.ndarray, ref_positions: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform ``T`` minimising ``sum |T p_est - p_ref|^2`` (evo's Umeyama, no scale).

    Raises:
        ValueError: fewer than 3 positions, or positions on one line (the rotation is undetermined).
    """
    from evo.core.geometry import GeometryException, umeyama_alignment

    est_positions, ref_positions = np.asarray(est_positions, float), np.asarray(ref_positions, float)
    if len(est_positions) < 3:
        raise ValueError(f"an alignment needs 3 paired positions, got {len(est_positions)}")
    try:
        r, t, _ = umeyama_alignment(est_positions.T, ref_positions.T, False)
    except GeometryException as e:
        raise ValueError(f"cannot align: {e} (are the positions all on one line?)") from None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = r, t
    return T


def scale_fit(est_positions: np.ndarray, ref_positions: np.ndarray) -> dict:
    """The Sim(3) fit of ``est_positions`` to ``ref_positions`` ((N, 3) each; module docstring,
    "Scale"): ``factor``, ``error_ppm`` and ``ate_rmse_m``."""
    from evo.core.geometry import umeyama_alignment

    est, ref = np.asarray(est_positions, float), np.asarray(ref_positions, float)
    r, t, s = umeyama_alignment(est.T, ref.T, True)
    residual = s * est @ r.T + t - ref
    return {"factor": float(s), "error_ppm": float((1.0 / s - 1.0) * 1e6),
            "ate_rmse_m": float(np.sqrt(np.mean(np.sum(residual ** 2, axis=1))))}


def statistics(errors: np.ndarray) -> dict:
    e = np.asarray(errors, dtype=np.float64)
    if not len(e):
        return {"rmse": None, "mean": None, "median": None, "max": None, "std": None, "count": 0}
    return {"rmse": float(np.sqrt(np.mean(e ** 2))), "mean": float(e.mean()), "median": float(np.median(e)),
            "max": float(e.max()), "std": float(e.std()), "count": int(len(e))}


def ate(ref_poses: np.ndarray, est_poses: np.ndarray) -> tuple[dict, np.ndarray]:
    """ATE of paired, already aligned (N, 4, 4) poses: (statistics, (N,) per-pose errors). With a
    position-only reference pass identity-rotation poses (:func:`_poses_of`): the translation
    error's norm does not depend on the reference's rotation."""
    from evo.core.metrics import APE, PoseRelation

    metric = APE(PoseRelation.translation_part)
    metric.process_data((_path(ref_poses), _path(est_poses)))
    errors = np.asarray(metric.error, dtype=np.float64)
    return statistics(errors), errors


def rpe_pairs(ref_positions: np.ndarray, delta_m: float, rel_tol: float = RPE_REL_TOL) -> list[tuple[int, int]]:
    """evo's all-pairs selection by reference path distance (``delta_m`` within ``rel_tol``)."""
    from evo.core.filters import filter_pairs_by_path

    if len(ref_positions) < 2:
        return []
    return filter_pairs_by_path(_poses_of(ref_positions), delta_m, delta_m * rel_tol, all_pairs=True)


def rpe(ref_poses: np.ndarray | None, ref_positions: np.ndarray, est_poses: np.ndarray, alignment: np.ndarray,
        delta_m: float, rel_tol: float = RPE_REL_TOL) -> dict:
    """Translation RPE over ``delta_m`` of reference path (see the module docstring).

    ``ref_poses`` None: position-only reference; ``alignment`` (4, 4) rotates the estimate's
    displacements (with full poses the RPE does not depend on it)."""
    pairs = rpe_pairs(ref_positions, delta_m, rel_tol)
    out = {"delta_m": delta_m, "pairs": len(pairs)}
    if not pairs:
        return out | statistics(np.zeros(0)) | {"skipped": "the path is shorter than delta"}
    if ref_poses is not None:
        from evo.core.metrics import RPE, PoseRelation, Unit

        metric = RPE(PoseRelation.translation_part, delta=delta_m, delta_unit=Unit.meters, rel_delta_tol=rel_tol,
                     all_pairs=True, pairs_from_reference=True)
        metric.process_data((_path(ref_poses), _path(est_poses)))
        errors = np.asarray(metric.error)
    else:
        i, j = np.array(pairs).T
        p = est_poses[:, :3, 3]
        errors = np.linalg.norm((p[j] - p[i]) @ alignment[:3, :3].T - (ref_positions[j] - ref_positions[i]), axis=1)
    return out | statistics(errors)


def path_distances(positions: np.ndarray) -> np.ndarray:
    """(N,) path length from the first position to each, metres."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if len(positions) == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])


def kitti_drift(ref_poses: np.ndarray | None, ref_positions: np.ndarray, est_poses: np.ndarray,
                alignment: np.ndarray | None = None, lengths: Sequence[float] = DRIFT_LENGTHS_M,
                step_m: float = DRIFT_STEP_M) -> dict:
    """KITTI-style drift over segments of ``lengths`` m (see the module docstring).

    ``ref_poses`` (N, 4, 4) or None (positions only; then ``alignment`` is needed),
    ``ref_positions`` (N, 3), ``est_poses`` (N, 4, 4), paired index by index.
    Returns ``translation_pct``, ``rotation_deg_per_m`` (None without reference orientations),
    ``segments``, ``per_length`` {L: {...}} and ``skipped_lengths``."""
    ref_positions = np.asarray(ref_positions, dtype=np.float64)
    est_poses = np.asarray(est_poses, dtype=np.float64)
    if ref_poses is None and alignment is None:
        raise ValueError("a position-only reference needs the alignment")
    dist = path_distances(ref_positions)
    total = float(dist[-1]) if len(dist) else 0.0
    starts = np.unique(np.searchsorted(dist, np.arange(0.0, total, step_m), side="left")) if total > 0 else []
    t_all, r_all, per_length, skipped = [], [], {}, []
    for length in lengths:
        t_err, r_err = [], []
        for i in starts:
            j = int(np.searchsorted(dist, dist[i] + length, side="left"))  # first pose >= L further
            if j >= len(dist):
                break  # later starts end even further
            if ref_poses is not None:
                d_ref = invert(ref_poses[i]) @ ref_poses[j]
                d_est = invert(est_poses[i]) @ est_poses[j]
                e = invert(d_ref) @ d_est
                t_err.append(np.linalg.norm(e[:3, 3]) / length)
                r_err.append(rotation_angle_deg(e[:3, :3]) / length)
            else:
                d_est = alignment[:3, :3] @ (est_poses[j, :3, 3] - est_poses[i, :3, 3])
                t_err.append(np.linalg.norm(d_est - (ref_positions[j] - ref_positions[i])) / length)
        if not t_err:
            skipped.append(length)
            continue
        per_length[f"{length:g}"] = {
            "length_m": length, "segments": len(t_err), "translation_pct": 100.0 * float(np.mean(t_err)),
            "rotation_deg_per_m": float(np.mean(r_err)) if r_err else None,
        }
        t_all += t_err
        r_all += r_err
    return {
        "translation_pct": 100.0 * float(np.mean(t_all)) if t_all else None,
        "rotation_deg_per_m": float(np.mean(r_all)) if r_all else None,
        "segments": len(t_all), "lengths_m": [float(x) for x in lengths], "step_m": step_m,
        "per_length": per_length, "skipped_lengths": skipped, "reference_path_m": total,
    }


@dataclass
class TrajectoryMetrics:
    """The metrics of one estimated trajectory (``odometry.tum`` or ``trajectory.tum``).

    Besides the numbers it keeps what the plots need: the aligned positions of every pose, the
    per-pose ATE errors and the reference path distance at each paired pose."""

    name: str
    association: Association
    alignment: np.ndarray  # (4, 4) estimate frame -> reference frame
    ate: dict
    scale: dict  # scale_fit
    rpe: dict[str, dict]
    drift: dict
    path_m: float  # the estimate's own path length (all poses)
    aligned: np.ndarray = field(repr=False)  # (N, 4, 4) every estimated pose, aligned
    errors: np.ndarray = field(repr=False)  # (M,) ATE error per paired pose
    distance: np.ndarray = field(repr=False)  # (M,) reference path distance at each paired pose

    def to_dict(self) -> dict:
        return {"association": self.association.to_dict(), "path_m": self.path_m, "ate_m": self.ate, "scale": self.scale,
                "rpe_translation_m": self.rpe, "drift": self.drift,
                "alignment_T_reference_estimate": np.round(self.alignment, 9).tolist()}


def evaluate_trajectory(
    name: str,
    ref_stamps_ns: np.ndarray,
    ref_positions: np.ndarray,
    ref_poses: np.ndarray | None,
    est_stamps_ns: np.ndarray,
    est_poses: np.ndarray,
    *,
    tolerance_s: float = DEFAULT_TOLERANCE_S,
    rpe_deltas: Sequence[float] = RPE_DELTAS_M,
    drift_lengths: Sequence[float] = DRIFT_LENGTHS_M,
    drift_step_m: float = DRIFT_STEP_M,
) -> TrajectoryMetrics:
    """Associate, align and measure one trajectory. Raises ValueError when fewer than 3 poses
    pair with the reference or the paired positions cannot be aligned."""
    est_poses = np.asarray(est_poses, dtype=np.float64)
    assoc = associate(ref_stamps_ns, est_stamps_ns, tolerance_s)
    if len(assoc) < 3:
        raise ValueError(f"only {len(assoc)} of {len(est_stamps_ns)} poses are within {tolerance_s} s of a reference "
                         f"stamp (the reference spans other times, or a larger tolerance is needed)")
    ri, ei = assoc.ref_index, assoc.est_index
    q_pos = np.asarray(ref_positions, dtype=np.float64)[ri]
    q = None if ref_poses is None else np.asarray(ref_poses, dtype=np.float64)[ri]
    p = estimate_at(np.asarray(est_stamps_ns, dtype=np.int64), est_poses, ei,
                    np.asarray(ref_stamps_ns, dtype=np.int64)[ri])
    T = umeyama(p[:, :3, 3], q_pos)
    aligned = np.einsum("ij,njk->nik", T, est_poses)
    stats, errors = ate(q if q is not None else _poses_of(q_pos), np.einsum("ij,njk->nik", T, p))
    rpes = {f"{d:g}m": rpe(q, q_pos, p, T, d) for d in rpe_deltas}
    drift = kitti_drift(q, q_pos, p, T, drift_lengths, drift_step_m)
    return TrajectoryMetrics(
        name=name, association=assoc, alignment=T, ate=stats, scale=scale_fit(p[:, :3, 3], q_pos), rpe=rpes, drift=drift,
        path_m=float(path_distances(est_poses[:, :3, 3])[-1]), aligned=aligned, errors=errors,
        distance=path_distances(q_pos),
    )
