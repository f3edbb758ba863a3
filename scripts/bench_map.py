"""Mapping benchmark (a benchmark, not a test): slam-pr against KISS-ICP and KISS-SLAM on the
same simulated bags, in the same run.

    python scripts/bench_map.py [--sequences orchard greenhouse] [--systems kiss-icp slam-pr kiss-slam]
                                [--max-scans N] [--work out/bench_map] [--splitting-distance 20] [--repeats N]

Sequences (simulated once into ``--work`` and reused while their settings do not change):

- ``orchard``: ``SimConfig()`` defaults (orchard world, VLP-32, 2 laps, RTK GNSS in the bag,
  unused here).
- ``greenhouse``: greenhouse world, VLP-32, 2 laps, GNSS-denied (``gnss.mode`` auto = none
  indoors). VLP-32 for both, so that every system sees the same sensor; its ``header.stamp``
  is the end of the sweep.
- ``orchard-gaps``: the orchard with 12 gaps of 2 s in the recording (``recording.gaps``:
  sweeps a recorder dropped, about 8 % of them), not in the default run. ``kiss-icp`` there is
  plain KISS-ICP, as the other systems see it; slam-pr bridges the gaps (docs/mapping.md, "Missing scans").
- ``orchard-foliage``: the orchard with 60 % of the leaf returns mixed pixels
  (``sensor.mixed_pixels``: blends of a leaf's edge with what lies behind it), not in the
  default run. Plain KISS-ICP registers them; slam-pr here maps with ``odometry.mixed_pixels:
  true`` (``SEQUENCE_MAP_SETTINGS``), which leaves them out of its odometry (docs/mapping.md, "Mixed
  pixels"); its default ``odometry.local_map_scans`` keeps the first lap's drifted points out of
  the second lap's local map.

Systems, each in its own child process (its time and peak memory, ``VmHWM`` since its exec,
are its own; ``wait4``'s ``ru_maxrss`` only for a child that died; one that crashes or runs past
``--timeout`` is reported as failed and the others still run):

- ``kiss-icp``: plain KISS-ICP alone over the bag: slam-pr's :class:`Odometry` with KISS-ICP's
  own motion model and every return registered (``PLAIN_KISS_ICP``: exactly ``KissICP.register_frame``)
  and slam-pr's range and voxel settings. The reference for the time budget (slam-pr <= 1.5x).
  slam-pr's own odometry (averaged motion, re-deskewing) is in its ``odometry.tum``.
- ``slam-pr``: ``map_bag`` with the default ``MapConfig()`` and the sequence's ``segments.json``.
- ``slam-pr-derived``: the same without a segments file (segments derived from the trajectory).
- ``slam-pr-global``: segments file, segment constraint off (``candidates.same_segment=False``).
- ``kiss-slam``: KISS-SLAM 0.0.2 (``KissSLAM.process_scan`` per scan, then the last node, then
  ``fine_grained_optimization`` as its pipeline does). Fair settings: its KISS-ICP odometry gets
  slam-pr's odometry settings (max range 50 m, min range 1 m, voxel 1 m, 20 points per voxel,
  initial threshold 2 m, min motion 0.1 m, 500 iterations, same threads); its local maps are
  split every ``--splitting-distance`` m (default 20; its default 100 m is longer than an
  orchard row); loop detector, local-map voxel and optimiser keep its defaults. Timestamps: the
  per-point times normalised to [0, 1]; KISS-ICP 1.3 deskews to the latest point (checked:
  points at the maximum time are left where they are), so its poses are at the sweep end, and
  they are moved to ``header.stamp`` with the scan's constant-velocity motion exactly as
  slam-pr's Odometry does (a no-op for the VLP-32, stamped at the sweep end).

Every time (``time s``) is measured inside the child from opening the bag to the outputs
written (imports and model download excluded); ``process s`` is the child's whole wall time.
``--repeats N`` runs the systems N times over, round by round (every system once, then again),
so that a slower spell of a shared machine falls on all of them alike; the tables give each
system's median time and the ratio of the medians, the JSON every time (``times_s``). The
metrics come from the first round (runs of one bag measured so far differed by one loop at most).

Metrics against ``ground_truth.tum`` (sensor pose per scan at ``header.stamp``), associated by
exact stamp: ATE (translation) RMSE and max after SE(3) Umeyama alignment (evo); accepted loops;
false loops: accepted loops whose registered relative pose differs from the ground truth's
``inv(GT[match]) @ GT[query]`` by more than 0.5 m in translation or 2 degrees in yaw (yaw only:
``loops.csv`` stores x, y, z and yaw; the terrain is near flat). KISS-SLAM's closures are checked
the same way: its local maps are mapped to the scans of their keyposes, and its constraint is
``T_query_ref`` (ICP of the reference local map onto the query one, both in their keypose
frames); the full rotation angle is reported too.

Writes ``bench_map.json`` and ``bench_map.md`` into ``--work``.
"""

from __future__ import annotations

import argparse
import copy
import csv
import datetime as dt
import json
import os
import platform
import shlex
import signal
import statistics
import subprocess
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from pr_model.atomic import atomic_write_json, atomic_write_text
from slam_pr.evaluation.loops import (
    FALSE_TRANSLATION_M, FALSE_YAW_DEG, is_false_loop, loop_errors, relative_error, yaw_deg,
)
from slam_pr.geometry import rotation_angle_deg

