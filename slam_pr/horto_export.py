"""A mapped bag as a HORTO-3DLM sequence, with slam-pr's own loop-closed trajectory as ground
truth (as GTJ23 took its ground truth from a GTSAM-optimised SLAM trajectory).

``export_horto(bag, map_dir, out_dir)`` re-reads the bag that ``slam-pr map`` mapped into
``map_dir`` and writes, into ``out_dir`` (:func:`pr_model.horto.write_sequence`, atomic):

- ``point_cloud/*.bin``: one cloud per pose of ``trajectory.tum``, x y z intensity float32 in the
  sensor frame at the scan's ``header.stamp``, deskewed with the trajectory (below);
- ``tf_poses.txt`` / ``positions.txt``: the optimised poses (map frame: the first scan's odometry
  frame), ``point_cloud_timestamp.txt``: the scans' ``header.stamp`` to the nanosecond;
- ``gps.txt`` when the bag has ``/gnss``: the fixes interpolated to each scan's stamp where the two
  around it are at most ``GPS_TXT_GAP_NS`` apart (a 5 Hz receiver's), else the fix nearest in time (stamps shifted by
  the map's ``gnss.time_offset_s``), ENU metres at the bag's first fix (the datum is in ``export.json``; not UTM, see :mod:`slam_pr.io.gnss`); NaN
  for a scan with no fix within ``GPS_TXT_GAP_NS`` (0.5 s: an outage), not a stale one;
- ``point_row_labels.pkl``: segment ids from a segments file (``segments_file``, else
  ``map_dir/segments.json``), else rows and headlands derived from the trajectory;
- ``triplet/`` and ``eval/``: training tuples and loop ground truth with the paper's three
  constraints (:mod:`pr_model.data.tuples`), radii from ``tuples`` and ``loop_range``;
- ``export.json``: where it came from and how: bag, map, cloud kind, parameters, GNSS datum.

Scans are matched to the trajectory by ``header.stamp``, exactly (``trajectory.tum`` holds one
pose per scan at its stamp, to the nanosecond). A bag scan missing from the trajectory, or a pose
no scan of the bag carries, means the bag is not the one mapped: an :class:`InputError` naming
both files (``skip_bad`` passes over bag scans the map lacks, as a map made with ``--skip-bad``
lacks the bag's bad messages).

**Deskewing with the trajectory.** A point measured at time ``t`` (its per-point time, seconds
relative to the stamp; see :class:`slam_pr.scan.Scan`) is taken from the sensor frame at ``t`` to
the frame at the stamp with ``T(stamp)^-1 T(t)``, where ``T(t)`` interpolates the optimised poses
of the two trajectory stamps around ``t`` (rotation by quaternion slerp, translation linearly;
past the first or last pose the nearest pair is extrapolated). A Velodyne sweep (stamp at its
end) thus uses the previous and its own pose, an Ouster sweep (stamp at its start) its own and the
next. The motion comes from the loop-closed trajectory rather than KISS-ICP's constant-velocity
model, so every scan agrees with the poses it is stored with. Poses are interpolated once per
distinct point time (a firing column), not per point. A scan without per-point times is stored
as measured.

**Merged clouds** (``cloud="merged"``), as ON23 merged its 16-beam Ouster scans to about 100k
points: for each scan, the deskewed scans within ``merge_distance`` metres of path of it (and at
most :attr:`MergeParams.max_window` scans either side, so a robot at rest does not gather
hundreds), nearest in path first, are moved into its frame with the optimised poses, cropped to
:attr:`MergeParams.radius`, voxel-downsampled (the first point of each voxel is kept, so the
scan's own points win) and cut to :attr:`MergeParams.max_points`. The point count and the radius
are by default the map's own (``submaps.merge_points`` and ``submaps.radius`` of its
``config.yaml``: ON23's 100k points and 40 m unless changed). Only the scans of one window are
held in memory.

**Which kind** (``cloud="auto"``, the default): the kind the map's descriptors were made from, as
its ``run.json`` records it (``descriptor_input``: merged sub-maps for a 16-beam sensor, the
keyframe scan for a dense one; :mod:`slam_pr.mapping.submaps`). A model trained on the export then
sees in ``slam-pr map`` the kind of cloud it was trained on.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pr_model.atomic import atomic_path, atomic_write_text
from pr_model.data.tuples import TupleParams, build_triplets, loop_ground_truth
from pr_model.horto import HortoSequence, eval_name, read_sequence, write_sequence
from slam_pr.errors import ConfigError, InputError
from slam_pr.geometry import invert
from slam_pr.io.bag import PathsLike, open_bag
from slam_pr.io.gnss import GPS_TXT_GAP_NS, nearest_stamp, positions_at
from slam_pr.io.tum import format_seconds_ns, read_tum
from slam_pr.mapping.submaps import SubmapParams
from slam_pr.trajectory import PoseInterpolator, deskew_scan

TRAJECTORY = "trajectory.tum"
SEGMENTS = "segments.json"
CONFIG = "config.yaml"
RUN_INFO = "run.json"
EXPORT_INFO = "export.json"
GNSS_TOPIC = "/gnss"
MERGE_DISTANCE = 1.0
"""m of path either side of a scan merged into its cloud. A 16-beam scan has 10-15k points and a
robot in a row moves 0.13 m a scan, so this gathers about 16 scans: past 100k points after the
voxel filter, which :attr:`MergeParams.max_points` then cuts to."""

Cloud = Literal["auto", "scan", "merged"]
Progress = Callable[..., None]


@dataclass(frozen=True)
class MergeParams:
    """How ``cloud="merged"`` builds a cloud (its path window is ``merge_distance``)."""

    max_points: int = SubmapParams().merge_points  # ON23: ~100k
    radius: float = SubmapParams().radius  # m (horizontal) around the scan
    voxel: float = 0.05  # m; 0 keeps every point
    max_window: int = 50  # scans either side at most (a robot at rest)


# --- labels, GNSS ---------------------------------------------------------------------------------


def _map_config(map_dir: Path):
    """The map's settings (``config.yaml``), or the defaults when the file is absent."""
    from slam_pr.config_io import load_model
    from slam_pr.mapping.config import MapConfig

    path = map_dir / CONFIG
    return load_model(MapConfig, path) if path.is_file() else MapConfig()


