"""What ``slam-pr map`` writes. All files are written only after mapping has finished, first
into a staging folder inside the output folder and then moved in, so an interrupted run, or one
that fails while writing (a full disk), leaves the output folder as it was. Files of an earlier
run's evaluation (``evaluation.json``, ``report.md`` and its figures), which describe the earlier
trajectory, are removed with the earlier run's outputs: the folder holds one run's files, or
the earlier run's as they were (see :func:`write_outputs`).

- ``odometry.tum``, ``trajectory.tum``: one pose per scan at ``header.stamp`` (KISS-ICP alone,
  and after loop closure; with ``refine.rounds``, after refinement too:
  :mod:`slam_pr.mapping.refinement`; then smoothed over ``output.smoothing_s``:
  :func:`slam_pr.trajectory.smoothed`).
- ``loops.csv``: every verified candidate, accepted or not; the tests a rejected one failed
  (``failed``: ``overlap+rmse``), and what they found (``reason``).
- ``graph.g2o``: the pose graph. ``map.ply``: the optimised map, voxel-downsampled.
- ``map.png``: a top view of it: the map's points, the segments, the odometry and the
  loop-closed trajectory, and the loops (accepted and rejected).
- ``segments.json``: the segments used, in the map frame (when polygons exist).
- ``config.yaml``: every setting. ``run.json``: timings per stage, counts, peak memory.
"""

from __future__ import annotations

import csv
import errno
import io
import json
import os
import resource
import shutil
import tempfile
from pathlib import Path

import numpy as np
import yaml

from pr_model.atomic import atomic_write_bytes, atomic_write_text, replace_together
from slam_pr.io.tum import write_tum
from slam_pr.mapping.loop_closure import LoopClosure, MapResult
from slam_pr.plots import plot_map

LOOP_COLUMNS = [
    "query", "match", "query_scan", "match_scan", "query_stamp", "match_stamp", "rank", "descriptor_distance",
    "query_segment", "match_segment", "fitness", "overlap", "rmse", "degeneracy", "weight", "accepted", "failed",
    "reason", "x", "y", "z", "yaw_deg",
]