SEQUENCES = ("orchard", "greenhouse", "orchard-gaps", "orchard-foliage")
DEFAULT_SEQUENCES = ("orchard", "greenhouse")
# Settings the slam-pr systems map a sequence with, over MapConfig()'s defaults.
SEQUENCE_MAP_SETTINGS = {"orchard-foliage": {"odometry": {"mixed_pixels": True}}}
SYSTEMS = ("kiss-icp", "slam-pr", "slam-pr-derived", "slam-pr-global", "kiss-slam")
DEFAULT_SYSTEMS = ("kiss-icp", "slam-pr", "kiss-slam")
SKIPPED_KISS_SLAM = "skipped: kiss-slam not installed (pip install -e '.[peers]')"
LABELS = {
    "kiss-icp": "kiss-icp (odometry)",
    "slam-pr": "slam-pr",
    "slam-pr-derived": "slam-pr (no segments file)",
    "slam-pr-global": "slam-pr (segment constraint off)",
    "kiss-slam": "kiss-slam",
}
GOAL_ATE_RATIO = 0.5
GOAL_TIME_RATIO = 1.5


# --- pure helpers (tested in tests/test_bench_map.py; the loop test itself is slam_pr.evaluation.loops) ---


def local_odometry_error(gt_by_stamp: dict[int, np.ndarray], stamps: np.ndarray, poses: np.ndarray, i: int,
                         span: int = 10) -> float | None:
    """How far (m) the odometry's motion between scan ``i`` and the scans ``span`` before and after
    it is from the ground truth's: large where the odometry glitched near scan ``i``."""
    if int(stamps[i]) not in gt_by_stamp:
        return None
    g_i, worst = gt_by_stamp[int(stamps[i])], 0.0
    for j in (i - span, i + span):
        if 0 <= j < len(stamps) and int(stamps[j]) in gt_by_stamp:
            est = np.linalg.inv(poses[i]) @ poses[j]
            ref = np.linalg.inv(g_i) @ gt_by_stamp[int(stamps[j])]
            worst = max(worst, float(np.linalg.norm(est[:3, 3] - ref[:3, 3])))
    return worst


def ate(gt_stamps: np.ndarray, gt_poses: np.ndarray, est_stamps: np.ndarray, est_poses: np.ndarray) -> dict:
    """ATE (translation part) after SE(3) alignment of the estimate onto the ground truth, on the
    scans whose stamps match exactly. Returns rmse, max, mean (m) and the number matched."""
    from evo.core.metrics import PoseRelation
    from evo.core.trajectory import PoseTrajectory3D
    from evo.main_ape import ape

    index = {int(s): i for i, s in enumerate(gt_stamps)}
    pairs = [(index[int(s)], j) for j, s in enumerate(est_stamps) if int(s) in index]
    if len(pairs) < 3:
        raise ValueError(f"only {len(pairs)} estimated poses have a ground-truth stamp")
    gi, ej = (np.array(v) for v in zip(*pairs))
    seconds = np.asarray(gt_stamps)[gi].astype(np.float64) * 1e-9
    ref = PoseTrajectory3D(poses_se3=list(np.asarray(gt_poses)[gi]), timestamps=seconds)
    est = PoseTrajectory3D(poses_se3=list(np.asarray(est_poses)[ej]), timestamps=seconds.copy())
    result = ape(copy.deepcopy(ref), copy.deepcopy(est), PoseRelation.translation_part, align=True)
    stats = result.stats
    return {"rmse": float(stats["rmse"]), "max": float(stats["max"]), "mean": float(stats["mean"]),
            "matched": len(pairs), "estimated": len(est_stamps)}


# --- sequences --------------------------------------------------------------------------------


def sequence_config(name: str, max_scans: int | None):
    from slam_pr.sim.config import RecordingParams, SensorParams, SimConfig, WorldParams

    if name == "orchard":
        cfg = SimConfig()
    elif name == "orchard-gaps":
        cfg = SimConfig(recording=RecordingParams(gaps=12, gap_length=2.0))
    elif name == "orchard-foliage":
        cfg = SimConfig(sensor=SensorParams(mixed_pixels=0.6))
    elif name == "greenhouse":
        cfg = SimConfig(world=WorldParams(kind="greenhouse"), sensor=SensorParams(name="vlp32"))
    else:
        raise ValueError(f"unknown sequence {name!r}")
    return cfg.model_copy(update={"max_scans": max_scans})


def prepare_sequence(name: str, max_scans: int | None, work: Path) -> dict:
    """Simulate a sequence into ``work`` unless an identical one is already there."""
    folder = work / (name if max_scans is None else f"{name}_{max_scans}scans")
    return simulate_cached(name, sequence_config(name, max_scans), folder)


