"""``slam-pr map``: read a bag's scans (or a folder of scan files), run :class:`LoopClosure` over
them, write the outputs.

Segments: ``segments_file`` (``segments.json`` or HORTO row boxes) or, without one, segments
derived from the trajectory. Polygons in a ``world`` frame (simulated sequences) are placed in
the map frame with the bag's ``/ground_truth`` pose of the first scan; ``map`` polygons are used
as they are; ``enu`` polygons (and GeoJSON) are placed by the bag's GNSS fixes
(:class:`GnssSegments`), unless ``T_frame_map`` is given.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam_pr.errors import ConfigError, InputError
from slam_pr.geometry import invert, rotation_log
from slam_pr.io.bag import PathsLike, open_bag
from slam_pr.mapping.config import MapConfig
from slam_pr.mapping.descriptors import Describer
from slam_pr.mapping.loop_closure import LoopClosure, MapResult
from slam_pr.mapping.odometry import MIN_POINTS
from slam_pr.mapping.outputs import OUTPUTS, STALE, peak_memory_mb, write_outputs
from slam_pr.mapping.refinement import Refinement, refine
from slam_pr.mapping.segment_source import FileSegments, GnssSegments, load_segments_file
from slam_pr.segments import Segments
from slam_pr.trajectory import PoseInterpolator, deskew_scan, smoothed

GROUND_TRUTH_TOPIC = "/ground_truth"
GNSS_TOPIC = "/gnss"


@dataclass
class MapRun:
    out_dir: Path
    result: MapResult
    loop_closure: LoopClosure
    run: dict
    paths: dict[str, Path]


def map_bag(
    bag: PathsLike,
    out_dir: str | Path,
    config: MapConfig | None = None,
    *,
    topic: str | None = None,
    gnss_topic: str = GNSS_TOPIC,
    segments_file: str | Path | None = None,
    T_frame_map: np.ndarray | None = None,
    odometry_file: str | Path | None = None,
    odometry_extrinsic: np.ndarray | None = None,
    skip_bad: bool = False,
    overwrite: bool = False,
    describer: Describer | None = None,
    progress: Callable[..., None] | None = None,
) -> MapRun:
    """Map ``bag`` and write every output into ``out_dir`` (see :mod:`slam_pr.mapping.outputs`).

    ``out_dir`` may hold an earlier run (its ``run.json``), whose outputs are replaced; files
    under the outputs' names that no run wrote are an error unless ``overwrite``. ``describer``:
    a ready :class:`Describer` (the CLI builds it first, so a bad model or checkpoint fails
    before the bag is read); None builds the one the config names. ``odometry_file``: the poses of
    another odometry (:class:`GivenOdometry`) instead of KISS-ICP; ``odometry_extrinsic``: the
    LiDAR's pose in that odometry's body frame, where its poses are not the LiDAR's."""
    config = config or MapConfig()
    start = time.perf_counter()
    if odometry_extrinsic is not None and odometry_file is None:
        raise ConfigError("an odometry extrinsic applies to the poses of a given odometry (odometry_file / --odometry)")
    given = GivenOdometry(odometry_file, odometry_extrinsic) if odometry_file is not None else None
    with _open_input(bag, topic, skip_bad) as reader:
        _check_out_dir(out_dir, reader.paths, overwrite)
        scan_topic = reader.pointcloud_topic
        segments, gnss_for, datum = None, [], None
        if config.graph.gnss:
            gnss_for.append("graph.gnss is on")
        if segments_file is not None:
            data = load_segments_file(segments_file)
            if isinstance(data, Segments) and T_frame_map is None and data.frame == "enu":
                datum = enu_datum(data, segments_file)
                segments = GnssSegments(data, config.gnss)
                gnss_for.append(f"the segments of {segments_file} are placed by GNSS")
            else:
                if isinstance(data, Segments) and T_frame_map is None and data.frame != "map":
                    T_frame_map = _ground_truth_T_frame_map(reader, data.frame, segments_file,
                                                            None if given is None else given.trajectory)
                segments = FileSegments(data, T_frame_map)
        lc = LoopClosure(config, segments, describer)
        placing = isinstance(segments, GnssSegments)
        fixes = (_gnss_fixes(reader, gnss_topic, " and ".join(gnss_for), datum, placing=placing,
                             covariance=config.graph.gnss) if gnss_for else [])
        if placing:
            check_fixes_near(segments.segments, fixes, segments_file, reader, gnss_topic)
        fix_span = (len(fixes), fixes[-1][0], fixes[0][0]) if fixes else None
        offset_ns = round(config.gnss.time_offset_s * 1e9)
        total, read, untimed, frame_id = len(reader), 0, 0, None
        for i, scan in enumerate(reader):
            read, untimed = read + 1, untimed + (scan.times is None)
            frame_id = scan.frame_id if frame_id is None else frame_id
            while fixes and fixes[-1][0] - offset_ns <= scan.stamp_ns:
                lc.add_gnss(*fixes.pop())
            if given is None:
                lc.process_scan(scan.points, scan.times, scan.stamp_ns, scan.intensity)
            elif given.covers(scan.stamp_ns):
                pose = given.trajectory.at_stamp(scan.stamp_ns)
                lc.add_pose(pose, deskew_scan(scan, pose, given.trajectory), scan.stamp_ns)
            if progress is not None:
                progress(i + 1, total, f"{lc.num_accepted} loops")
        skipped = reader.skipped
    for fix in reversed(fixes):
        lc.add_gnss(*fix)
    if given is not None and not lc.stamps_ns and total:
        raise InputError(f"no scan of {scan_topic} ({reader.name}) lies within the poses' "
                         f"{given.span()}: not this bag's odometry, or stamps on another clock?", file=given.path)
    if not lc.stamps_ns:
        why = f" ({skipped.count} bad messages skipped)" if skipped.count else ""
        raise ConfigError(f"{reader.name}: topic {scan_topic} holds no scans to map{why}")
    if lc.unregistered_scans == len(lc.stamps_ns):
        raise InputError(f"no scan has the {MIN_POINTS} points within range that registering one takes "
                         f"(odometry.min_range / max_range); nothing to map", file=reader.name, topic=scan_topic)
    result = lc.finish()
    if placing and segments.keyposes_with_a_fix == 0:
        n, first, last = fix_span
        raise InputError(f"none of its {n} fixes ({first / 1e9:.1f}-{last / 1e9:.1f} s, gnss.time_offset_s "
                         f"{config.gnss.time_offset_s:g}) is within {config.gnss.max_fix_gap_s:g} s of a keypose "
                         f"(scans {lc.stamps_ns[0] / 1e9:.1f}-{lc.stamps_ns[-1] / 1e9:.1f} s), so no keypose can be "
                         "placed in the segments: are the GNSS and LiDAR stamps on different clocks?",
                         file=reader.name, topic=gnss_topic)
    if progress is not None:  # loops found by the final queries
        progress(total, total, f"{lc.num_accepted} loops")
    refinement = _refine(bag, topic, skip_bad, result, config, progress) if config.refine.rounds else None
    half_width_s = config.output.smoothing_for(kiss_icp=given is None)
    smoothing = _smooth(result, half_width_s) if half_width_s else None
    t = time.perf_counter()
    run = {
        "bag": [str(p) for p in reader.paths],
        "topic": scan_topic,
        "odometry": "KISS-ICP" if given is None else str(given.path),
        **({"odometry_extrinsic": given.extrinsic.round(9).tolist()} if given is not None and given.extrinsic is not None
           else {}),
        "segments": str(segments_file) if segments_file else "derived from the trajectory",
        "descriptor_input": lc.builder.descriptor_input,  # slam-pr export --cloud auto exports the same kind
        "frame_id": frame_id or "",  # the LiDAR's (the scans' header.frame_id): what the trajectories are poses of
        "counts": result.counts | {"skipped_messages": skipped.count, "damaged_files": len(skipped.damaged),
                                   "scans_without_times": untimed,
                                   **({"scans_outside_odometry": given.outside} if given is not None else {})},
        "rejected_by": result.rejected_by,
        "odometry_rot_sigma": result.odometry_rot_sigma,
        "skipped": [m._asdict() for m in skipped.messages],
        "damaged": list(skipped.damaged),
        "odometry_jumps": lc.odometry_jumps(),
        **({"gnss_check": result.gnss_check.to_dict()} if result.gnss_check else {}),
        "warnings": [f"{reader.name}: topic {gnss_topic}: {w}" for w in result.gnss_warnings]
        + [f"{reader.name}: topic {scan_topic}: {w}" for w in result.warnings]
        + _untimed_warning(reader, scan_topic, untimed, read, config),
        **({"refinement": [r.to_dict() for r in refinement.rounds]} if refinement is not None else {}),
        **({"smoothing": smoothing} if smoothing is not None else {}),
        "timings_s": {k: round(v, 3) for k, v in result.timings.items()},
        "total_s": round(t - start, 3),
        "scans_per_s": round(len(result.stamps_ns) / max(t - start, 1e-9), 2),
        "peak_memory_mb": round(peak_memory_mb(), 1),
    }
    paths = write_outputs(out_dir, lc, result, run)
    return MapRun(Path(out_dir), result, lc, run, paths)


