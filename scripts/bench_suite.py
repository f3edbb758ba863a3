"""The side-by-side suite (a benchmark, not a test): every system on the same simulated bags of
four horticultural sequences, in one run, one table.

    python scripts/bench_suite.py [--sequences orchard-vlp32 orchard-os16 polytunnel-vlp32 greenhouse-os64]
                                  [--systems kiss-icp slam-pr-spvsoap3d slam-pr-scancontext slam-pr-global kiss-slam]
                                  [--size SEQ:rows=3,row_length=50,laps=2,max_scans=N ...] [--quick]
                                  [--work out/bench_suite] [--timeout 3600] [--splitting-distance 20] [--reuse-runs]

Sequences (each simulated once into ``--work``; reused while its simulation config is the same,
``bench_sequence.json`` beside the bag records it):

- ``orchard-vlp32``: the default orchard (``slam-pr simulate --world orchard --sensor vlp32 --laps 2``:
  3 rows of 50 m, 2 laps, about 2970 scans over 356 m).
- ``orchard-os16``: the same orchard seen by a 16-beam OS-16. Our pipeline describes ON23-style
  merged sub-maps there: ``submaps.descriptor_input: merged`` is set explicitly in its mapping
  config (``auto`` would pick it too, for scans under 30k points).
- ``polytunnel-vlp32``: table-top strawberries under a polytunnel (4 rows of 36 m), VLP-32.
- ``greenhouse-os64``: a Venlo glasshouse (4 rows of 30 m), OS-64, no GNSS (``gnss.mode: none``,
  the greenhouse's default; unused by the systems anyway: ``graph.gnss`` is off).

Sizes: the world's defaults and 2 laps, every scan. ``--size SEQ:key=value,...`` (``SEQ`` a
sequence or ``all``; keys ``rows``, ``row_length``, ``laps``, ``max_scans``) changes them; a
sequence whose size is not the default gets its own folder. ``--quick`` makes every sequence
tiny (1 row of 10 m, 2 laps, 120 scans: no revisit, so no loops; for the test) before ``--size``.

Systems (all on the same bag; each one a child process of ``scripts/bench_map.py``, whose
runners this reuses, so its time and peak memory are its own):

- ``kiss-icp``: odometry only, plain KISS-ICP (``bench_map.run_kiss_icp``): the time reference.
- ``slam-pr-spvsoap3d``: ``map_bag`` (as ``slam-pr map``) with ``descriptor.model: spvsoap3d``
  and its default weights (``pr_model.checkpoint.PRETRAINED``). Reported as
  ``skipped: default weights missing`` while that file is not installed.
- ``slam-pr-scancontext``: the same with Scan Context.
- ``slam-pr-global``: the default descriptor (``MapConfig().descriptor.model``) with the segment
  constraint off (``--no-segment-constraint``: ``candidates.same_segment: false``).
- ``kiss-slam``: KISS-SLAM as in bench_map (slam-pr's odometry settings, local maps every
  ``--splitting-distance`` m).

Our pipeline gets the sequence's ``segments.json`` (its rows and headlands, as HORTO-3DLM labels
give them), as in bench_map. The mapping config of each run is written as ``suite_config.yaml``
in its run folder (``<work>/<sequence>/runs/<system>/``), beside the run's own outputs.

Runs are strictly sequential, one child at a time, and there is deliberately no ``--jobs``: on
this project's 2-core machine two runs side by side would share the cores, and neither their
times nor the x KISS-ICP ratios would mean anything.

Per system and sequence, against ``ground_truth.tum``:

- ATE RMSE (m) before (the system's odometry alone) and after (its final trajectory), each after
  its own rigid (SE(3), no scale) Umeyama alignment onto the ground truth, computed with
  ``slam_pr.evaluation`` (for our pipeline ``evaluate_run`` itself, so the numbers are those of
  ``slam-pr evaluate``; for KISS-ICP and KISS-SLAM its ``metrics.evaluate_trajectory``). KISS-ICP
  has one trajectory: before = after. KISS-SLAM's odometry is its KISS-ICP poses chained over
  its local maps before any closure.
- loops accepted, and false loops: accepted loops whose relative pose is more than 0.5 m or 2
  degrees (yaw) off the ground truth (``slam_pr.evaluation.loops``); KISS-SLAM's closures are
  judged the same way by bench_map. For ours also precision and recall (``evaluate_run``).
- time (s, measured inside the child from opening the bag to the outputs written), x KISS-ICP
  (that time over KISS-ICP's on the same bag), peak memory (MB, the child's ``ru_maxrss``).

Writes ``bench_suite.json`` and ``bench_suite.md`` into ``--work`` (after every sequence, so an
interrupted run keeps what it has), and ``evaluate_run``'s report of the first sequence's run of
our pipeline (SPVSoAP3D when it ran, else Scan Context, else the global run; the next sequence's if
none of them finished) into ``<work>/report/`` (``report.md``, ``evaluation.json``,
``top_view.png``, ``translation_error.png``), for the README's plots. ``--no-report`` skips it.

Run time (2-core machine, load 2-8): ``--quick`` takes 20-30 s per sequence for four systems,
simulation included. A full sequence (about 3000 scans) takes roughly 12-20 minutes: simulation
2-3 minutes, then each system about 3-4 minutes (bench_map measured KISS-ICP 186 s, slam-pr 220 s
and KISS-SLAM 170 s on the VLP-32 orchard); the OS-16 sequence is the quickest. All four with
every system: about an hour, longer with SPVSoAP3D once its weights ship.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import shlex
import sys
import time
import traceback
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the CLIs do: no spin-waiting threads (children inherit)

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_map as bm  # noqa: E402 -- the system runners, child processes and sequence cache

from slam_pr.evaluation.loops import FALSE_TRANSLATION_M, FALSE_YAW_DEG  # noqa: E402

SEQUENCES = {
    "orchard-vlp32": {"world": "orchard", "sensor": "vlp32", "label": "orchard, VLP-32"},
    "orchard-os16": {"world": "orchard", "sensor": "os16", "descriptor_input": "merged",
                     "label": "orchard, OS-16, merged sub-maps (ON23)"},
    "polytunnel-vlp32": {"world": "polytunnel", "sensor": "vlp32", "label": "polytunnel, VLP-32"},
    "greenhouse-os64": {"world": "greenhouse", "sensor": "os64", "gnss": "none", "label": "greenhouse, OS-64, no GNSS"},
}
SYSTEMS = {
    "kiss-icp": {"child": "kiss-icp", "label": "KISS-ICP (odometry only)"},
    "slam-pr-spvsoap3d": {"child": "slam-pr", "descriptor": "spvsoap3d", "label": "slam-pr, SPVSoAP3D"},
    "slam-pr-scancontext": {"child": "slam-pr", "descriptor": "scancontext", "label": "slam-pr, Scan Context"},
    "slam-pr-global": {"child": "slam-pr", "same_segment": False,
                       "label": "slam-pr, segment constraint off (default descriptor)"},
    "kiss-slam": {"child": "kiss-slam", "label": "KISS-SLAM"},
}
OURS = ("slam-pr-spvsoap3d", "slam-pr-scancontext", "slam-pr-global")  # the report's run: the first that ran
SIZE_KEYS = ("rows", "row_length", "laps", "max_scans")
DEFAULT_SIZE = {"rows": None, "row_length": None, "laps": 2, "max_scans": None}  # None: the world's default
QUICK_SIZE = {"rows": 1, "row_length": 10.0, "laps": 2, "max_scans": 120}
SKIPPED_WEIGHTS = "skipped: default weights missing"


# --- settings ---------------------------------------------------------------------------------


def parse_size(text: str) -> tuple[str, dict]:
    """``"orchard-vlp32:rows=2,row_length=20"`` -> ``("orchard-vlp32", {"rows": 2, "row_length": 20.0})``.
    A value ``default`` (or ``none``) restores the world's default."""
    name, sep, body = text.partition(":")
    if not sep or (name not in SEQUENCES and name != "all"):
        raise ValueError(f"--size {text!r}: expected SEQ:key=value,... with SEQ one of {', '.join(SEQUENCES)} or all")
    out: dict = {}
    for item in filter(None, (x.strip() for x in body.split(","))):
        key, eq, value = item.partition("=")
        key = key.strip().replace("-", "_")
        if not eq or key not in SIZE_KEYS:
            raise ValueError(f"--size {text!r}: {item!r} is not one of {', '.join(k + '=...' for k in SIZE_KEYS)}")
        value = value.strip()
        if value.lower() in ("default", "none"):
            out[key] = None if key != "laps" else DEFAULT_SIZE["laps"]
        else:
            out[key] = float(value) if key == "row_length" else int(value)
    return name, out