def simulate_cached(name: str, cfg, folder: Path) -> dict:
    """Simulate the ``SimConfig`` ``cfg`` into ``folder`` unless the same simulation is already
    there (``bench_sequence.json`` holds its config); the sequence's facts (also used by
    scripts/bench_suite.py)."""
    from slam_pr.sim.sequence import bag_path, simulate

    marker = folder / "bench_sequence.json"
    wanted = cfg.model_dump(mode="json")
    bag = bag_path(folder, cfg.resolved())
    if marker.exists() and bag.exists() and (folder / "ground_truth.tum").exists():
        info = json.loads(marker.read_text())
        if info.get("config") == wanted:
            info["reused"] = True
            return info
    print(f"[{name}] simulating into {folder} ...", flush=True)
    t0 = time.perf_counter()
    result = simulate(cfg, folder)
    info = {
        "name": name, "folder": str(folder), "bag": str(result.bag), "ground_truth": str(folder / "ground_truth.tum"),
        "segments": str(folder / "segments.json"), "config": wanted, "scans": result.num_scans,
        "path_length_m": round(result.path_length, 1), "duration_s": round(result.duration, 1),
        "world": cfg.world.kind, "sensor": cfg.sensor.name, "gnss": cfg.resolved().gnss.mode,
        "simulate_s": round(time.perf_counter() - t0, 1),
    }
    atomic_write_json(marker, info)  # the marker says "complete": never half-written
    info["reused"] = False
    return info


# --- systems (child process side) -------------------------------------------------------------


def _finite(scan):
    """Points, times and intensities of a scan without non-finite points (as LoopClosure does)."""
    points = np.asarray(scan.points, dtype=np.float64)
    ok = np.isfinite(points).all(axis=1)
    times = None if scan.times is None else np.asarray(scan.times, dtype=np.float64)
    if times is not None:
        ok &= np.isfinite(times)
        times = times[ok]
    intensity = None if scan.intensity is None else np.asarray(scan.intensity)[ok]
    return points[ok], times, intensity


def run_kiss_icp(bag: str, out: Path) -> dict:
    from slam_pr.io.bag import open_bag
    from slam_pr.io.tum import write_tum
    from slam_pr.mapping.config import MapConfig
    from slam_pr.mapping.odometry import PLAIN_KISS_ICP, Odometry

    t0 = time.perf_counter()
    odom = Odometry(MapConfig().odometry.model_copy(update=PLAIN_KISS_ICP))
    stamps, poses = [], []
    with open_bag(bag) as reader:
        for scan in reader:
            points, times, intensity = _finite(scan)
            pose = odom.register(points, times, intensity).pose
            stamps.append(scan.stamp_ns)
            poses.append(pose)
    write_tum(out / "odometry.tum", np.array(stamps, dtype=np.int64), np.array(poses))
    return {"time_s": time.perf_counter() - t0, "scans": len(stamps), "trajectory": str(out / "odometry.tum"),
            "unregistered_scans": odom.unregistered}


def run_slam_pr(bag: str, out: Path, segments: str | None, same_segment: bool = True,
                config: str | None = None) -> dict:
    """``map_bag`` with ``MapConfig()``, or the YAML ``config`` (a ``config.yaml`` / ``--config``)."""
    from slam_pr.config_io import load_model
    from slam_pr.mapping.config import MapConfig
    from slam_pr.mapping.map_bag import map_bag

    cfg = MapConfig() if config is None else load_model(MapConfig, config)
    if not same_segment:
        cfg = cfg.model_copy(update={"candidates": cfg.candidates.model_copy(update={"same_segment": False})})
    t0 = time.perf_counter()
    run = map_bag(bag, out, cfg, segments_file=segments)
    return {"time_s": time.perf_counter() - t0, "scans": len(run.result.stamps_ns),
            "trajectory": str(out / "trajectory.tum"), "odometry": str(out / "odometry.tum"),
            "loops": str(out / "loops.csv"), "run": run.run}


def kiss_slam_config(splitting_distance: float):
    """KISS-SLAM's defaults with slam-pr's odometry settings and the given local-map length."""
    from kiss_slam.config import KissSLAMConfig

    from slam_pr.mapping.odometry import OdometryParams

    p = OdometryParams()
    cfg = KissSLAMConfig()
    o = cfg.odometry
    p.apply_to_kiss(o.preprocessing, o.mapping, o.adaptive_threshold, o.registration)
    cfg.local_mapper.splitting_distance = splitting_distance
    cfg.occupancy_mapper.max_range = p.max_range
    return cfg