def _refine(bag: PathsLike, topic: str | None, skip_bad: bool, result: MapResult, config: MapConfig,
            progress: Callable[..., None] | None) -> Refinement:
    """``config.refine`` on the loop-closed poses, the scans read again from the bag; the result's
    poses become the refined ones (``trajectory.tum``), its keyposes and the map stay the graph's."""
    start = time.perf_counter()
    index = {int(s): i for i, s in enumerate(result.stamps_ns)}

    def scans():
        with _open_input(bag, topic, skip_bad) as reader:
            for scan in reader:
                i = index.get(scan.stamp_ns)
                if i is not None:
                    yield i, scan

    # one bar a round ("refine round 1", ...), each with its own rate
    update = None if progress is None else (lambda done, total, info: progress(done, total, stage=f"refine {info}"))
    refinement = refine(scans, result.stamps_ns, result.poses, config.refine, update)
    result.poses = refinement.poses
    result.timings["refine"] = time.perf_counter() - start
    return refinement


def _smooth(result: MapResult, half_width_s: float) -> dict:
    """The last stage: ``result.poses`` (loop-closed, or refined) replaced by their local
    quadratic fit over ±``half_width_s`` (:func:`slam_pr.trajectory.smoothed`); returns how far
    that moved them, for run.json."""
    start = time.perf_counter()
    before = result.poses
    result.poses = smoothed(result.stamps_ns, before, half_width_s)
    moved = np.linalg.norm(result.poses[:, :3, 3] - before[:, :3, 3], axis=1)
    turned = np.degrees(np.linalg.norm(rotation_log(np.einsum("nji,njk->nik", before[:, :3, :3],
                                                              result.poses[:, :3, :3])), axis=1))
    result.timings["smoothing"] = time.perf_counter() - start
    return {"half_width_s": half_width_s, "rms_change_m": round(float(np.sqrt(np.mean(moved ** 2))), 4),
            "max_change_m": round(float(moved.max()), 4),
            "rms_change_deg": round(float(np.sqrt(np.mean(turned ** 2))), 4)}