def sizes(names: list[str], quick: bool, overrides: list[str]) -> dict[str, dict]:
    base = DEFAULT_SIZE | (QUICK_SIZE if quick else {})
    out = {n: dict(base) for n in names}
    for text in overrides:
        name, values = parse_size(text)
        for n in (names if name == "all" else [name]):
            if n in out:
                out[n] |= values
    return out


def sim_config(name: str, size: dict):
    from slam_pr.sim.config import GnssParams, SensorParams, SimConfig, TrajectoryParams, WorldParams

    spec = SEQUENCES[name]
    world = WorldParams(kind=spec["world"], rows=size["rows"], row_length=size["row_length"])
    cfg = SimConfig(world=world, sensor=SensorParams(name=spec["sensor"]),
                    trajectory=TrajectoryParams(laps=size["laps"]), max_scans=size["max_scans"])
    if "gnss" in spec:
        cfg = cfg.model_copy(update={"gnss": GnssParams(mode=spec["gnss"])})
    return cfg


def folder_name(name: str, size: dict) -> str:
    """The sequence's folder: its name, plus the sizes that are not the default."""
    short = {"rows": "rows", "row_length": "len", "laps": "laps", "max_scans": "max"}
    parts = [f"{short[k]}{size[k]:g}" for k in SIZE_KEYS if size[k] != DEFAULT_SIZE[k] and size[k] is not None]
    parts += [f"{short[k]}default" for k in SIZE_KEYS if size[k] is None and DEFAULT_SIZE[k] is not None]
    return "_".join([name, *parts])