def _keypose_indices(positions: np.ndarray, params: SubmapParams) -> np.ndarray:
    """Scan indices that start a sub-map, as :class:`SubmapBuilder` cuts them (distance or count)."""
    starts, start_path, path, count = [0], 0.0, 0.0, 1
    for i in range(1, len(positions)):
        path += float(np.linalg.norm(positions[i] - positions[i - 1]))
        if path - start_path >= params.distance or count >= params.max_scans:
            starts.append(i)
            start_path, count = path, 0
        count += 1
    return np.asarray(starts, dtype=np.int64)


def _labels(reader, stamps: np.ndarray, poses: np.ndarray, map_dir: Path, map_cfg, segments_file: str | Path | None,
            gnss_topic: str) -> tuple[np.ndarray, str]:
    """Segment id per scan and where they came from (``map_cfg``: the map's settings)."""
    from slam_pr.mapping.segment_source import load_segments_file
    from slam_pr.segments import Segments

    positions = poses[:, :3, 3]
    path = Path(segments_file) if segments_file is not None else map_dir / SEGMENTS
    if segments_file is not None or path.is_file():
        data = load_segments_file(path)
        if not isinstance(data, Segments):  # HORTO row boxes: applied to the map-frame positions
            return data.label(positions), str(path)
        if data.frame == "enu":
            labels = _gnss_labels(reader, stamps, poses, data, path, gnss_topic, map_cfg.gnss)
            return labels, f"{path}, placed by {gnss_topic}"
        T_frame_map = np.eye(4)
        if data.frame != "map":
            from slam_pr.mapping.map_bag import _ground_truth_T_frame_map

            # the map frame: KISS-ICP's first scan's, or a given odometry's
            T_frame_map = _ground_truth_T_frame_map(reader, data.frame, path, PoseInterpolator(stamps, poses))
        xy = (positions @ T_frame_map[:3, :3].T + T_frame_map[:3, 3])[:, :2]
        return data.label(xy), str(path)
    # As the mapping pipeline does without a file: rows and headlands from the keyposes (one per
    # sub-map), here of the optimised trajectory; each scan takes the segment polygon it lies in.
    from slam_pr.mapping.row_segmenter import RowSegmenter

    segmenter = RowSegmenter(map_cfg.segments)
    for k in _keypose_indices(positions, map_cfg.submaps):
        segmenter.add(poses[k])
    return segmenter.segments().label(positions[:, :2]), "derived from the trajectory"