def peak_memory_mb() -> float:
    """This process's peak resident memory so far (Linux ru_maxrss is in kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def loops_csv(lc: LoopClosure) -> str:
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(LOOP_COLUMNS)
    for loop in lc.loops:
        t = loop.T_match_query
        w.writerow([
            loop.query, loop.match, loop.query_scan, loop.match_scan, lc.stamps_ns[loop.query_scan],
            lc.stamps_ns[loop.match_scan], loop.rank, f"{loop.descriptor_distance:.6g}", loop.query_segment,
            loop.match_segment, f"{loop.fitness:.4f}", f"{loop.overlap:.4f}", f"{loop.rmse:.4f}",
            f"{loop.degeneracy:.4g}", "" if np.isnan(loop.weight) else f"{loop.weight:.4f}", int(loop.accepted),
            "+".join(loop.failed), loop.reason, f"{t[0, 3]:.4f}", f"{t[1, 3]:.4f}", f"{t[2, 3]:.4f}",
            f"{np.degrees(np.arctan2(t[1, 0], t[0, 0])):.3f}",
        ])
    return out.getvalue()


def ply_bytes(points: np.ndarray) -> bytes:
    """Binary little-endian PLY of (N, 3) float32 vertices."""
    points = np.ascontiguousarray(points, dtype="<f4")
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment slam-pr map\n"
        f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    return header.encode("ascii") + points.tobytes()


def global_map(lc: LoopClosure, keyposes: np.ndarray, voxel: float) -> np.ndarray:
    """Every sub-map cloud at its optimised keypose, downsampled to ``voxel``. The map is folded
    in as it grows, so memory stays near the size of the final map."""
    from kiss_icp.voxelization import voxel_down_sample

    merged = np.zeros((0, 3))
    parts: list[np.ndarray] = []
    for sub, pose in zip(lc.submaps, keyposes):
        if sub.cloud is not None and len(sub.cloud):
            parts.append(voxel_down_sample(sub.cloud.astype(np.float64) @ pose[:3, :3].T + pose[:3, 3], voxel))
        if sum(len(p) for p in parts) > max(len(merged), 1_000_000):
            merged = voxel_down_sample(np.concatenate([merged, *parts]), voxel)
            parts = []
    if parts:
        merged = voxel_down_sample(np.concatenate([merged, *parts]), voxel)
    return np.asarray(merged, dtype=np.float32).reshape(-1, 3)


# Written by ``slam-pr evaluate`` (or by an earlier ``slam-pr map``) into a map folder: they
# describe the trajectory of the run that was there, so a new run removes them.
STALE = ("evaluation.json", "report.md", "top_view.png", "translation_error.png")
#: every file a run writes; ``segments.json`` only when there are polygons
OUTPUTS = ("odometry.tum", "trajectory.tum", "loops.csv", "graph.g2o", "map.ply", "map.png", "segments.json",
           "config.yaml", "run.json")


def write_outputs(out_dir: str | Path, lc: LoopClosure, result: MapResult, run: dict) -> dict[str, Path]:
    """Write every output of a finished run into ``out_dir``; returns the paths written.
    ``run.json`` is written last, with the peak memory including building the global map.

    The outputs replace an earlier run's as one set (:func:`pr_model.atomic.replace_together`):
    written into a staging folder, then moved in, the earlier run's files (its outputs, and the
    :data:`STALE` evaluation files) moved aside and put back if anything fails, so the folder
    never holds a mix of two runs (an earlier ``segments.json`` beside a run that derived its
    segments, say)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name in OUTPUTS + STALE:
        if (out / name).is_dir() and not (out / name).is_symlink():
            raise IsADirectoryError(errno.EISDIR, "is a folder, where slam-pr map writes a file; move it away",
                                    str(out / name))
    staging = Path(tempfile.mkdtemp(prefix=".slam-pr-map.tmp-", dir=out))
    try:
        staged = _write(staging, lc, result, run)
        for path in staged.values():
            os.chmod(path, 0o644)
        replace_together(out, staged, replaces=OUTPUTS + STALE)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return {name: out / name for name in staged}


def _write(out: Path, lc: LoopClosure, result: MapResult, run: dict) -> dict[str, Path]:
    paths = {name: out / name for name in (
        "odometry.tum", "trajectory.tum", "loops.csv", "graph.g2o", "map.ply", "map.png", "config.yaml", "run.json")}
    write_tum(paths["odometry.tum"], result.stamps_ns, result.odometry)
    write_tum(paths["trajectory.tum"], result.stamps_ns, result.poses)
    atomic_write_text(paths["loops.csv"], loops_csv(lc))
    lc.graph.write_g2o(paths["graph.g2o"])
    points = global_map(lc, result.keyposes, lc.config.output.map_voxel)
    atomic_write_bytes(paths["map.ply"], ply_bytes(points))
    segments = lc.segments.polygons()
    plot_map(paths["map.png"], points, result.odometry[:, :2, 3], result.poses[:, :2, 3], _loop_lines(lc, result),
             segments, f"{len(result.stamps_ns)} scans: {lc.num_accepted} loops accepted of {len(lc.loops)} verified")
    if segments is not None and len(segments):
        paths["segments.json"] = out / "segments.json"
        segments.save(paths["segments.json"])
    atomic_write_text(paths["config.yaml"], yaml.safe_dump(lc.config.model_dump(mode="json"), sort_keys=False))
    run["peak_memory_mb"] = round(peak_memory_mb(), 1)
    atomic_write_text(paths["run.json"], json.dumps(run, indent=1) + "\n")
    return paths


def _loop_lines(lc: LoopClosure, result: MapResult) -> dict[str, list]:
    """Each verified loop as the optimised positions of its two keypose scans, accepted or rejected."""
    xy = result.poses[:, :2, 3]
    groups: dict[str, list] = {"unjudged": [], "rejected": []}
    for loop in lc.loops:
        groups["unjudged" if loop.accepted else "rejected"].append([xy[loop.query_scan], xy[loop.match_scan]])
    return groups