def map_config(system: str, sequence: str):
    """The ``MapConfig`` of one of our systems on one sequence (None for the others)."""
    from slam_pr.mapping.config import MapConfig

    spec = SYSTEMS[system]
    if spec["child"] != "slam-pr":
        return None
    data = MapConfig().model_dump(mode="json")
    if "descriptor" in spec:
        data["descriptor"]["model"] = spec["descriptor"]
        data["descriptor"]["weights"] = None
    if "same_segment" in spec:
        data["candidates"]["same_segment"] = spec["same_segment"]
    if "descriptor_input" in SEQUENCES[sequence]:
        data["submaps"]["descriptor_input"] = SEQUENCES[sequence]["descriptor_input"]
    return MapConfig.model_validate(data)


def skip_reason(cfg, system: str = "") -> str | None:
    """Why a run cannot start: the default SPVSoAP3D weights it needs are not installed, or
    KISS-SLAM (an optional extra: ``pip install -e ".[peers]"``) is not."""
    from pr_model.checkpoint import PRETRAINED

    missing = bm.kiss_slam_missing(SYSTEMS.get(system, {}).get("child", ""))
    if missing:
        return missing
    if cfg is not None and cfg.descriptor.model == "spvsoap3d" and cfg.descriptor.weights is None \
            and not cfg.descriptor.untrained and not PRETRAINED.is_file():
        return SKIPPED_WEIGHTS
    return None


# --- metrics ----------------------------------------------------------------------------------


def trajectory_ate(reference, path: str) -> dict:
    """ATE (and what else ``slam_pr.evaluation.metrics`` gives) of one TUM trajectory."""
    from slam_pr.evaluation import metrics
    from slam_pr.io.tum import read_tum

    stamps, poses = read_tum(path)
    m = metrics.evaluate_trajectory(Path(path).stem, reference.stamps_ns, reference.positions, reference.poses,
                                    stamps, poses)
    return {"ate": m.ate, "matched": len(m.association), "estimated": m.association.estimate_records,
            "drift_translation_pct": m.drift["translation_pct"]}