def run_kiss_slam(bag: str, out: Path, splitting_distance: float) -> dict:
    from kiss_slam.slam import KissSLAM

    from slam_pr.io.bag import open_bag
    from slam_pr.io.tum import write_tum
    from slam_pr.mapping.odometry import stamp_shift, sweep_times

    cfg = kiss_slam_config(splitting_distance)
    t0 = time.perf_counter()
    slam = KissSLAM(cfg)
    checks: list[dict] = []
    compute = slam.closer.compute

    def recorded(query_id, points, graph):
        is_good, ref_id, query, pose = compute(query_id, points, graph)
        if ref_id != -1:
            checks.append({"ref": int(ref_id), "query": int(query), "accepted": bool(is_good),
                           "T_query_ref": np.asarray(pose).tolist()})
        return is_good, ref_id, query, pose

    slam.closer.compute = recorded
    stamps, shifts = [], []  # shift: sweep-end pose -> pose at the stamp (body frame)
    keypose_scan = {0: 0}  # local map id -> scan whose (sweep-end) pose is its keypose
    # Its odometry alone (sweep-end poses), chained over its local maps before any closure: the
    # odometry restarts from the identity in each new local map, whose keypose is the last pose.
    odometry, chain = [], np.eye(4)
    max_range, min_range = cfg.odometry.preprocessing.max_range, cfg.odometry.preprocessing.min_range
    with open_bag(bag) as reader:
        for i, scan in enumerate(reader):
            points, times, _ = _finite(scan)
            r = np.linalg.norm(points, axis=1)
            keep = (r < max_range) & (r > min_range)
            s, norm = sweep_times(None if times is None else times[keep])
            points = np.ascontiguousarray(points[keep])
            before = slam.local_map_graph.last_id
            slam.process_scan(points, norm if norm is not None else np.zeros(0))
            if slam.local_map_graph.last_id != before:
                keypose_scan[int(slam.local_map_graph.last_id)] = i
                chain = chain @ slam.local_map_graph[before].local_trajectory[-1]
                odometry.append(chain)
            else:
                odometry.append(chain @ slam.odometry.last_pose)
            delta = slam.odometry.last_delta
            shifts.append(stamp_shift(delta, s))
            stamps.append(scan.stamp_ns)
    slam.generate_new_node()
    slam.local_map_graph.erase_last_local_map()
    _, pgo = slam.fine_grained_optimization()
    estimates = pgo.estimates()  # {scan index: sweep-end pose}; sorted here, not trusted to be
    poses = np.array([estimates[k] for k in sorted(estimates)])
    if len(poses) != len(stamps):
        raise RuntimeError(f"KISS-SLAM returned {len(poses)} poses for {len(stamps)} scans")
    at_stamp = np.array([p @ sh for p, sh in zip(poses, shifts)])
    write_tum(out / "trajectory.tum", np.array(stamps, dtype=np.int64), at_stamp)
    elapsed = time.perf_counter() - t0
    write_tum(out / "kiss_slam_odometry.tum", np.array(stamps, dtype=np.int64),
              np.array([p @ sh for p, sh in zip(odometry, shifts)]))
    for c in checks:  # scans and stamps of the two keyposes, and the keypose's sweep-end shift
        for role in ("ref", "query"):
            k = keypose_scan.get(c[role])
            c[f"{role}_scan"] = k
            c[f"{role}_stamp"] = None if k is None else int(stamps[k])
            c[f"{role}_shift"] = None if k is None else shifts[k].tolist()
    return {"time_s": elapsed, "scans": len(stamps), "trajectory": str(out / "trajectory.tum"),
            "kiss_slam_odometry": str(out / "kiss_slam_odometry.tum"),
            "closures": [[int(a), int(b)] for a, b in slam.closures], "closure_checks": checks,
            "local_maps": len(keypose_scan), "splitting_distance_m": splitting_distance,
            "config": cfg.model_dump(mode="json")}


