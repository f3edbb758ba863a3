"""Simulator and reader speed (a benchmark, not a timed test).

    python scripts/bench_sim.py [--scans 200] [--full]

For each sensor on the default orchard: the median time of one sweep (ray casting, noise,
records), end-to-end simulate() into a ROS 1 bag (scans/s), and reading the bag back with
slam_pr's reader (scans/s, PointCloud2 decoding included). Goal: >= 10 scans/s for a 32-beam
scan on 2 cores. ``--full`` also simulates the whole default demo sequence (goal: <= 120 s for
a path of at least 300 m) and reports its size and peak memory.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time
from pathlib import Path

from slam_pr.io.bag import open_bag
from slam_pr.sim.config import SensorParams, SimConfig
from slam_pr.sim.sequence import Simulation, simulate


def bench_sensor(name: str, scans: int, workdir: Path) -> dict:
    cfg = SimConfig(sensor=SensorParams(name=name), max_scans=scans)
    sim = Simulation(cfg)
    times = []
    for k in range(min(scans, 100)):
        t0 = time.perf_counter()
        sim.lidar.sweep(sim.trajectory, 200 + k, 0)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    result = simulate(cfg, workdir / name)
    write_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    with open_bag(result.bag) as bag:
        n = sum(1 for _ in bag)
    read_s = time.perf_counter() - t0
    return {
        "sensor": name,
        "sweep_ms": 1000 * statistics.median(times),
        "sweep_hz": 1 / statistics.median(times),
        "simulate_hz": scans / write_s,
        "read_hz": n / read_s,
        "points": result.mean_points,
        "mb_per_scan": result.bag.stat().st_size / scans / 1e6,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", type=int, default=200, help="scans per sensor for the end-to-end run")
    ap.add_argument("--full", action="store_true", help="also time the whole default demo sequence")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_sim_") as tmp:
        rows = [bench_sensor(name, args.scans, Path(tmp)) for name in ("vlp32", "os16", "os64")]
        print(f"{'sensor':8} {'sweep ms':>9} {'sweep/s':>8} {'simulate/s':>11} {'read/s':>8} {'points':>8} {'MB/scan':>8}  vs goal 10/s")
        for r in rows:
            print(
                f"{r['sensor']:8} {r['sweep_ms']:9.1f} {r['sweep_hz']:8.1f} {r['simulate_hz']:11.1f} {r['read_hz']:8.1f}"
                f" {r['points']:8.0f} {r['mb_per_scan']:8.2f}  x{r['simulate_hz'] / 10:.1f}"
            )
        if args.full:
            t0 = time.perf_counter()
            result = simulate(SimConfig(), Path(tmp) / "demo")
            wall = time.perf_counter() - t0
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            print(
                f"default demo sequence: {result.num_scans} scans, {result.path_length:.0f} m, {wall:.1f} s "
                f"(goal <= 120 s: x{120 / wall:.2f}), {result.num_scans / wall:.1f} scans/s, "
                f"bag {result.bag.stat().st_size / 1e9:.2f} GB, peak RSS {peak:.0f} MB"
            )


if __name__ == "__main__":
    main()