class GivenOdometry:
    """The poses of another odometry (a TUM file: ``stamp x y z qx qy qz qw``, the LiDAR's pose in
    the odometry's frame, any rate) at the scans' stamps, slerped and lerped between its own
    (:class:`slam_pr.trajectory.PoseInterpolator`); the scans are deskewed along them. Scans
    more than ``REACH_S`` outside its first and last stamps are left out and counted.

    An odometry of another body (FAST-LIO's IMU frame, a robot's ``base_link``) is taken to the
    LiDAR by ``extrinsic``, the LiDAR's pose in that body (4 x 4): each pose Q becomes
    Q ``extrinsic``. Without it the scans would be placed at the body and turned with its axes."""

    REACH_S = 0.2

    def __init__(self, path: str | Path, extrinsic: np.ndarray | None = None) -> None:
        from slam_pr.io.tum import read_tum

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError("no such odometry file (a TUM trajectory)", file=self.path)
        stamps, poses = read_tum(self.path)
        if len(stamps) < 2:
            raise InputError(f"holds {len(stamps)} pose(s); an odometry needs at least 2", file=self.path)
        self.extrinsic = None if extrinsic is None else np.asarray(extrinsic, dtype=np.float64)
        if self.extrinsic is not None:
            poses = poses @ self.extrinsic
        self.trajectory = PoseInterpolator(stamps, poses)
        reach = round(self.REACH_S * 1e9)
        self.first, self.last = int(stamps[0]) - reach, int(stamps[-1]) + reach
        self.outside = 0

    def covers(self, stamp_ns: int) -> bool:
        """Whether the odometry reaches the scan at ``stamp_ns`` (counted when it does not)."""
        inside = self.first <= stamp_ns <= self.last
        self.outside += not inside
        return inside

    def span(self) -> str:
        s = self.trajectory.stamps_ns
        return f"{len(s)} poses, {s[0] / 1e9:.1f}-{s[-1] / 1e9:.1f} s"