def measure(system: str, r: dict, reference, gt_stamps, gt_poses) -> dict:
    """The table's figures of one finished run (and a few more)."""
    child = SYSTEMS[system]["child"]
    m: dict = {}
    if child == "slam-pr":
        from slam_pr.evaluation import evaluate_run

        ev = evaluate_run(Path(r["trajectory"]).parent, reference, write_report=False)
        lp = ev.loops
        m |= {"ate_before_m": ev.ate_before, "ate_after_m": ev.ate_after, "ate_max_m": ev.optimised.ate["max"],
              "matched": len(ev.optimised.association),
              "drift_before_pct": None if ev.odometry is None else ev.odometry.drift["translation_pct"],
              "drift_after_pct": ev.optimised.drift["translation_pct"],
              "loops_verified": None if lp is None else lp.verified,
              "loops_accepted": None if lp is None else lp.accepted,
              "false_loops": None if lp is None else lp.false_accepted,
              "precision": None if lp is None else lp.precision, "recall": None if lp is None else lp.recall,
              "evaluation_notes": ev.notes + ([] if lp is None else lp.notes)}
    elif child == "kiss-icp":
        a = trajectory_ate(reference, r["trajectory"])
        m |= {"ate_before_m": a["ate"]["rmse"], "ate_after_m": a["ate"]["rmse"], "ate_max_m": a["ate"]["max"],
              "matched": a["matched"], "drift_before_pct": a["drift_translation_pct"],
              "drift_after_pct": a["drift_translation_pct"]}
    elif child == "kiss-slam":
        after = trajectory_ate(reference, r["trajectory"])
        before = trajectory_ate(reference, r["kiss_slam_odometry"]) if r.get("kiss_slam_odometry") else None
        closures = bm.evaluate("kiss-slam", r, gt_stamps, gt_poses)  # its closures against the ground truth
        m |= {"ate_before_m": None if before is None else before["ate"]["rmse"], "ate_after_m": after["ate"]["rmse"],
              "ate_max_m": after["ate"]["max"], "matched": after["matched"],
              "drift_before_pct": None if before is None else before["drift_translation_pct"],
              "drift_after_pct": after["drift_translation_pct"],
              "loops_verified": len(closures["closure_checks"]), "loops_accepted": closures["loops_accepted"],
              "false_loops": closures["false_loops"], "closure_checks": closures["closure_checks"]}
    m["scans"] = r.get("scans")
    if m["scans"] is not None and m["scans"] != len(gt_stamps):
        m["warning"] = f"{m['scans']} poses for {len(gt_stamps)} ground-truth scans"
    return m


ROW_KEYS = ("ate_before_m", "ate_after_m", "ate_max_m", "loops_accepted", "false_loops", "loops_verified",
            "precision", "recall", "drift_before_pct", "drift_after_pct")


def table_row(sequence: str, system: str, r: dict, ref_time: float | None) -> dict:
    row = {"sequence": sequence, "system": system, "label": SYSTEMS[system]["label"], "status": r["status"]}
    if r["status"] != "ok":
        return row | {"error": r.get("error"), "process_s": r.get("process_s"), "peak_memory_mb": r.get("peak_memory_mb")}
    m = r["metrics"]
    t = float(r["time_s"])
    row |= {k: m.get(k) for k in ROW_KEYS}
    row |= {"time_s": round(t, 2), "x_kiss_icp": round(t / ref_time, 3) if ref_time else None,
            "peak_memory_mb": r["peak_memory_mb"], "process_s": r["process_s"], "scans": r.get("scans"),
            "scans_per_s": round(r["scans"] / t, 1) if r.get("scans") and t > 0 else None}
    if m.get("warning"):
        row["warning"] = m["warning"]
    return row


# --- report -----------------------------------------------------------------------------------

HEADER = ["| sequence | system | ATE before m | ATE after m | loops accepted | false loops | time s | x KISS-ICP "
          "| peak MB |", "|---|---|---|---|---|---|---|---|---|"]


def _f(x, fmt="{:.3f}"):
    return "-" if x is None else fmt.format(x)


def sequence_label(seq: dict) -> str:
    return (f"{SEQUENCES[seq['name']]['label']}, {seq['config']['trajectory']['laps']} laps, {seq['scans']} scans, "
            f"{seq['path_length_m']:g} m")