def child_main(args) -> None:
    out = Path(args.run_out)
    out.mkdir(parents=True, exist_ok=True)
    name = args.run_system
    if name == "kiss-icp":
        res = run_kiss_icp(args.bag, out)
    elif name == "slam-pr":
        res = run_slam_pr(args.bag, out, args.segments, config=args.map_config)
    elif name == "slam-pr-derived":
        res = run_slam_pr(args.bag, out, None, config=args.map_config)
    elif name == "slam-pr-global":
        res = run_slam_pr(args.bag, out, args.segments, same_segment=False, config=args.map_config)
    elif name == "kiss-slam":
        res = run_kiss_slam(args.bag, out, args.splitting_distance)
    else:
        raise SystemExit(f"unknown system {name}")
    import resource

    res["self_peak_memory_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    res["own_peak_memory_mb"] = own_peak_memory_mb()
    atomic_write_json(out / "result.json", res)


def own_peak_memory_mb() -> float | None:
    """This process's peak RSS since its ``exec`` (``VmHWM``), MB; None where /proc is missing.
    Not ``ru_maxrss``: Linux carries the parent's peak RSS over ``fork``/``exec`` into it, so a
    child of a parent that simulated a 0.5 GB sequence reports at least 0.5 GB."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024.0, 1)
    except (OSError, ValueError, IndexError):
        pass
    return None


# --- systems (parent side) --------------------------------------------------------------------


def run_child(name: str, seq: dict, out: Path, args, extra: list[str] | tuple[str, ...] = ()) -> dict:
    """Run one system in a child process; its result plus wall time and peak RSS (its own
    ``VmHWM``; ``wait4``'s for one that died). ``extra``: more child arguments (``--map-config
    FILE``). ``args`` needs ``timeout``, ``reuse_runs`` and ``splitting_distance``."""
    out.mkdir(parents=True, exist_ok=True)
    result_file, process_file = out / "result.json", out / "process.json"
    if args.reuse_runs and result_file.exists() and process_file.exists():
        return json.loads(process_file.read_text()) | {"status": "ok", "reused": True} | json.loads(result_file.read_text())
    result_file.unlink(missing_ok=True)
    process_file.unlink(missing_ok=True)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--run-system", name, "--bag", seq["bag"],
           "--run-out", str(out), "--splitting-distance", str(args.splitting_distance), *extra]
    if Path(seq["segments"]).exists():
        cmd += ["--segments", seq["segments"]]
    log = out / "log.txt"
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=Path(__file__).resolve().parents[1])
        timed_out = False
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() - t0 > args.timeout and not timed_out:
                os.kill(proc.pid, signal.SIGKILL)
                timed_out = True
            time.sleep(0.2)
        proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    info = {"process_s": round(wall, 1), "peak_memory_mb": round(usage.ru_maxrss / 1024.0, 1),
            "returncode": proc.returncode, "log": str(log)}
    if timed_out:
        return info | {"status": "failed", "error": f"timed out after {args.timeout:.0f} s"}
    if proc.returncode != 0 or not result_file.exists():
        lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
        last = lines[-1][-300:] if lines else "no output"  # the exception, for a Python error
        return info | {"status": "failed", "error": f"exit {proc.returncode}: {last}"}
    result = json.loads(result_file.read_text())
    if result.get("own_peak_memory_mb"):  # the child's own peak, not this process's (see own_peak_memory_mb)
        info["wait4_peak_memory_mb"] = info["peak_memory_mb"]
        info["peak_memory_mb"] = result["own_peak_memory_mb"]
    atomic_write_json(process_file, info)
    return info | {"status": "ok"} | result


def evaluate(name: str, res: dict, gt_stamps, gt_poses) -> dict:
    """Metrics of one finished system against the ground truth."""
    from slam_pr.io.tum import read_tum

    gt_by_stamp = {int(s): p for s, p in zip(gt_stamps, gt_poses)}
    stamps, poses = read_tum(res["trajectory"])
    m = {"ate": ate(gt_stamps, gt_poses, stamps, poses)}
    if len(stamps) != len(gt_stamps):
        m["warning"] = f"{len(stamps)} poses for {len(gt_stamps)} ground-truth scans"
    if "odometry" in res:  # slam-pr's own KISS-ICP trajectory
        o_stamps, o_poses = read_tum(res["odometry"])
        m["odometry_ate"] = ate(gt_stamps, gt_poses, o_stamps, o_poses)
        m["_odometry"] = (o_stamps, o_poses)
    if "loops" in res:
        with open(res["loops"], newline="") as fh:
            rows = list(csv.DictReader(fh))
        loops = loop_errors(rows, gt_by_stamp)
        m["verified"] = len(rows)
        m["loops_accepted"] = len(loops)
        m["false_loops"] = sum(1 for x in loops if x["false"])
        m["loops"] = loops
        m["rejected_reasons"] = _count(r["failed"] for r in rows if int(r["accepted"]) != 1)
        rejected = loop_errors(rows, gt_by_stamp, accepted=False)
        right = [x for x in rejected if x["false"] is False]
        m["rejected_but_right"] = {"count": len(right), "of": len(rejected),
                                   "by_gates": _count(x["failed"] for x in right)}
        if "_odometry" in m:  # did the odometry glitch around the loop's keyposes?
            o_stamps, o_poses = m["_odometry"]
            where = {int(s): i for i, s in enumerate(o_stamps)}
            for x, row in zip(loops, (r for r in rows if int(r["accepted"]) == 1)):
                for role in ("query", "match"):
                    i = where.get(int(row[f"{role}_stamp"]))
                    e = None if i is None else local_odometry_error(gt_by_stamp, o_stamps, o_poses, i)
                    x[f"odometry_local_error_{role}_m"] = None if e is None else round(e, 3)
    if "closure_checks" in res:
        checks = []
        for c in res["closure_checks"]:
            rec = {k: c[k] for k in ("ref", "query", "accepted", "ref_scan", "query_scan")}
            if c["ref_stamp"] in gt_by_stamp and c["query_stamp"] in gt_by_stamp:
                # Keypose frames are at the sweep end: GT there = GT at the stamp @ inv(shift).
                g_ref = gt_by_stamp[c["ref_stamp"]] @ np.linalg.inv(np.array(c["ref_shift"]))
                g_q = gt_by_stamp[c["query_stamp"]] @ np.linalg.inv(np.array(c["query_shift"]))
                T_gt = np.linalg.inv(g_q) @ g_ref
                T = np.array(c["T_query_ref"])
                d_t, d_yaw = relative_error(T_gt, T[:3, 3], yaw_deg(T))
                rec |= {"dt_m": round(d_t, 4), "dyaw_deg": round(d_yaw, 3),
                        "drot_deg": round(rotation_angle_deg(np.linalg.inv(T_gt[:3, :3]) @ T[:3, :3]), 3),
                        "gt_distance_m": round(float(np.linalg.norm(T_gt[:3, 3])), 2),
                        "false": is_false_loop(d_t, d_yaw)}
            else:
                rec |= {"false": None}
            checks.append(rec)
        m["closure_checks"] = checks
        m["loops_accepted"] = len(res["closures"])
        m["false_loops"] = sum(1 for c in checks if c["accepted"] and c["false"])
        m["detected_rejected"] = sum(1 for c in checks if not c["accepted"])
    return m


def _count(items) -> dict:
    out: dict[str, int] = {}
    for x in items:
        out[x] = out.get(x, 0) + 1
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


# --- report -----------------------------------------------------------------------------------


def median_time(runs: list[dict]) -> dict:
    """The first of one system's rounds, with ``time_s`` the median over the rounds and
    ``times_s`` every round's time; a round that did not finish makes the whole a failure."""
    first = dict(runs[0])
    bad = next((r for r in runs if r.get("status") != "ok"), None)
    if bad is not None:
        return first if bad is runs[0] else bad | {"error": f"a later round: {bad.get('error', '?')}"}
    times = [r["time_s"] for r in runs]
    return first | {"time_s": statistics.median(times), "times_s": times}


def kiss_slam_missing(system: str) -> str | None:
    """``SKIPPED_KISS_SLAM`` for KISS-SLAM where its optional extra is not installed, else None."""
    import importlib.util

    return SKIPPED_KISS_SLAM if system == "kiss-slam" and importlib.util.find_spec("kiss_slam") is None else None


def _f(x, fmt="{:.3f}", none="-"):
    return none if x is None else fmt.format(x)


def sequence_table(seq: dict, results: dict) -> list[str]:
    ref = results.get("kiss-icp", {})
    ref_t = ref.get("time_s") if ref.get("status") == "ok" else None
    lines = [
        f"### {seq['name']}: {seq['world']} world, {seq['sensor']}, GNSS {seq['gnss']}, {seq['scans']} scans, "
        f"{seq['path_length_m']} m, {seq['duration_s']} s",
        "",
        "| system | status | ATE RMSE m | ATE max m | loops accepted | false loops | time s | scans/s | process s "
        "| peak MB | time / kiss-icp |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        if r.get("status") != "ok":
            error = str(r.get("error", "?")).replace("|", "/")
            status = error if r.get("status") == "skipped" else f"FAILED: {error}"
            lines.append(f"| {LABELS[name]} | {status} | - | - | - | - | - | - | "
                         f"{_f(r.get('process_s'), '{:.0f}')} | {_f(r.get('peak_memory_mb'), '{:.0f}')} | - |")
            continue
        a = r.get("metrics", {}).get("ate", {})
        t = r["time_s"]
        loops = r["metrics"].get("loops_accepted")
        false = r["metrics"].get("false_loops")
        lines.append(
            f"| {LABELS[name]} | ok | {_f(a.get('rmse'))} | {_f(a.get('max'))} | {_f(loops, '{}')} | "
            f"{_f(false, '{}')} | {t:.1f} | {r['scans'] / t:.1f} | {r['process_s']:.0f} | {r['peak_memory_mb']:.0f} | "
            f"{_f(t / ref_t if ref_t else None, '{:.2f}')} |"
        )
    return lines


def goals(results: dict) -> tuple[list[str], dict]:
    def ok(name):
        r = results.get(name)
        return r if r is not None and r.get("status") == "ok" and "metrics" in r else None

    ours, odo, kslam = ok("slam-pr"), ok("kiss-icp"), ok("kiss-slam")
    lines, table = ["", "| goal | figure | met |", "|---|---|---|"], {}

    def add(key, goal, figure, met):
        table[key] = {"goal": goal, "figure": figure, "met": met}
        lines.append(f"| {goal} | {figure} | {'-' if met is None else ('yes' if met else 'NO')} |")

    if ours:
        a = ours["metrics"]["ate"]["rmse"]
        o = ours["metrics"].get("odometry_ate", {}).get("rmse") or (odo["metrics"]["ate"]["rmse"] if odo else None)
        if o:
            add("ate_vs_odometry", f"ATE after <= {GOAL_ATE_RATIO} x odometry ATE",
                f"{a:.3f} m vs odometry {o:.3f} m: x{a / o:.2f}", a <= GOAL_ATE_RATIO * o)
        f = ours["metrics"]["false_loops"]
        add("false_loops", "0 false loops", f"{f} of {ours['metrics']['loops_accepted']} accepted", f == 0)
        if kslam:
            k = kslam["metrics"]["ate"]["rmse"]
            add("ate_vs_kiss_slam", "ATE lower than KISS-SLAM's", f"{a:.3f} m vs {k:.3f} m", a < k)
        if odo:
            ratio = ours["time_s"] / odo["time_s"]
            add("time", f"time <= {GOAL_TIME_RATIO} x kiss-icp",
                f"{ours['time_s']:.1f} s vs {odo['time_s']:.1f} s: x{ratio:.2f}", ratio <= GOAL_TIME_RATIO)
        mem = f"slam-pr {ours['peak_memory_mb']:.0f} MB"
        for n, r in (("kiss-icp", odo), ("kiss-slam", kslam)):
            if r:
                mem += f", {n} {r['peak_memory_mb']:.0f} MB"
        add("peak_memory", "peak memory (reported)", mem, None)
    else:
        lines.append("| (slam-pr did not run or failed: no goals checked) | - | - |")
    return lines, table


def details(results: dict) -> list[str]:
    out = []
    for name, r in results.items():
        if r.get("status") != "ok":
            continue
        if len(r.get("times_s", ())) > 1:
            out.append(f"- {LABELS[name]}: time of each round (s): {', '.join(f'{t:.1f}' for t in r['times_s'])}; "
                       f"median {r['time_s']:.1f}")
        m = r["metrics"]
        if "run" in r:
            run = r["run"]
            stages = ", ".join(f"{k} {v:.1f}" for k, v in sorted(run["timings_s"].items(), key=lambda kv: -kv[1]))
            out.append(f"- {LABELS[name]}: stages (s): {stages}; map_bag total {run['total_s']:.1f} s; counts {run['counts']}")
            if "odometry_ate" in m:
                out.append(f"  - its odometry.tum: ATE {m['odometry_ate']['rmse']:.3f} m (max {m['odometry_ate']['max']:.3f})")
            if m.get("rejected_reasons"):
                rb = m["rejected_but_right"]
                out.append(f"  - rejected candidates by failed gates: {m['rejected_reasons']}; of them "
                           f"{rb['count']} of {rb['of']} were registered right (within {FALSE_TRANSLATION_M} m / "
                           f"{FALSE_YAW_DEG} deg of the ground truth): {rb['by_gates']}")
            bad = [x for x in m["loops"] if x["false"]]
            for x in bad:
                out.append(
                    f"  - FALSE loop: query scan {x['query_scan']} (seg {x.get('query_segment')}) -> match scan "
                    f"{x['match_scan']} (seg {x.get('match_segment')}): error {x['dt_m']:.2f} m, {x['dyaw_deg']:.2f} deg "
                    f"(GT distance {x['gt_distance_m']} m, fitness {x.get('fitness')}, overlap {x.get('overlap')}; odometry's "
                    f"+-10-scan motion error at the query {_f(x.get('odometry_local_error_query_m'), '{:.2f}')} m, "
                    f"at the match {_f(x.get('odometry_local_error_match_m'), '{:.2f}')} m)")
            good = [x for x in m["loops"] if x["false"] is False]
            if good:
                worst = max(good, key=lambda x: x["dt_m"])
                out.append(f"  - {len(good)} correct loops; worst {worst['dt_m']:.2f} m / {worst['dyaw_deg']:.2f} deg; "
                           f"median {np.median([x['dt_m'] for x in good]):.3f} m")
        if "closure_checks" in m:
            out.append(f"- {LABELS[name]}: {r['local_maps']} local maps ({r['splitting_distance_m']} m), "
                       f"{m['loops_accepted']} closures accepted, {m['detected_rejected']} detected but rejected (overlap)")
            for c in m["closure_checks"]:
                if c.get("false") is None:
                    out.append(f"  - closure {c['ref']}->{c['query']}: accepted {c['accepted']}, no ground truth")
                    continue
                out.append(f"  - closure map {c['ref']} (scan {c['ref_scan']}) -> map {c['query']} (scan {c['query_scan']}): "
                           f"{'accepted' if c['accepted'] else 'rejected'}, error {c['dt_m']:.2f} m / yaw {c['dyaw_deg']:.2f} "
                           f"deg / rot {c['drot_deg']:.2f} deg (GT distance {c['gt_distance_m']} m)"
                           f"{' FALSE' if c['false'] else ''}")
        if name == "kiss-icp" and "slam-pr" in results and results["slam-pr"].get("status") == "ok":
            sp = results["slam-pr"]["metrics"].get("_odometry")
            mine = m.get("_trajectory")
            if sp is not None and mine is not None and len(sp[1]) == len(mine[1]):
                diff = float(np.abs(sp[1][:, :3, 3] - mine[1][:, :3, 3]).max())
                out.append(f"- plain KISS-ICP vs slam-pr's odometry.tum (its own motion model): largest position "
                           f"difference {diff:.3f} m")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sequences", nargs="+", choices=SEQUENCES, default=list(DEFAULT_SEQUENCES))
    ap.add_argument("--systems", nargs="+", choices=SYSTEMS, default=list(DEFAULT_SYSTEMS))
    ap.add_argument("--work", default="out/bench_map", help="cache of simulated sequences and the results")
    ap.add_argument("--max-scans", type=int, default=None, help="simulate only this many scans (quick runs)")
    ap.add_argument("--splitting-distance", type=float, default=20.0, help="m, KISS-SLAM local map length")
    ap.add_argument("--timeout", type=float, default=3600.0, help="s per system and sequence")
    ap.add_argument("--repeats", type=int, default=1,
                    help="rounds of every system, interleaved; times are the rounds' medians")
    ap.add_argument("--reuse-runs", action="store_true",
                    help="re-evaluate the systems' finished runs in --work instead of running them again (not timed anew)")
    ap.add_argument("--run-system", help=argparse.SUPPRESS)
    ap.add_argument("--bag", help=argparse.SUPPRESS)
    ap.add_argument("--segments", help=argparse.SUPPRESS)
    ap.add_argument("--run-out", help=argparse.SUPPRESS)
    ap.add_argument("--map-config", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats must be at least 1, got {args.repeats}")
    if args.run_system:
        child_main(args)
        return 0

    from slam_pr.io.tum import read_tum

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    systems = [s for s in SYSTEMS if s in args.systems]  # fixed order: kiss-icp first
    report = {
        "command": shlex.join([Path(sys.executable).name, *sys.argv]),
        "date": dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "machine": {"cpu_count": os.cpu_count(), "cpus_usable": len(os.sched_getaffinity(0)),
                    "platform": platform.platform(), "python": platform.python_version(),
                    "load_average_at_start": [round(x, 2) for x in os.getloadavg()]},
        "versions": _versions(),
        "settings": {"systems": systems, "max_scans": args.max_scans, "reuse_runs": args.reuse_runs, "repeats": args.repeats,
                     "kiss_slam_splitting_distance_m": args.splitting_distance,
                     "false_loop": f"> {FALSE_TRANSLATION_M} m or > {FALSE_YAW_DEG} deg yaw"},
        "sequences": {},
    }
    reused = " (--reuse-runs: the systems' runs, times and memory are those of an earlier invocation, re-evaluated)"
    md = [f"# bench_map ({report['date']})", "", f"Command: `{report['command']}`{reused if args.reuse_runs else ''}", "",
          f"Machine: {report['machine']['cpus_usable']} usable CPUs (cpu_count {report['machine']['cpu_count']}), "
          f"{report['machine']['platform']}, load at start {report['machine']['load_average_at_start']}", "",
          f"KISS-SLAM: local maps every {args.splitting_distance} m, KISS-ICP settings = slam-pr's OdometryParams "
          f"range, voxel and threshold defaults (with KISS-ICP's own motion model); "
          f"false loop = {report['settings']['false_loop']} vs ground truth.", ""]
    for name in args.sequences:
        try:
            seq = prepare_sequence(name, args.max_scans, work)
        except Exception as err:  # noqa: BLE001 -- report and go on with the next sequence
            traceback.print_exc()
            report["sequences"][name] = {"error": f"simulation failed: {err}"}
            md += [f"### {name}: simulation FAILED: {err}", ""]
            continue
        print(f"[{name}] {seq['scans']} scans, bag {seq['bag']} ({'reused' if seq['reused'] else 'simulated'})", flush=True)
        gt_stamps, gt_poses = read_tum(seq["ground_truth"])
        rounds: dict[str, list[dict]] = {system: [] for system in systems}
        for k in range(args.repeats):
            for system in systems:
                print(f"[{name}] running {system}{f' (round {k + 1} of {args.repeats})' if args.repeats > 1 else ''} ...",
                      flush=True)
                skipped = kiss_slam_missing(system)
                out = Path(seq["folder"]) / "runs" / (system if k == 0 else f"{system}-round{k + 1}")
                rounds[system].append({"status": "skipped", "error": skipped} if skipped else
                                      run_child(system, seq, out, args, _map_settings(name, system, seq)))
        results: dict[str, dict] = {}
        for system in systems:
            r = median_time(rounds[system])
            if r["status"] == "ok":
                try:
                    r["metrics"] = evaluate(system, r, gt_stamps, gt_poses)
                    if system == "kiss-icp":
                        r["metrics"]["_trajectory"] = read_tum(r["trajectory"])
                except Exception as err:  # noqa: BLE001
                    traceback.print_exc()
                    r = r | {"status": "failed", "error": f"evaluation: {type(err).__name__}: {err}"}
            results[system] = r
            a = r.get("metrics", {}).get("ate", {}).get("rmse")
            print(f"[{name}] {system}: {r['status']} {r.get('error', '')} time {_f(r.get('time_s'), '{:.1f}')} s, "
                  f"ATE {_f(a)} m, peak {r.get('peak_memory_mb')} MB", flush=True)
        table = sequence_table(seq, results)
        goal_lines, goal_table = goals(results)
        detail = details(results)
        block = table + goal_lines + ([""] + detail if detail else []) + [""]
        print("\n" + "\n".join(block), flush=True)
        md += block
        report["sequences"][name] = {"sequence": seq, "goals": goal_table, "systems": {
            s: dict(r) | (
                {"metrics": {k: v for k, v in r["metrics"].items() if not k.startswith("_")}} if "metrics" in r else {})
            for s, r in results.items()}}
        _write(work, report, md)  # after every sequence, so an interrupted run keeps what it has
    _write(work, report, md)
    print(f"wrote {work / 'bench_map.json'} and {work / 'bench_map.md'}")
    return 0


def _map_settings(sequence: str, system: str, seq: dict) -> list[str]:
    """The child arguments giving a slam-pr system ``SEQUENCE_MAP_SETTINGS[sequence]``, if any."""
    settings = SEQUENCE_MAP_SETTINGS.get(sequence)
    if not settings or not system.startswith("slam-pr"):
        return []
    import yaml

    path = Path(seq["folder"]) / "map_settings.yaml"
    atomic_write_text(path, yaml.safe_dump(settings))
    return ["--map-config", str(path)]


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("kiss-icp", "kiss-slam", "map_closures", "evo", "gtsam", "slam-pr"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def _write(work: Path, report: dict, md: list[str]) -> None:
    atomic_write_json(work / "bench_map.json", report)
    atomic_write_text(work / "bench_map.md", "\n".join(md) + "\n")


if __name__ == "__main__":
    sys.exit(main())