# A fix without altitude constrains the keypose horizontally only: its up gets this sigma.
NO_ALTITUDE_SIGMA_M = 1000.0


def enu_datum(segments: Segments, path):
    """The datum of ``enu`` segments, which placing them by GNSS needs."""
    if segments.datum is None:
        raise ConfigError(f"{path}: segments in frame 'enu' need meta.datum (lat, lon, alt) to be placed by GNSS")
    return segments.datum


def _gnss_fixes(reader, topic: str, why: str = "graph.gnss is on", datum=None, *, placing: bool = False,
                covariance: bool = True) -> list[tuple[int, np.ndarray, np.ndarray | None]]:
    """The fixes of ``topic`` in a local ENU frame at ``datum`` (default: the first fix), latest
    first (to pop). ``why`` they are needed, for the errors. ``covariance``: fixes without a
    known covariance are an error if no fix has one; ``placing`` (segments): they are kept, with
    covariance None, since placing a keypose needs only the position."""
    from slam_pr.io.gnss import navsatfix_covariance_enu
    from slam_pr.io.reference import read_navsatfix

    if topic not in reader.topics:
        others = [n for n, t in reader.topics.items() if t.endswith("NavSatFix")]
        hint = f" (NavSatFix topics: {', '.join(others)}; pass --gnss-topic)" if others else " (nor any NavSatFix topic)"
        raise ConfigError(f"{reader.name}: {why}, but the bag has no {topic} topic{hint}")
    rec = read_navsatfix(reader, topic)
    fixes = []
    if len(rec):
        enu, _ = rec.enu(datum)
        for k in range(len(rec)):
            cov = navsatfix_covariance_enu(rec.covariance[k], int(rec.covariance_type[k]))
            if cov is None and not placing:
                continue
            position = enu[k].copy()
            if not rec.has_altitude[k]:
                position[2] = 0.0
            if cov is not None and not rec.has_altitude[k]:
                cov = cov.copy()
                cov[2, :2] = cov[:2, 2] = 0.0
                cov[2, 2] = NO_ALTITUDE_SIGMA_M**2
            fixes.append((int(rec.stamps_ns[k]), position, cov))
    if not fixes or (covariance and all(f[2] is None for f in fixes)):
        known = " with a known covariance" if covariance else ""
        raise InputError(f"{why}, but none of its {reader.counts.get(topic, 0)} messages is a fix{known} "
                         f"({rec.dropped} without a fix)", file=reader.name, topic=topic)
    return fixes[::-1]


FAR_M = 1000.0  # fixes this far from every segment: the segments are not of this bag's site


def check_fixes_near(segments: Segments, fixes, path, reader, topic: str) -> None:
    """Refuse segments that no fix comes within ``FAR_M`` of (longitude and latitude swapped, a
    wrong datum, another site's file): every keypose would lie outside them, silently."""
    xy = np.array([f[1][:2] for f in fixes])
    lo = np.min([s.polygon.min(axis=0) for s in segments], axis=0)
    hi = np.max([s.polygon.max(axis=0) for s in segments], axis=0)
    gap = float(np.min(np.linalg.norm(np.maximum(0.0, np.maximum(lo - xy, xy - hi)), axis=1)))
    if gap > FAR_M:
        raise InputError(f"no fix comes within {gap / 1000:.1f} km of the segments of {path}: [lon, lat] swapped, "
                         "the wrong datum, or another site's segments?", file=reader.name, topic=topic)