def markdown_rows(seq: dict, rows: list[dict]) -> list[str]:
    out = []
    for k, row in enumerate(rows):
        first = sequence_label(seq) if k == 0 else ""
        if row["status"] != "ok":
            what = str(row.get("error") or row["status"]).replace("|", "/")
            out.append(f"| {first} | {row['label']} | {what} | | | | | | {_f(row.get('peak_memory_mb'), '{:.0f}')} |")
            continue
        out.append(f"| {first} | {row['label']} | {_f(row['ate_before_m'])} | {_f(row['ate_after_m'])} | "
                   f"{_f(row['loops_accepted'], '{}')} | {_f(row['false_loops'], '{}')} | {row['time_s']:.1f} | "
                   f"{_f(row['x_kiss_icp'], '{:.2f}')} | {row['peak_memory_mb']:.0f} |")
    return out


def write_outputs(work: Path, report: dict, table: list[str]) -> None:
    from pr_model.atomic import atomic_write_json, atomic_write_text

    r = report
    md = [f"# bench_suite ({r['date']})", "",
          f"Command: `{r['command']}`" + (" (--reuse-runs: times and memory of an earlier run)" if r["settings"]["reuse_runs"] else ""),
          "", f"Machine: {r['machine']['cpus_usable']} usable CPUs, {r['machine']['platform']}, load at start "
          f"{r['machine']['load_average_at_start']}; runs one at a time.", "",
          "ATE: RMSE after a rigid (SE(3)) alignment onto ground_truth.tum, before = the system's odometry, after = its "
          f"final trajectory (slam_pr.evaluation). False loop: {r['settings']['false_loop']} from the ground truth. "
          "Time: opening the bag to the outputs written; x KISS-ICP: over KISS-ICP's time on the same bag; peak MB: "
          "the run's process.", "", *HEADER, *table, ""]
    if r.get("report"):
        md += [f"Evaluation report of {r['report']['system']} on {r['report']['sequence']}: "
               f"`{r['report']['files'].get('report.md')}`", ""]
    atomic_write_json(work / "bench_suite.json", r)
    atomic_write_text(work / "bench_suite.md", "\n".join(md) + "\n")


