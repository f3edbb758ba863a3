"""``slam-pr evaluate`` as a Python function: judge an output folder of ``slam-pr map`` against a
reference and write ``evaluation.json``, ``report.md`` and its figures.

    from slam_pr.evaluation import evaluate_run

    ev = evaluate_run("out/map", "out/sim/ground_truth.tum")
    ev.ate_before, ev.ate_after        # ATE RMSE (m) of odometry.tum and trajectory.tum
    ev.precision, ev.recall            # loops (None without reference orientations)
    ev.to_dict()                       # everything evaluation.json holds

What each number means is in :mod:`slam_pr.evaluation.metrics` (association, alignment, ATE,
RPE, drift) and :mod:`slam_pr.evaluation.loops` (precision, recall); ``evaluation.json`` repeats
the definitions.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from slam_pr.errors import InputError
from slam_pr.evaluation import loops as loops_mod
from slam_pr.evaluation import metrics
from slam_pr.evaluation.reference import GNSS_SOURCE, MAX_FIX_SIGMA_M, Reference, in_sensor_frame, load_reference
from slam_pr.geometry import invert
from slam_pr.mapping.gnss_calibration import GnssCheck, check_gnss

DEFINITIONS = {
    "association": "each pose of the sparser trajectory paired with the nearest-stamped pose of the other, "
                   "when the stamps differ by at most tolerance_s; where they differ, the estimate is interpolated "
                   "at the reference's stamp between its two poses around it; unpaired poses are left out",
    "alignment": "the rigid transform (rotation + translation, no scale) that best fits the estimate's paired positions "
                 "to the reference's (Umeyama, evo). 'SE(3)': the reference has full poses. 'translation only': the "
                 "reference has positions only (GNSS); the same fit on positions, and only translation errors exist",
    "ate_m": "|R p_est + t - p_ref| per paired pose after the alignment (evo APE, translation part)",
    "scale": "the same fit with a scale (Sim(3), Umeyama, evo): factor s of s R p_est + t; error_ppm = (1/s - 1) x 1e6, "
             "positive when the estimate is too large; ate_rmse_m: the ATE RMSE after that fit",
    "rpe_translation_m": "for each reference pose i and the later pose j about delta m of reference path on "
                         "(within 10 %, all pairs; evo RPE): |translation of inv(inv(Q_i) Q_j) inv(P_i) P_j|; "
                         "positions only: |R (p_j - p_i) - (q_j - q_i)|",
    "drift": "KITTI devkit style: segments from every 1 m of reference path to the first pose at least L m further, "
             "L in lengths_m; E = inv(inv(Q_i) Q_j) inv(P_i) P_j; translation_pct = mean |t(E)| / L x 100, "
             "rotation_deg_per_m = mean angle(R(E)) / L, over all segments of all lengths; lengths longer than the "
             "path are skipped",
    "true_loop": "an accepted loop whose relative pose T_match_query (loops.csv x y z yaw_deg) is within 0.5 m "
                 "(translation) and 2 deg (yaw) of the reference's inv(Q_match) Q_query at the two keypose stamps",
    "precision": "true accepted loops / accepted loops with a reference pose at both stamps",
    "recall": "revisit queries with at least one true accepted loop / revisit queries; a revisit query is a sub-map "
              "whose keypose the reference puts within revisit_radius_m of the keypose of a sub-map at least "
              "candidates.exclude_recent m of odometry path earlier, in the same segment when the run kept loops "
              "within segments and left segments.json (sub-maps rebuilt from odometry.tum with config.yaml's "
              "submaps settings; a keypose's segment is that of its reference position moved into the map frame)",
}


@dataclass
class Evaluation:
    """The result of :func:`evaluate_run`."""

    map_dir: Path
    reference: Reference
    alignment: str  # "SE(3)" or "translation only"
    optimised: metrics.TrajectoryMetrics
    odometry: metrics.TrajectoryMetrics | None
    loops: loops_mod.LoopMetrics | None
    settings: dict
    notes: list[str] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)
    loop_rows: list[dict] = field(default_factory=list, repr=False)
    segments: object | None = field(default=None, repr=False)  # Segments in the map frame, or None
    gnss_check: GnssCheck | None = None  # a GNSS reference against odometry.tum: clock offset, lever arm
    warnings: list[str] = field(default_factory=list)  # what makes the figures doubtful
    after: str = "loop closure"  # what trajectory.tum holds besides the odometry (from run.json)

    @property
    def ate_after(self) -> float:
        """ATE RMSE (m) of the optimised trajectory."""
        return self.optimised.ate["rmse"]

    @property
    def ate_before(self) -> float | None:
        """ATE RMSE (m) of the odometry alone (None without ``odometry.tum``)."""
        return None if self.odometry is None else self.odometry.ate["rmse"]

    @property
    def precision(self) -> float | None:
        return None if self.loops is None else self.loops.precision

    @property
    def recall(self) -> float | None:
        return None if self.loops is None else self.loops.recall

    def to_dict(self) -> dict:
        return {
            "map_dir": str(self.map_dir),
            "reference": self.reference.to_dict(),
            "alignment": self.alignment,
            "alignment_method": "Umeyama rigid fit (rotation + translation, no scale) of positions, evo",
            "headline": {"ate_before_m": self.ate_before, "ate_after_m": self.ate_after,
                         "precision": self.precision, "recall": self.recall},
            "trajectories": {"odometry": None if self.odometry is None else self.odometry.to_dict(),
                             "optimised": self.optimised.to_dict()},
            "loops": None if self.loops is None else self.loops.to_dict(),
            "settings": self.settings,
            "definitions": DEFINITIONS,
            **({"gnss_check": self.gnss_check.to_dict()} if self.gnss_check is not None else {}),
            "warnings": self.warnings,
            "after": self.after,
            "notes": self.notes,
            "files": self.files,
        }

    def _fix_quality_row(self) -> dict:
        q = self.reference.fix_quality
        if not q:
            return {}
        limit = "every fix" if q["max_fix_sigma_m"] is None else f"reported sigma <= {q['max_fix_sigma_m']:g} m"
        median = "" if q["median_sigma_used_m"] is None else f", median {q['median_sigma_used_m']:.3f} m"
        coarser = f"; {q['coarser_left_out']} coarser left out (--max-fix-sigma)" if q["coarser_left_out"] else ""
        return {"fixes used": f"{q['used']} of {q['fixes']} ({limit}{median}){coarser}"}

    def summary(self) -> dict:
        """A few lines for a person (the CLI prints them)."""

        def m(x, fmt="{:.3f} m"):
            return "-" if x is None else fmt.format(x)

        opt, odo = self.optimised, self.odometry
        alignment = ("SE(3) alignment" if self.alignment == "SE(3)" else
                     "rigid alignment on positions, translation errors only")
        out = {"reference": f"{self.reference.source} ({len(self.reference)} records, {alignment})",
               "after": f"trajectory.tum: {self.after}",
               **self._fix_quality_row(),
               "matched": f"{len(opt.association)} of {opt.association.estimate_records} poses "
                          f"(within {opt.association.tolerance_s} s)",
               "ATE before -> after": f"{m(self.ate_before)} -> {m(self.ate_after)}"}
        s0 = None if odo is None else odo.scale
        out["scale error before -> after"] = (
            f"{m(s0 and s0['error_ppm'], '{:+.0f} ppm')} -> {m(opt.scale['error_ppm'], '{:+.0f} ppm')} "
            f"(ATE with the scale fitted: {m(s0 and s0['ate_rmse_m'])} -> {m(opt.scale['ate_rmse_m'])})")
        for key in opt.rpe:
            before = None if odo is None else odo.rpe[key]["rmse"]
            out[f"RPE {key} before -> after"] = f"{m(before, '{:.4f} m')} -> {m(opt.rpe[key]['rmse'], '{:.4f} m')}"
        d0 = None if odo is None else odo.drift
        out["drift before -> after"] = (
            f"{m(d0 and d0['translation_pct'], '{:.2f} %')} -> {m(opt.drift['translation_pct'], '{:.2f} %')}, "
            f"{m(d0 and d0['rotation_deg_per_m'], '{:.4f} deg/m')} -> {m(opt.drift['rotation_deg_per_m'], '{:.4f} deg/m')}")
        if self.loops is not None:
            lp = self.loops
            out["loops"] = (f"{lp.accepted} accepted, {lp.true_accepted} true; precision {m(lp.precision, '{:.2f}')}, "
                            f"recall {m(lp.recall, '{:.2f}')}")
            if lp.false_weights:  # near 0: the pose graph treated them as outliers
                out["loops"] += f"; the false ones' robust weights: {lp.false_weights_text}"
        if "report.md" in self.files:
            out["report"] = self.files["report.md"]
        return out


def evaluate_run(
    map_dir: str | Path,
    reference: str | Path | Reference,
    *,
    topic: str | None = None,
    tf_frames: tuple[str, str] | None = None,
    tolerance_s: float = metrics.DEFAULT_TOLERANCE_S,
    max_fix_sigma: float | None = MAX_FIX_SIGMA_M,
    extrinsic: np.ndarray | None = None,
    out_dir: str | Path | None = None,
    rpe_deltas: Sequence[float] = metrics.RPE_DELTAS_M,
    drift_lengths: Sequence[float] = metrics.DRIFT_LENGTHS_M,
    drift_step_m: float = metrics.DRIFT_STEP_M,
    revisit_radius_m: float = loops_mod.REVISIT_RADIUS_M,
    write_report: bool = True,
) -> Evaluation:
    """Evaluate the output folder ``map_dir`` of ``slam-pr map`` against ``reference`` (a TUM
    file, a bag, read from ``topic`` or, with ``tf_frames`` ``(parent, child)``, from TF, or a
    loaded :class:`Reference`; see :func:`~slam_pr.evaluation.reference.load_reference`, which
    also says why a GNSS reference keeps only the fixes reported within ``max_fix_sigma``).
    ``extrinsic``: the LiDAR's pose (4 x 4) in the body frame of a reference of poses, which are
    moved to the LiDAR before comparing (:func:`~slam_pr.evaluation.reference.in_sensor_frame`).

    Writes ``evaluation.json``, ``report.md`` and PNG figures into ``out_dir`` (default
    ``map_dir``) unless ``write_report`` is False.

    Raises:
        InputError: a missing folder, ``trajectory.tum`` or reference, a reference with nothing
            usable, or too few poses paired with it.
    """
    from slam_pr.io.tum import read_tum

    if tolerance_s < 0:
        raise ValueError("tolerance_s must be >= 0")
    map_dir = Path(map_dir)
    if not map_dir.is_dir():
        raise InputError("map output folder not found", file=map_dir)
    trajectory = map_dir / "trajectory.tum"
    if not trajectory.is_file():
        raise InputError("no trajectory.tum here: not an output folder of slam-pr map", file=map_dir)
    ref = reference if isinstance(reference, Reference) else load_reference(reference, topic, tf_frames, max_fix_sigma)
    notes: list[str] = []
    if extrinsic is not None:
        ref = in_sensor_frame(ref, extrinsic)
        notes.append(f"the reference's poses moved to the LiDAR by the extrinsic {_pose_text(extrinsic)}")
    quality = ref.fix_quality
    if quality and quality["coarser_left_out"]:
        notes.append(f"{quality['coarser_left_out']} of the {quality['fixes']} GNSS fixes reported a horizontal sigma "
                     f"over {quality['max_fix_sigma_m']:g} m (max_fix_sigma) and were left out")
    cfg = _map_config(map_dir, notes)
    run = _run_info(map_dir)
    after = _after_stages(run)
    if after != "loop closure":
        notes.append(f"the optimised trajectory (trajectory.tum) is after {after}; odometry.tum is the odometry alone")
    fixes, lever = ref, np.zeros(3)
    if ref.source == GNSS_SOURCE:  # fixes on the GNSS clock, of the antenna: as the map took them
        ref, lever = _as_mapped(ref, cfg.gnss, notes), np.array(cfg.gnss.lever_arm_m)

    def measure(name: str, path: Path) -> metrics.TrajectoryMetrics:
        stamps, poses = read_tum(path)
        if lever.any():  # the antenna's path, which the fixes measure
            poses = poses.copy()
            poses[:, :3, 3] += poses[:, :3, :3] @ lever
        try:
            return metrics.evaluate_trajectory(
                name, ref.stamps_ns, ref.positions, ref.poses, stamps, poses, tolerance_s=tolerance_s,
                rpe_deltas=rpe_deltas, drift_lengths=drift_lengths, drift_step_m=drift_step_m)
        except ValueError as e:
            raise InputError(f"against the reference {ref.path}: {e}", file=path) from None

    optimised = measure("optimised", trajectory)
    odometry_file = map_dir / "odometry.tum"
    odometry = measure("odometry", odometry_file) if odometry_file.is_file() else None
    odom_stamps = odom_positions = None
    if odometry is None:
        notes.append("no odometry.tum: no 'before' figures and no loop recall")
    else:
        odom_stamps, odom_poses = read_tum(odometry_file)
        odom_positions = odom_poses[:, :3, 3]
    check, warnings = None, []
    lidar_frame = (run.get("frame_id") or "").lstrip("/")
    if ref.body_frame and lidar_frame and ref.body_frame != lidar_frame:
        warnings.append(f"{ref.path}: topic {ref.topic}: the reference holds poses of {ref.body_frame}, the map of "
                        f"the LiDAR ({lidar_frame}); unless the two coincide, give the LiDAR's pose in "
                        f"{ref.body_frame} (--extrinsic, API extrinsic=), or the lever arm between them reads as error")
    if ref.source == GNSS_SOURCE and odometry is not None:
        check = check_gnss(odom_stamps, odom_poses, fixes.stamps_ns, fixes.positions, cfg.gnss.time_offset_s,
                           cfg.gnss.lever_arm_m)
        if check is not None and check.disagrees:
            warnings.append(f"{fixes.path}: topic {fixes.topic}: "
                            f"{check.warning('These figures compare each pose with a fix from elsewhere')}")

    segments = None
    if (map_dir / "segments.json").is_file():
        from slam_pr.segments import Segments

        segments = Segments.load(map_dir / "segments.json")

    loop_rows: list[dict] = []
    loops = None
    loops_file = map_dir / "loops.csv"
    if loops_file.is_file():
        loop_rows = loops_mod.read_loops(loops_file)
        if ref.has_orientation:
            segment_of = None
            if segments is not None and len(segments) and cfg.candidates.same_segment:
                to_map = invert(optimised.alignment)  # reference frame -> map frame

                def segment_of(positions):
                    return segments.label((positions @ to_map[:3, :3].T + to_map[:3, 3])[:, :2])

            lookup = loops_mod.StampLookup(ref.stamps_ns, ref.poses, int(round(tolerance_s * 1e9)))
            loops = loops_mod.loop_metrics(
                loop_rows, lookup, odom_stamps, odom_positions, submap_distance=cfg.submaps.distance,
                submap_max_scans=cfg.submaps.max_scans, exclude_recent=cfg.candidates.exclude_recent,
                revisit_radius_m=revisit_radius_m, segment_of=segment_of)
        else:
            notes.append("loops not judged: the reference has positions only, and a loop's correctness needs "
                         "reference orientations")
    else:
        notes.append("no loops.csv: loops not judged")

    ev = Evaluation(
        map_dir=map_dir, reference=ref, alignment="SE(3)" if ref.has_orientation else "translation only",
        optimised=optimised, odometry=odometry, loops=loops,
        settings={"tolerance_s": tolerance_s, "rpe_deltas_m": [float(d) for d in rpe_deltas],
                  "rpe_relative_tolerance": metrics.RPE_REL_TOL, "drift_lengths_m": [float(x) for x in drift_lengths],
                  "drift_step_m": drift_step_m, "revisit_radius_m": revisit_radius_m,
                  "extrinsic": None if extrinsic is None else np.asarray(extrinsic, dtype=float).round(9).tolist(),
                  "loop_true_within": {"translation_m": loops_mod.FALSE_TRANSLATION_M,
                                       "yaw_deg": loops_mod.FALSE_YAW_DEG}},
        notes=notes, loop_rows=loop_rows, segments=segments, gnss_check=check,
        warnings=warnings, after=after,
    )
    if write_report:
        from slam_pr.evaluation.report import write_report as write

        ev.files = write(ev, Path(out_dir) if out_dir is not None else map_dir)
    return ev


def _pose_text(T: np.ndarray) -> str:
    from slam_pr.geometry import rotation_angle_deg

    T = np.asarray(T, dtype=np.float64)
    return (f"(x y z {' '.join(f'{v:g}' for v in np.round(T[:3, 3], 4))} m, "
            f"turned {rotation_angle_deg(T[:3, :3]):.2f} deg)")


def _as_mapped(ref: Reference, gnss, notes: list[str]) -> Reference:
    """A GNSS reference's fixes on the scans' clock, by the map's ``gnss.time_offset_s``; the
    trajectories are then compared at the antenna (``gnss.lever_arm_m``)."""
    if gnss.time_offset_s:
        notes.append(f"GNSS stamps taken to the scans' clock by the map's gnss.time_offset_s = {gnss.time_offset_s:g} s")
    if any(gnss.lever_arm_m):
        notes.append(f"trajectories compared at the GNSS antenna, gnss.lever_arm_m = {list(gnss.lever_arm_m)} m in the "
                     "LiDAR frame")
    return replace(ref, stamps_ns=ref.stamps_ns - round(gnss.time_offset_s * 1e9))


def _run_info(map_dir: Path) -> dict:
    """The map's run.json, or {} where it is missing or unreadable."""
    try:
        run = json.loads((map_dir / "run.json").read_text())
    except (OSError, ValueError):
        return {}
    return run if isinstance(run, dict) else {}


def _after_stages(run: dict) -> str:
    """What trajectory.tum holds besides the odometry: loop closure, and from the map's run.json
    (``run``) the rounds of refinement and the smoothing, which the "after" figures measure too."""
    stages = ["loop closure"]
    if run.get("refinement"):
        stages.append(f"{len(run['refinement'])} round(s) of refinement")
    if run.get("smoothing"):
        s = run["smoothing"]
        stages.append(f"smoothing over ±{s['half_width_s']:g} s (output.smoothing_s; it moved the poses "
                      f"{100 * s['rms_change_m']:.1f} cm RMS)")
    return ", ".join(stages[:-1]) + " and " + stages[-1] if len(stages) > 1 else stages[0]


def _map_config(map_dir: Path, notes: list[str]):
    from slam_pr.config_io import load_model
    from slam_pr.mapping.config import MapConfig

    path = map_dir / "config.yaml"
    if not path.is_file():
        notes.append("no config.yaml: the default mapping settings are assumed for recall")
        return MapConfig()
    return load_model(MapConfig, path)