def _gnss_labels(reader, stamps: np.ndarray, poses: np.ndarray, segments, path: Path, topic: str,
                 params) -> np.ndarray:
    """Labels of ``enu`` segments placed as ``slam-pr map`` places them (:class:`GnssSegments`,
    with the map's ``gnss`` settings), with every scan a keypose: the fix within
    ``max_fix_gap_s`` of a scan places it, a fit the others."""
    from slam_pr.mapping.map_bag import _gnss_fixes, check_fixes_near, enu_datum
    from slam_pr.mapping.segment_source import GnssSegments

    fixes = _gnss_fixes(reader, topic, f"the segments of {path} are placed by GNSS", enu_datum(segments, path),
                        placing=True, covariance=False)[::-1]
    check_fixes_near(segments, fixes, path, reader, topic)
    fix_stamps = np.array([f[0] for f in fixes], dtype=np.int64) - round(params.time_offset_s * 1e9)
    source = GnssSegments(segments, params)
    for k, pose in enumerate(poses):
        source.add(pose)
    nearest = nearest_stamp(fix_stamps, stamps)
    for k in np.flatnonzero(np.abs(fix_stamps[nearest] - stamps) <= round(params.max_fix_gap_s * 1e9)):
        source.add_fix(int(k), *fixes[nearest[k]][1:])
    return source.labels()


def _gps(reader, topic: str, stamps_ns: np.ndarray, time_offset_s: float = 0.0) -> tuple[np.ndarray | None, dict | None]:
    """ENU (m, datum = first fix) at each stamp (:func:`slam_pr.io.gnss.positions_at`, gaps up to
    ``GPS_TXT_GAP_NS``), the fixes' stamps taken to the scans' clock by ``time_offset_s``
    (``gnss.time_offset_s``); None without fixes."""
    if topic not in reader.topics:
        return None, None
    from slam_pr.io.reference import read_navsatfix

    rec = read_navsatfix(reader, topic)
    if len(rec) == 0:
        return None, None
    enu, datum = rec.enu()  # up is NaN for a fix without altitude
    return positions_at(rec.stamps_ns - round(time_offset_s * 1e9), enu, stamps_ns, GPS_TXT_GAP_NS), datum.to_dict()


# --- clouds ---------------------------------------------------------------------------------------


def _matched_scans(reader, stamps_ns: np.ndarray, bag_name: str, trajectory_file: Path,
                   skip_bad: bool, skipped: list[int]) -> Iterator:
    """The bag's scans, one per trajectory stamp in order; a mismatch is an InputError."""
    j = 0
    n = len(stamps_ns)
    for scan in reader:
        stamp = scan.stamp_ns
        if j < n and stamp == stamps_ns[j]:
            j += 1
            yield scan
            continue
        if j < n and stamp > stamps_ns[j]:
            raise InputError(
                f"no scan of the bag has the stamp {format_seconds_ns(int(stamps_ns[j]))} of pose {j} of "
                f"{trajectory_file} (the bag has {format_seconds_ns(stamp)} next): the map was not made from this bag",
                file=bag_name, topic=reader.pointcloud_topic,
            )
        if skip_bad:
            skipped.append(stamp)
            continue
        raise InputError(
            f"scan stamped {format_seconds_ns(stamp)} has no pose in {trajectory_file}"
            + (" (it ends before)" if j >= n else "") + ": the map was not made from this bag",
            file=bag_name, topic=reader.pointcloud_topic,
        )
    if j < n:
        raise InputError(
            f"the bag ends before pose {j} of {n} in {trajectory_file} "
            f"(stamp {format_seconds_ns(int(stamps_ns[j]))}): the map was not made from this bag",
            file=bag_name, topic=reader.pointcloud_topic,
        )


