"""The ``slam-pr`` command line. Heavy imports live inside the commands, so ``--help`` is instant.

Errors in the input (bad bags, files, settings) print one clear line and exit with status 1;
``--debug`` shows the full traceback instead.
"""

from __future__ import annotations

import os
import sys
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

# OpenMP (small_gicp, torch) spin-waits by default; on cores shared with KISS-ICP's threads or
# other processes that makes two threads several times slower than one.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

app = typer.Typer(
    name="slam-pr",
    help="Loop closure for LiDAR SLAM in orchards, polytunnels and greenhouses.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)
_state = {"debug": False}


class World(str, Enum):
    orchard = "orchard"
    polytunnel = "polytunnel"
    greenhouse = "greenhouse"


class Sensor(str, Enum):
    vlp32 = "vlp32"
    os16 = "os16"
    os64 = "os64"


class BagFormat(str, Enum):
    ros1 = "ros1"
    ros2 = "ros2"
    mcap = "mcap"


class Gnss(str, Enum):
    auto = "auto"
    rtk = "rtk"
    standalone = "standalone"
    none = "none"


class ExportCloud(str, Enum):
    auto = "auto"
    scan = "scan"
    merged = "merged"


def _version(value: bool) -> None:
    if value:
        from slam_pr import __version__

        typer.echo(f"slam-pr {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks on errors."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    _state["debug"] = debug


@app.command()
def simulate(
    ctx: typer.Context,
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (created if missing)."),
    world: World = typer.Option(World.orchard, "--world", "-w", help="Plantation to simulate."),
    sensor: Sensor = typer.Option(Sensor.vlp32, "--sensor", "-s", help="LiDAR model."),
    laps: int = typer.Option(2, "--laps", "-l", min=1, help="Serpentine laps; even laps run the rows the other way."),
    seed: int = typer.Option(0, "--seed", help="Seed of the world and of the noise."),
    fmt: BagFormat = typer.Option(BagFormat.ros1, "--format", "-f", help="Bag format."),
    gnss: Gnss = typer.Option(Gnss.auto, "--gnss", help="GNSS quality; auto = RTK outdoors, none in the greenhouse."),
    rows: Optional[int] = typer.Option(None, "--rows", help="Driven rows (row segments); default per world."),
    row_length: Optional[float] = typer.Option(None, "--row-length", help="m; default per world."),
    row_spacing: Optional[float] = typer.Option(None, "--row-spacing", help="m; default per world."),
    plant_spacing: Optional[float] = typer.Option(None, "--plant-spacing", help="m; default per world."),
    foliage: Optional[float] = typer.Option(
        None, "--foliage", min=0.0, max=1.0,
        help="Fraction of the leaves present (the season): 1 in full leaf (default), 0 leaf-off; the world is otherwise the same.",
    ),
    max_scans: Optional[int] = typer.Option(None, "--max-scans", min=1, help="Stop after this many scans."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML SimConfig, or a sequence's simulation.yaml; flags given override it."),
    horto: bool = typer.Option(False, "--horto", help="Also write the sequence in HORTO-3DLM layout (out/horto)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Simulate a horticultural LiDAR sequence and write it as a bag with ground truth."""
    from slam_pr.config_io import load_model
    from slam_pr.progress import progress_bar
    from slam_pr.sim.config import SimConfig, load_sim_config
    from slam_pr.sim.sequence import simulate as run

    data = (load_sim_config(config) if config else SimConfig()).model_dump()
    # Flags override the config file only where given; without a file every flag counts.
    overrides = {
        ("world", "kind"): ("world", world.value),
        ("world", "rows"): ("rows", rows),
        ("world", "row_length"): ("row_length", row_length),
        ("world", "row_spacing"): ("row_spacing", row_spacing),
        ("world", "plant_spacing"): ("plant_spacing", plant_spacing),
        ("world", "foliage"): ("foliage", foliage),
        ("world", "seed"): ("seed", seed),
        ("sensor", "name"): ("sensor", sensor.value),
        ("trajectory", "laps"): ("laps", laps),
        ("gnss", "mode"): ("gnss", gnss.value),
        (None, "seed"): ("seed", seed),
        (None, "format"): ("fmt", fmt.value),
        (None, "max_scans"): ("max_scans", max_scans),
    }
    for (section, key), (param, value) in overrides.items():
        if value is None or (config is not None and ctx.get_parameter_source(param).name == "DEFAULT"):
            continue
        (data if section is None else data[section])[key] = value
    cfg = load_model(SimConfig, data, name=str(config) if config else "command line")
    with progress_bar(f"simulate {cfg.world.kind}/{cfg.sensor.name}", enabled=not quiet) as update:
        result = run(cfg, out, horto=horto, progress=update)
    _print_summary("simulated", result.summary() | {"out": str(out)})


@app.command()
def info(
    bag: list[Path] = typer.Argument(
        ..., help="Bag file(s) (ROS 1 .bag, split bags), a ROS 2 / mcap bag, or a folder of .bin/.ply/.pcd scans."
    ),
    skip_bad: bool = typer.Option(False, "--skip-bad", help="Summarise what can be read of a damaged bag."),
) -> None:
    """Topics, types, counts, duration, the detected point-cloud topic of a bag and its fields."""
    from slam_pr.io.bag import bag_info
    from slam_pr.io.scan_folder import folder_info, is_scan_folder

    typer.echo(folder_info(bag[0]) if is_scan_folder(bag) else bag_info(bag, skip_bad=skip_bad).format())


@app.command("map")
def map_(
    bag: list[Path] = typer.Argument(
        ..., help="Bag file(s) (ROS 1 .bag, split bags), a ROS 2 / mcap bag, or a folder of .bin/.ply/.pcd scans "
                  "(stamps from its timestamps.txt; no per-point times, so no deskewing)."
    ),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (created if missing)."),
    topic: Optional[str] = typer.Option(None, "--topic", "-t", help="PointCloud2 topic; default: the only one."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML MapConfig (see slam-pr dump-config)."),
    segments: Optional[Path] = typer.Option(
        None, "--segments", help="segments.json, GeoJSON (WGS84, placed by GNSS) or HORTO row boxes; default: derived from the trajectory."
    ),
    gnss_topic: str = typer.Option("/gnss", "--gnss-topic", help="NavSatFix topic (graph.gnss, GNSS-placed segments)."),
    odometry: Optional[Path] = typer.Option(
        None, "--odometry", help="Poses of another odometry (TUM: stamp x y z qx qy qz qw, the LiDAR's pose) instead "
                                 "of KISS-ICP; scans are deskewed along them, those outside them left out."
    ),
    odometry_extrinsic: Optional[str] = typer.Option(
        None, "--odometry-extrinsic", metavar="'X Y Z QX QY QZ QW'",
        help="With --odometry of another body (an IMU, base_link): the LiDAR's pose in it, or 'X Y Z ROLL PITCH YAW' "
             "in degrees.",
    ),
    descriptor: Optional[str] = typer.Option(None, "--descriptor", "-d", help="pr_model model name (overrides the config)."),
    weights: Optional[Path] = typer.Option(None, "--weights", help="Checkpoint of the descriptor model."),
    no_segment_constraint: bool = typer.Option(
        False, "--no-segment-constraint", help="Accept candidates from any segment (to measure the constraint)."
    ),
    skip_bad: bool = typer.Option(False, "--skip-bad", help="Skip bad messages and salvage damaged bags."),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace files under the outputs' names in an --out folder that holds no earlier "
                                   "run, and a non-empty --export-horto folder."
    ),
    export_horto: Optional[Path] = typer.Option(
        None, "--export-horto", help="Then export the bag as a HORTO-3DLM sequence here (see slam-pr export)."
    ),
    export_cloud: ExportCloud = typer.Option(
        ExportCloud.auto, "--export-cloud", help="With --export-horto: as for slam-pr export --cloud."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Map a bag: KISS-ICP odometry, segment-constrained loop closures, GTSAM pose graph."""
    from slam_pr.config_io import load_model
    from slam_pr.io.tum import parse_pose
    from slam_pr.mapping.config import MapConfig
    from slam_pr.mapping.descriptors import Describer
    from slam_pr.mapping.map_bag import map_bag
    from slam_pr.progress import progress_bar

    data = (load_model(MapConfig, config) if config else MapConfig()).model_dump()
    if descriptor is not None:
        data["descriptor"]["model"] = descriptor
    if weights is not None:
        data["descriptor"]["weights"] = weights
    if no_segment_constraint:
        data["candidates"]["same_segment"] = False
    cfg = load_model(MapConfig, data, name=str(config) if config else "command line")
    if export_horto is not None:  # refuse a non-empty export folder before mapping, not after
        from slam_pr.errors import ConfigError
        from slam_pr.horto_export import check_export_dir
        from slam_pr.io.scan_folder import is_scan_folder

        if is_scan_folder(bag):
            raise ConfigError(f"{bag[0]}: --export-horto exports from a bag, not from a folder of scan files")

        check_export_dir(export_horto, overwrite=overwrite, protect=[out, *bag])
    extrinsic = None if odometry_extrinsic is None else parse_pose(odometry_extrinsic, "--odometry-extrinsic")
    describer = Describer(cfg.descriptor)  # a bad model or checkpoint fails here, before the bag is read
    with progress_bar("map", enabled=not quiet) as update:
        run = map_bag(bag, out, cfg, topic=topic, gnss_topic=gnss_topic, segments_file=segments, odometry_file=odometry,
                      odometry_extrinsic=extrinsic,
                      skip_bad=skip_bad, overwrite=overwrite, describer=describer, progress=update)
    counts = run.run["counts"]
    notes = {"gaps in the scans": f"{counts['gaps']} (longest {counts['longest_gap_ms'] / 1000:.1f} s), "
                                 f"{counts['bridged_scans']} bridged"} if counts["gaps"] else {}
    if counts["mixed_pixels_pct"]:
        notes["mixed pixels"] = (f"{counts['mixed_pixels_pct']:.1f} % of the returns within range, left out of "
                                 "registration (odometry.mixed_pixels)")
    if counts.get("scans_outside_odometry"):
        notes["scans outside --odometry"] = f"{counts['scans_outside_odometry']} of the bag's, left out"
    if counts["scan_rate_changes"]:
        notes["scan rate changes"] = counts["scan_rate_changes"]
    if counts["unregistered_scans"]:
        notes["scans not registered"] = (f"{counts['unregistered_scans']} of {counts['scans']} (too few points "
                                         "within range; their poses are predicted from the motion)")
    if counts["skipped_messages"] or counts["damaged_files"]:
        damaged = f"; {counts['damaged_files']} file(s) read only up to damage" if counts["damaged_files"] else ""
        notes["skipped (--skip-bad)"] = f"{counts['skipped_messages']} bad messages{damaged}: run.json lists them"
    if "keyposes_placed_by_fix" in counts:
        notes["segments placed by GNSS"] = (f"keyposes: {counts['keyposes_placed_by_fix']} by their fix, "
                                            f"{counts['keyposes_placed_by_fit']} by a fit, "
                                            f"{counts['keyposes_unplaced']} by neither (no fix within 0.1 s, "
                                            f"too few to fit); {counts['keyposes_outside']} outside every segment")
    check = run.run.get("gnss_check")
    if check:
        notes["GNSS check"] = ("DISAGREES with gnss.time_offset_s / lever_arm_m: see the warning below" if check["disagrees"]
                               else f"the fixes fit the odometry to {check['rms_applied_m']:.2f} m as configured")
    rounds = run.run.get("refinement")
    if rounds:
        notes["refinement"] = "; ".join(
            f"round {k + 1}: {r['refined']} scans moved (median {100 * r['median_correction_m']:.1f} cm, "
            f"{r['median_correction_deg']:.2f}°), {r['untrusted']} not trusted, {r['isolated']} without neighbours"
            for k, r in enumerate(rounds))
    smoothing = run.run.get("smoothing")
    if smoothing:
        notes["smoothing"] = (f"±{smoothing['half_width_s']:g} s (output.smoothing_s): poses moved "
                              f"{100 * smoothing['rms_change_m']:.1f} cm RMS, {100 * smoothing['max_change_m']:.1f} cm "
                              f"at most, {smoothing['rms_change_deg']:.2f}° RMS")
    jumps = run.run["odometry_jumps"]
    if jumps:
        worst = max(jumps, key=lambda j: (j["translation_m"], j["rotation_deg"]))
        first_s = (jumps[0]["stamp_ns"] - run.result.stamps_ns[0]) / 1e9
        notes["odometry jumps"] = (f"{len(jumps)} (largest {worst['translation_m']:.2f} m / "
                                  f"{worst['rotation_deg']:.1f}°): the trajectory from scan {jumps[0]['scan']} "
                                  f"({first_s:.1f} s) on is suspect; run.json lists them")
    _print_summary("mapped", {
        "scans": counts["scans"], **notes, "sub-maps": counts["submaps"],
        "descriptors": f"{cfg.descriptor.model} ({describer.source}) on "
                       + {"scan": "keyframe scans", "merged": "merged sub-maps"}.get(run.run["descriptor_input"], "nothing"),
        "loops verified": counts["verified"],
        "loops accepted": _accepted(counts["accepted"], counts["outlier_loops"]),
        **_rejections(counts["rejected"], run.run["rejected_by"]),
        **_heading_drift(run.run["odometry_rot_sigma"]),
        "time": f"{run.run['total_s']:.1f} s ({run.run['scans_per_s']:.1f} scans/s)",
        "peak memory": f"{run.run['peak_memory_mb']:.0f} MB", "out": str(out),
    })
    _print_warnings(run.run["warnings"])
    if export_horto is not None:
        _export(bag, out, export_horto, export_cloud.value, topic=topic, segments=segments, gnss_topic=gnss_topic,
                skip_bad=skip_bad, overwrite=overwrite, quiet=quiet)


def _accepted(accepted: int, outliers: int) -> str:
    """The summary's row of accepted loops, with those the pose graph treated as outliers."""
    from slam_pr.mapping.pose_graph import OUTLIER_WEIGHT

    if not outliers:
        return str(accepted)
    return (f"{accepted}, of which {outliers} the pose graph treated as outlier(s) (robust weight < "
            f"{OUTLIER_WEIGHT}: suspect, see the weight column of loops.csv)")


def _rejections(rejected: int, by_test: dict[str, int]) -> dict[str, str]:
    """The summary's row of rejected loops: how many, and how many failed each test."""
    if not rejected:
        return {}
    tests = ", ".join(f"{test} {n}" for test, n in sorted(by_test.items(), key=lambda kv: -kv[1]) if n)
    return {"loops rejected": f"{rejected} ({tests}; a loop may fail several tests: loops.csv says why)"}


def _heading_drift(sigma: dict) -> dict[str, str]:
    """The summary's row of the odometry's rotation sigma, where the loops measured a larger one."""
    if not sigma.get("measured_from_loops"):
        return {}
    return {"odometry heading drift": (
        f"{sigma['deg_per_sqrt_m']:.2f}° per √m measured by {sigma['measured_from_loops']} loops, against the "
        f"configured {sigma['configured']:g} (graph.odom_rot_sigma_deg_per_sqrt_m): the final pass used it")}


@app.command()
def evaluate(
    map_dir: Path = typer.Argument(..., help="Output folder of slam-pr map (trajectory.tum, odometry.tum, loops.csv)."),
    reference: Path = typer.Option(
        ..., "--reference", "-r",
        help="TUM file, or a bag with nav_msgs/Odometry (default /ground_truth), sensor_msgs/NavSatFix (/gnss) "
             "or TF (see --reference-tf).",
    ),
    reference_topic: Optional[str] = typer.Option(
        None, "--reference-topic",
        help="Bag topic of the reference; default /ground_truth, else the only Odometry, else /gnss; "
             "with --reference-tf, /tf.",
    ),
    reference_tf: Optional[tuple[str, str]] = typer.Option(
        None, "--reference-tf", metavar="PARENT CHILD",
        help="Reference poses of frame CHILD in frame PARENT, from the bag's tf2_msgs/TFMessage topic (transforms "
             "published directly between the two).",
    ),
    tolerance: float = typer.Option(0.05, "--tolerance", min=0.0, help="s, largest stamp difference of a pose pair."),
    max_fix_sigma: float = typer.Option(
        0.1, "--max-fix-sigma", min=0.0,
        help="m; a GNSS reference keeps the fixes whose reported horizontal sigma is at most this (RTK fixed, not "
             "float); 0 keeps every fix.",
    ),
    extrinsic: Optional[str] = typer.Option(
        None, "--extrinsic", metavar="'X Y Z QX QY QZ QW'",
        help="The LiDAR's pose in the body frame of the reference's poses (e.g. base_link), or 'X Y Z ROLL PITCH "
             "YAW' in degrees: the reference is moved to the LiDAR before comparing.",
    ),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Folder of the report; default MAP_DIR."),
) -> None:
    """Drift (ATE, RPE, KITTI %) before and after loop closure, and loop precision/recall, against a reference."""
    from slam_pr.evaluation import evaluate_run
    from slam_pr.io.tum import parse_pose

    ev = evaluate_run(map_dir, reference, topic=reference_topic, tf_frames=reference_tf, tolerance_s=tolerance,
                      max_fix_sigma=max_fix_sigma or None, out_dir=out,
                      extrinsic=None if extrinsic is None else parse_pose(extrinsic, "--extrinsic"))
    _print_summary("evaluated", ev.summary())
    _print_warnings(ev.warnings)


@app.command("dump-config")
def dump_config() -> None:
    """Print every mapping setting with its default, as YAML (edit it and pass --config)."""
    import yaml

    from slam_pr.mapping.config import MapConfig

    typer.echo(yaml.safe_dump(MapConfig().model_dump(mode="json"), sort_keys=False), nl=False)


@app.command()
def export(
    bag: list[Path] = typer.Argument(..., help="The bag (or split bags) that slam-pr map mapped."),
    map_dir: Path = typer.Option(..., "--map", "-m", help="Output folder of slam-pr map (trajectory.tum)."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder of the HORTO-3DLM sequence (must be empty or new)."),
    cloud: ExportCloud = typer.Option(
        ExportCloud.auto, "--cloud", help="scan: one deskewed scan per pose; merged: ON23-style merged clouds (16 beams); "
                                          "auto: the kind the map described (its run.json)."
    ),
    topic: Optional[str] = typer.Option(None, "--topic", "-t", help="PointCloud2 topic; default: the only one."),
    segments: Optional[Path] = typer.Option(
        None, "--segments", help="segments.json, GeoJSON (WGS84, placed by GNSS) or HORTO row boxes; default: MAP/segments.json, else derived."
    ),
    merge_distance: Optional[float] = typer.Option(
        None, "--merge-distance", min=0.0, help="m of path either side merged into a cloud (--cloud merged)."
    ),
    gnss_topic: str = typer.Option("/gnss", "--gnss-topic", help="NavSatFix topic (gps.txt, GNSS-placed segments)."),
    skip_bad: bool = typer.Option(False, "--skip-bad", help="Skip bad messages and bag scans the map lacks."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty --out folder."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Export a mapped bag as a HORTO-3DLM sequence: SLAM ground truth for place recognition.

    Clouds deskewed with the loop-closed trajectory, its poses as ground truth, segment labels,
    triplets and loop ground truth."""
    _export(bag, map_dir, out, cloud.value, topic=topic, segments=segments, merge_distance=merge_distance,
            gnss_topic=gnss_topic, skip_bad=skip_bad, overwrite=overwrite, quiet=quiet)


def _export(bag, map_dir: Path, out: Path, cloud: str, *, topic: Optional[str], segments: Optional[Path],
            merge_distance: Optional[float] = None, gnss_topic: str = "/gnss", skip_bad: bool = False,
            overwrite: bool = False, quiet: bool = False) -> None:
    from slam_pr.horto_export import MERGE_DISTANCE, export_horto, read_export_info
    from slam_pr.progress import progress_bar

    with progress_bar("export", enabled=not quiet) as update:
        seq = export_horto(
            bag, map_dir, out, cloud=cloud, topic=topic, segments_file=segments, gnss_topic=gnss_topic, skip_bad=skip_bad,
            merge_distance=MERGE_DISTANCE if merge_distance is None else merge_distance, progress=update,
            overwrite=overwrite,
        )
    info = read_export_info(seq)
    counts = info["counts"]
    _print_summary("exported", {
        "scans": counts["scans"], "cloud": info["cloud"] + (" (as the map described)" if cloud == "auto" else ""),
        "labels": info["labels"],
        "segments": f"{counts['segments']} ({counts['outside_segments']} scans outside)",
        "triplet anchors": counts["triplet_anchors"], "eval queries": counts["eval_queries"],
        "gps": "ENU at the first fix" if info["gps"] else "none (no fixes)", "time": f"{info['seconds']:.1f} s",
        "out": str(out),
    })


def _print_summary(title: str, values: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title, show_header=False, title_justify="left")
    for k, v in values.items():
        table.add_row(k.replace("_", " "), str(v))
    Console().print(table)


def _print_warnings(warnings: list[str]) -> None:
    """Each on stderr, after the summary: the outputs are written, but something looks wrong."""
    from rich.console import Console

    console = Console(stderr=True)
    for w in warnings:
        console.print(f"[bold yellow]warning:[/] {w}", highlight=False, soft_wrap=True)


def main(argv: list[str] | None = None) -> None:
    """Console entry point: run the app on ``argv`` (default: the command line), turning known
    errors into one line and exit status 1."""
    from pr_model.errors import PRModelError, print_error
    from slam_pr.errors import SlamPrError

    try:
        app(args=argv)
    except (SlamPrError, PRModelError, OSError) as e:
        if _state["debug"]:
            raise
        print_error(e)
        sys.exit(1)


if __name__ == "__main__":
    main()