# --- main -------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sequences", nargs="+", choices=list(SEQUENCES), default=list(SEQUENCES))
    ap.add_argument("--systems", nargs="+", choices=list(SYSTEMS), default=list(SYSTEMS))
    ap.add_argument("--size", action="append", default=[], metavar="SEQ:key=value,...",
                    help="rows, row_length, laps, max_scans of a sequence (or all); repeatable")
    ap.add_argument("--quick", action="store_true", help="tiny sequences (for the test)")
    ap.add_argument("--work", default="out/bench_suite", help="simulated sequences, runs and results")
    ap.add_argument("--splitting-distance", type=float, default=20.0, help="m, KISS-SLAM local map length")
    ap.add_argument("--timeout", type=float, default=3600.0, help="s per system and sequence")
    ap.add_argument("--reuse-runs", action="store_true",
                    help="re-evaluate finished runs in --work instead of running them again (not timed anew)")
    ap.add_argument("--no-report", action="store_true", help="skip the evaluation report of the first sequence")
    args = ap.parse_args(argv)
    try:
        size_of = sizes(args.sequences, args.quick, args.size)
    except ValueError as e:
        ap.error(str(e))

    from slam_pr.evaluation import load_reference
    from slam_pr.io.tum import read_tum

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    systems = [s for s in SYSTEMS if s in args.systems]  # fixed order: kiss-icp (the time reference) first
    report = {
        "command": shlex.join([Path(sys.executable).name, *sys.argv]) if argv is None else shlex.join(["bench_suite.py", *argv]),
        "date": dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "machine": {"cpu_count": os.cpu_count(), "cpus_usable": len(os.sched_getaffinity(0)),
                    "platform": platform.platform(), "python": platform.python_version(),
                    "load_average_at_start": [round(x, 2) for x in os.getloadavg()]},
        "versions": bm._versions(),
        "settings": {"sequences": list(args.sequences), "systems": systems, "quick": args.quick, "sizes": size_of,
                     "kiss_slam_splitting_distance_m": args.splitting_distance, "timeout_s": args.timeout,
                     "reuse_runs": args.reuse_runs, "sequential": True,
                     "false_loop": f"> {FALSE_TRANSLATION_M} m or > {FALSE_YAW_DEG} deg yaw"},
        "rows": [], "sequences": {}, "report": None,
    }
    table: list[str] = []
    for name in args.sequences:
        cfg = sim_config(name, size_of[name])
        try:
            seq = bm.simulate_cached(name, cfg, work / folder_name(name, size_of[name]))
        except Exception as err:  # noqa: BLE001 -- report and go on with the next sequence
            traceback.print_exc()
            report["sequences"][name] = {"error": f"simulation failed: {err}"}
            table.append(f"| {SEQUENCES[name]['label']} | simulation FAILED: {str(err).replace('|', '/')} | | | | | | | | |")
            continue
        seq["name"] = name
        print(f"[{name}] {seq['scans']} scans, {seq['path_length_m']} m, bag {seq['bag']} "
              f"({'reused' if seq['reused'] else 'simulated'})", flush=True)
        reference = load_reference(seq["ground_truth"])
        gt_stamps, gt_poses = read_tum(seq["ground_truth"])
        results: dict[str, dict] = {}
        for system in systems:
            out = Path(seq["folder"]) / "runs" / system
            mcfg = map_config(system, name)
            reason = skip_reason(mcfg, system)
            if reason:
                print(f"[{name}] {system}: {reason}", flush=True)
                results[system] = {"status": "skipped", "error": reason}
                continue
            extra: list[str] = []
            if mcfg is not None:
                import yaml

                from pr_model.atomic import atomic_write_text

                out.mkdir(parents=True, exist_ok=True)
                atomic_write_text(out / "suite_config.yaml", yaml.safe_dump(mcfg.model_dump(mode="json"), sort_keys=False))
                extra = ["--map-config", str(out / "suite_config.yaml")]
            print(f"[{name}] running {system} ...", flush=True)
            r = bm.run_child(SYSTEMS[system]["child"], seq, out, args, extra=extra)
            if r["status"] == "ok":
                try:
                    r["metrics"] = measure(system, r, reference, gt_stamps, gt_poses)
                except Exception as err:  # noqa: BLE001
                    traceback.print_exc()
                    r = r | {"status": "failed", "error": f"evaluation: {type(err).__name__}: {err}"}
            results[system] = r
            m = r.get("metrics", {})
            print(f"[{name}] {system}: {r['status']} {r.get('error', '')} time {_f(r.get('time_s'), '{:.1f}')} s, "
                  f"ATE {_f(m.get('ate_before_m'))} -> {_f(m.get('ate_after_m'))} m, loops {m.get('loops_accepted')} "
                  f"(false {m.get('false_loops')}), peak {r.get('peak_memory_mb')} MB", flush=True)
        ref = results.get("kiss-icp", {})
        ref_time = float(ref["time_s"]) if ref.get("status") == "ok" and ref.get("time_s") else None
        rows = [table_row(name, s, r, ref_time) for s, r in results.items()]
        report["rows"] += rows
        table += markdown_rows(seq, rows)
        report["sequences"][name] = {"sequence": seq, "systems": results}
        if report["report"] is None and not args.no_report:
            report["report"] = write_evaluation_report(work, name, seq, results, reference)
        write_outputs(work, report, table)
    lines = HEADER + table
    print("\n" + "\n".join(lines), flush=True)
    write_outputs(work, report, table)
    print(f"wrote {work / 'bench_suite.json'} and {work / 'bench_suite.md'}"
          + (f"; report {report['report']['files']['report.md']}" if report.get("report") else ""))
    return 0


def write_evaluation_report(work: Path, name: str, seq: dict, results: dict, reference) -> dict | None:
    """``evaluate_run``'s report.md and figures of our pipeline's first finished run on ``name``."""
    from slam_pr.evaluation import evaluate_run

    for system in OURS:
        r = results.get(system)
        if r is not None and r.get("status") == "ok":
            try:
                ev = evaluate_run(Path(r["trajectory"]).parent, reference, out_dir=work / "report")
            except Exception as err:  # noqa: BLE001 -- the table matters more than the plots
                traceback.print_exc()
                return {"sequence": name, "system": system, "error": f"{type(err).__name__}: {err}", "files": {}}
            return {"sequence": name, "system": system, "map_dir": str(Path(r["trajectory"]).parent),
                    "files": dict(ev.files)}
    return None


if __name__ == "__main__":
    t0 = time.perf_counter()
    code = main()
    print(f"bench_suite: {time.perf_counter() - t0:.0f} s")
    sys.exit(code)