def _untimed_warning(reader, topic: str, untimed: int, scans: int, config: MapConfig) -> list[str]:
    """A bag whose clouds carry no per-point time cannot be deskewed: say so, once. (A folder of
    scan files, the reader ``_open_input`` chose for one, never has them; its scans are taken as
    they are.)"""
    from slam_pr.io.pointcloud2 import TIME_FIELDS
    from slam_pr.io.scan_folder import ScanFolderReader

    if not untimed or not config.odometry.deskew or isinstance(reader, ScanFolderReader):
        return []
    return [f"{reader.name}: topic {topic}: {untimed} of {scans} scans have no per-point time field "
            f"({', '.join(TIME_FIELDS)}), so they were registered without deskewing; a sensor moving "
            "during its sweep leaves those scans skewed by that motion"]


def _open_input(bag: PathsLike, topic: str | None, skip_bad: bool):
    """The bag's reader, or a folder of scan files read the same way (no topics, no per-point times)."""
    from slam_pr.io.scan_folder import ScanFolderReader, is_scan_folder

    if is_scan_folder(bag):
        folder = bag[0] if isinstance(bag, (list, tuple)) else bag
        if topic is not None:
            raise ConfigError(f"{folder}: a folder of scan files has no topics; leave out --topic")
        return ScanFolderReader(folder, skip_bad=skip_bad)
    return open_bag(bag, topic=topic, skip_bad=skip_bad)


def _check_out_dir(out_dir: str | Path, bags: tuple[Path, ...], overwrite: bool = False) -> None:
    """Refuse an output folder that is a file, that is (or lies inside) a ROS 2 bag folder, or
    that holds files under the outputs' names which no earlier run wrote (unless ``overwrite``)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: exists and is not a folder")
    if out.is_dir() and not overwrite and not _holds_a_run(out):
        taken = [name for name in OUTPUTS + STALE if os.path.lexists(out / name)]
        if taken:
            raise ConfigError(f"{out}: holds {', '.join(taken)}, but no run.json of an earlier slam-pr map run; "
                              "pass --overwrite (overwrite=True) to replace them, or choose another folder")
    target = out.resolve()
    for bag in bags:
        bag = bag.resolve()
        if bag.is_dir() and (bag == target or bag in target.parents):
            raise ConfigError(f"{out}: lies inside the bag folder {bag}; choose another output folder")


def _holds_a_run(out: Path) -> bool:
    """``out`` holds the ``run.json`` of an earlier ``slam-pr map``."""
    try:
        run = json.loads((out / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(run, dict) and {"counts", "timings_s"} <= set(run)


def _ground_truth_T_frame_map(reader, frame: str, path, trajectory: PoseInterpolator | None = None) -> np.ndarray:
    """T_frame_map from the first ``/ground_truth`` pose (the first scan's sensor in the segments'
    frame): that pose itself in KISS-ICP's map frame (the first scan's), composed with the
    inverse of ``trajectory``'s pose at its stamp in the frame of another odometry or of a
    mapped trajectory."""
    from slam_pr.io.reference import read_odometry

    if GROUND_TRUTH_TOPIC not in reader.topics:
        raise ConfigError(
            f"{path}: segments are in frame {frame!r}; placing them in the map needs {GROUND_TRUTH_TOPIC} in the bag "
            "or segments in the map frame"
        )
    stamps, poses = read_odometry(reader, GROUND_TRUTH_TOPIC)
    if not len(poses):
        raise InputError(f"no usable pose to place the segments of {path} (frame {frame!r}) in the map",
                         file=reader.name, topic=GROUND_TRUTH_TOPIC)
    return poses[0] if trajectory is None else poses[0] @ invert(trajectory.at_stamp(int(stamps[0])))