def _described_cloud(map_dir: Path, map_cfg, first_scan_points: int) -> Literal["scan", "merged"]:
    """The kind of cloud the map described: ``descriptor_input`` of its ``run.json``; for a map
    that does not record it, what its config's ``submaps`` give for the first scan
    (:meth:`slam_pr.mapping.submaps.SubmapParams.described_cloud`)."""
    run_file, kind = map_dir / RUN_INFO, None
    if run_file.is_file():
        try:
            run = json.loads(run_file.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as e:
            raise InputError(f"unreadable ({e}): pass --cloud scan or merged", file=run_file) from None
        kind = run.get("descriptor_input") if isinstance(run, dict) else None
    return kind if kind in ("scan", "merged") else map_cfg.submaps.described_cloud(first_scan_points)


def _deskewed(scans: Iterator, poses: np.ndarray, trajectory: PoseInterpolator) -> Iterator[np.ndarray]:
    """(N, 4) float32 x y z intensity per scan, deskewed into its stamp's frame."""
    for k, scan in enumerate(scans):
        yield deskew_scan(scan, poses[k], trajectory)


def merge_windows(path: np.ndarray, distance: float, max_window: int) -> tuple[np.ndarray, np.ndarray]:
    """First and last (inclusive) scan of each scan's window: within ``distance`` m of path and
    ``max_window`` scans. Both are non-decreasing, so the window slides."""
    n = len(path)
    i = np.arange(n)
    lo = np.maximum(np.searchsorted(path, path - distance, side="left"), i - max_window)
    hi = np.minimum(np.searchsorted(path, path + distance, side="right") - 1, i + max_window)
    return np.minimum(lo, i), np.maximum(hi, i)


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _merged(clouds: Iterator[np.ndarray], poses: np.ndarray, path: np.ndarray, distance: float,
            params: MergeParams) -> Iterator[np.ndarray]:
    """For each scan, its window of deskewed scans merged in its frame (see the module docstring)."""
    from pr_model.sparse.tensor import sparse_quantize

    lo, hi = merge_windows(path, distance, params.max_window)
    buffer: dict[int, np.ndarray] = {}
    read = 0
    for i in range(len(poses)):
        while read <= hi[i]:
            cloud = next(clouds, None)
            if cloud is None:  # not expected: the scans are matched one to one with the poses
                raise RuntimeError(f"{read} clouds for {len(poses)} poses")
            buffer[read] = cloud
            read += 1
        for k in [k for k in buffer if k < lo[i]]:
            del buffer[k]
        window = np.arange(lo[i], hi[i] + 1)
        order = window[np.lexsort((np.abs(window - i), np.abs(path[window] - path[i])))]  # i first
        to_i = invert(poses[i])
        parts, total = [], 0
        for j in order:
            cloud = buffer[int(j)]
            rel = to_i @ poses[j]
            # einsum: BLAS matmul with an inner size of 3 is several times slower here
            xyz = np.einsum("ij,nj->ni", rel[:3, :3], cloud[:, :3].astype(np.float64)) + rel[:3, 3]
            near = np.hypot(xyz[:, 0], xyz[:, 1]) <= params.radius
            parts.append(np.column_stack([xyz[near], cloud[near, 3]]).astype(np.float32))
            total += len(parts[-1])
            if total >= 2 * params.max_points:  # the voxel filter will not halve it
                break
        merged = np.concatenate(parts)
        if params.voxel > 0 and len(merged):
            with _torch_threads(1):  # one cloud is a small problem: threads only contend
                _, _, first = sparse_quantize(merged[:, :3], params.voxel)
            merged = merged[np.sort(first)]  # nearest scans first, as gathered
        yield merged[: params.max_points]


# --- the export -----------------------------------------------------------------------------------


def check_export_dir(out_dir: str | Path, *, overwrite: bool = False, protect: Iterable[str | Path] = ()) -> None:
    """Refuse an output folder that is not empty (unless ``overwrite``), or that is, or holds,
    one of the ``protect`` paths (the map, the bag), which replacing it would delete.

    Raises:
        ConfigError: naming the folder.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: exists and is not a folder")
    target = out.resolve()
    for p in protect:
        p = Path(p).resolve()
        if p == target or target in p.parents:
            raise ConfigError(f"{out}: the export would replace {p}; choose another output folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ConfigError(f"{out}: exists and is not empty (pass --overwrite / overwrite=True to replace it)")


def export_horto(
    bag: PathsLike,
    map_dir: str | Path,
    out_dir: str | Path,
    *,
    cloud: Cloud = "auto",
    topic: str | None = None,
    segments_file: str | Path | None = None,
    merge_distance: float = MERGE_DISTANCE,
    merge: MergeParams | None = None,
    tuples: TupleParams = TupleParams(),
    loop_range: float = 10.0,
    gnss_topic: str = GNSS_TOPIC,
    skip_bad: bool = False,
    progress: Progress | None = None,
    overwrite: bool = False,
) -> HortoSequence:
    """Write the mapped ``bag`` as a HORTO-3DLM sequence in ``out_dir`` (see the module docstring).

    Args:
        bag: the bag (or split bags) given to ``slam-pr map``.
        map_dir: that run's output folder (``trajectory.tum``; ``segments.json`` and ``config.yaml``
            when present).
        cloud: ``"scan"`` (one deskewed scan per pose), ``"merged"`` (ON23-style merged clouds), or
            ``"auto"``: the kind of cloud the map's descriptors were made from (its ``run.json``), so
            that a model trained on the export describes what ``slam-pr map`` gives it.
        topic: PointCloud2 topic; default the bag's only one.
        segments_file: ``segments.json`` (any frame; ``world`` is placed with the bag's
            ``/ground_truth``) or HORTO row boxes; default ``map_dir/segments.json``, else segments
            derived from the trajectory.
        merge_distance: m of path either side of a scan merged into its cloud (``"merged"``).
        merge: the other settings of merged clouds; None: the map's ``submaps.merge_points`` and
            ``submaps.radius``, with the :class:`MergeParams` defaults for the rest.
        tuples: radii and spacing of ``triplet/`` (its file name follows them); ``revisit_gap`` also
            applies to ``eval/``.
        loop_range: m; positives of ``eval/ground_truth_loop_range_{loop_range}m.pkl``.
        gnss_topic: NavSatFix topic for ``gps.txt`` (left out when the bag has none).
        skip_bad: skip bad messages, and bag scans the map does not have.
        progress: called as ``progress(done, total, info)`` after each cloud.
        overwrite: replace a non-empty ``out_dir`` (otherwise an error).

    Raises:
        InputError: no ``trajectory.tum``, a bag that is not the one mapped, bad segments.
        ConfigError: bad settings, or a non-empty ``out_dir`` without ``overwrite``.
    """
    start = time.perf_counter()
    if cloud not in ("auto", "scan", "merged"):
        raise ConfigError(f"cloud must be 'auto', 'scan' or 'merged', not {cloud!r}")
    map_dir, out = Path(map_dir), Path(out_dir)
    map_cfg = _map_config(map_dir)  # the defaults where there is no config.yaml (or no map_dir: an error below)
    if merge is None:
        merge = MergeParams(max_points=map_cfg.submaps.merge_points, radius=map_cfg.submaps.radius)
    if not merge_distance >= 0 or merge.max_points < 1 or merge.radius <= 0 or merge.voxel < 0 or merge.max_window < 0:
        raise ConfigError(f"invalid merge settings: merge_distance={merge_distance}, {merge}")
    if not loop_range > 0:
        raise ConfigError(f"loop_range must be > 0 m, not {loop_range}")
    bag_paths = [Path(bag)] if isinstance(bag, (str, Path)) else [Path(p) for p in bag]
    if not map_dir.is_dir():
        raise InputError("no such map folder (the output folder of slam-pr map)", file=map_dir)
    trajectory_file = map_dir / TRAJECTORY
    if not trajectory_file.is_file():
        raise InputError(f"no {TRAJECTORY} here: not the output folder of slam-pr map", file=map_dir)
    check_export_dir(out, overwrite=overwrite, protect=[map_dir, *bag_paths])
    stamps, poses = read_tum(trajectory_file)
    if len(stamps) == 0:
        raise InputError("holds no poses", file=trajectory_file)
    positions = poses[:, :3, 3]
    path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
    skipped: list[int] = []

    with open_bag(bag, topic=topic, skip_bad=skip_bad) as reader:
        labels, label_source = _labels(reader, stamps, poses, map_dir, map_cfg, segments_file, gnss_topic)
        gps, datum = _gps(reader, gnss_topic, stamps, map_cfg.gnss.time_offset_s)
        triplets = build_triplets(positions, labels, tuples)
        loops = loop_ground_truth(positions, labels, loop_range, tuples.revisit_gap)

        interpolator = PoseInterpolator(stamps, poses)
        scans = _matched_scans(reader, stamps, reader.name, trajectory_file, skip_bad, skipped)
        if cloud == "auto":
            first = next(scans)  # the bag ends before the first pose: an InputError
            cloud = _described_cloud(map_dir, map_cfg, len(first.points))
            scans = itertools.chain([first], scans)
        clouds = _deskewed(scans, poses, interpolator)
        if cloud == "merged":
            clouds = _merged(clouds, poses, path, merge_distance, merge)

        def reported(items: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
            for done, c in enumerate(items, start=1):
                yield c
                if progress is not None:
                    progress(done, len(stamps), f"{len(c)} points")

        info = {
            "bag": [str(p) for p in reader.paths],
            "topic": reader.pointcloud_topic,
            "map": str(map_dir),
            "trajectory": str(trajectory_file),
            "cloud": cloud,
            "deskew": "per-point times along trajectory.tum (slerp + lerp between its poses)",
            "frame": "poses in the map frame (the first scan's odometry frame); clouds in the sensor frame at header.stamp",
            **({"merge": {"distance_m": merge_distance, **asdict(merge)}} if cloud == "merged" else {}),
            "labels": label_source,
            "gps": None if datum is None else {"frame": "ENU at datum (the bag's first fix)", "topic": gnss_topic,
                                                "datum": datum, "scans_without_fix": int(np.isnan(gps[:, 0]).sum()),
                                                "max_fix_gap_s": GPS_TXT_GAP_NS / 1e9,
                                                "time_offset_s": map_cfg.gnss.time_offset_s,
                                                "positions": "the antenna's, as fixed (gnss.lever_arm_m not taken off)"},
            "tuples": {**asdict(tuples), "file": tuples.file_name()},
            "eval": {"loop_range_m": loop_range, "revisit_gap": tuples.revisit_gap, "file": eval_name(loop_range)},
            "counts": {"scans": int(len(stamps)), "triplet_anchors": int(len(triplets.anchors)),
                       "eval_queries": int(len(loops.anchors)),
                       "segments": int(len(np.unique(labels[labels >= 0]))),
                       "outside_segments": int(np.sum(labels < 0))},
        }
        # write_sequence builds its folder atomically; wrapping it in a second temporary folder
        # lets export.json arrive in the same move.
        with atomic_path(out, directory=True) as tmp:
            write_sequence(
                tmp, reported(clouds), poses, timestamps=stamps, labels=labels, gps=gps,
                triplets={tuples.file_name(): triplets}, eval={eval_name(loop_range): loops}, overwrite=True,
            )
            info["counts"]["skipped_bag_scans"] = len(skipped) + reader.skipped.count
            info["seconds"] = round(time.perf_counter() - start, 3)
            atomic_write_text(tmp / EXPORT_INFO, json.dumps(info, indent=1) + "\n")
    return read_sequence(out)


def read_export_info(seq: HortoSequence | str | Path) -> dict:
    """``export.json`` of an exported sequence (empty when absent)."""
    root = seq.root if isinstance(seq, HortoSequence) else Path(seq)
    path = root / EXPORT_INFO
    return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}


__all__ = ["MERGE_DISTANCE", "MergeParams", "check_export_dir", "export_horto",
           "merge_windows", "read_export_info"]
