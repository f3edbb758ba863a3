"""Simulate a whole sequence and write it as a user's robot would have recorded it.

Into ``out_dir``: the bag (``/points``, ``/gnss`` where there is GNSS, ``/ground_truth``),
``ground_truth.tum``, ``segments.json`` (and ``segments.geojson``: the same in WGS84, as a GIS
draws them), ``simulation.yaml`` (every setting, resolved, plus what
was derived from them) and, with ``horto=True``, the sequence in HORTO-3DLM layout under
``horto/``. Every file is written atomically.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import yaml

from pr_model.atomic import atomic_write_text, replace_together
from slam_pr.errors import ConfigError
from slam_pr.geometry import invert
from slam_pr.io.bag_writer import BagWriter
from slam_pr.io.gnss import GPS_TXT_GAP_NS, GeodeticDatum, enu_to_geodetic, positions_at
from slam_pr.io.tum import write_tum
from slam_pr.sim import gnss as gnss_sim
from slam_pr.sim.config import RecordingParams, SimConfig
from slam_pr.sim.lidar import SPECS, Lidar, LidarSpec, SimScan
from slam_pr.sim.mesh import RayCaster
from slam_pr.sim.trajectory import Trajectory, plan
from slam_pr.sim.worlds import World, build_world

START_NS = 1_750_068_000_000_000_000  # 2025-06-16T10:00:00Z: the first sweep's start
TOPIC_POINTS, TOPIC_GNSS, TOPIC_GT = "/points", "/gnss", "/ground_truth"
FRAME_WORLD, FRAME_GNSS = "world", "gnss"
FRAME_LIDAR = {"velodyne": "velodyne", "ouster": "os_sensor"}

Progress = Callable[[int, int], None]


@dataclass
class SimResult:
    out_dir: Path
    bag: Path
    config: SimConfig  # resolved
    num_scans: int
    lost_scans: int  # swept but not recorded (``recording.gaps``)
    num_fixes: int
    path_length: float  # m
    duration: float  # s
    mean_points: float  # returns per scan

    def summary(self) -> dict:
        season = {} if self.config.world.foliage >= 1.0 else {"foliage": self.config.world.foliage}
        return {
            "bag": str(self.bag),
            "world": self.config.world.kind,
            **season,
            "sensor": self.config.sensor.name,
            "laps": self.config.trajectory.laps,
            "scans": self.num_scans,
            "lost_scans": self.lost_scans,
            "gnss_fixes": self.num_fixes,
            "path_length_m": round(self.path_length, 1),
            "duration_s": round(self.duration, 1),
            "mean_points_per_scan": round(self.mean_points),
        }


def bag_path(out_dir: Path, config: SimConfig) -> Path:
    """The bag's path: ``<world>_<sensor>.bag`` for ROS 1, a folder of that stem for ROS 2/mcap."""
    stem = f"{config.world.kind}_{config.sensor.name}"
    return out_dir / (f"{stem}.bag" if config.format == "ros1" else stem)


def sensor_spec(config: SimConfig) -> LidarSpec:
    spec = SPECS[config.sensor.name]
    overrides = {k: v for k, v in config.sensor.model_dump().items() if k != "name" and v is not None}
    return LidarSpec(**{**spec.__dict__, **overrides})


class Simulation:
    """A world, a drive through it and a LiDAR on the robot, ready to sweep (no files)."""

    def __init__(self, config: SimConfig) -> None:
        self.config = config.resolved()
        self.world: World = build_world(self.config.world)
        rng = np.random.default_rng(self.config.seed)
        self.trajectory: Trajectory = plan(self.world, self.config.trajectory, rng)
        self.spec = sensor_spec(self.config)
        self.lidar = Lidar(self.spec, RayCaster(self.world.mesh), np.random.default_rng([self.config.seed, 1]))
        # The last sweep must end inside the drive; the velodyne stamp is at the sweep's end.
        count = max(0, int(self.trajectory.duration * self.spec.rate_hz) - 1)
        if self.config.max_scans is not None:
            count = min(count, self.config.max_scans)
        self.sweep_indices = _recorded(count, self.spec.rate_hz, self.config.recording,
                                       np.random.default_rng([self.config.seed, 3]))
        self.num_scans = len(self.sweep_indices)
        self.lost_scans = count - self.num_scans
        self.stamps_ns = START_NS + self.lidar.stamp_offsets_ns(count)[self.sweep_indices]
        self.poses = self.trajectory.poses((self.stamps_ns - START_NS) * 1e-9)
        self.fixes: gnss_sim.GnssFixes | None = None
        if self.config.gnss.mode != "none":
            g = self.config.gnss
            fixes = gnss_sim.simulate(self.trajectory, g.mode, g.rate, np.random.default_rng([self.config.seed, 2]),
                                      g.lever_arm_m, g.clock_offset_s)
            keep = fixes.stamps_ns + START_NS <= self.stamps_ns[-1] if count else fixes.stamps_ns < 0
            self.fixes = gnss_sim.GnssFixes(fixes.stamps_ns[keep], fixes.enu[keep], fixes.covariance[keep], fixes.status[keep])

    @property
    def datum(self) -> GeodeticDatum:
        return GeodeticDatum(*self.world.datum)

    def sweeps(self) -> Iterator[SimScan]:
        for k in self.sweep_indices:
            yield self.lidar.sweep(self.trajectory, int(k), START_NS)


def _recorded(count: int, rate_hz: float, recording: RecordingParams, rng: np.random.Generator) -> np.ndarray:
    """Indices of the sweeps that reach the bag: all but ``recording.gaps`` runs of
    ``recording.gap_length`` seconds each, starting at random after the first 10 s (a recorder
    dropping messages under load; runs may overlap)."""
    keep = np.ones(count, dtype=bool)
    first, length = int(10 * rate_hz), max(1, round(recording.gap_length * rate_hz))
    if recording.gaps and count > first + length:
        for start in rng.integers(first, count - length, size=recording.gaps):
            keep[start : start + length] = False
    return np.flatnonzero(keep)


def _twist(trajectory: Trajectory, t: float, dt: float = 0.01) -> np.ndarray:
    """Body-frame (child frame) linear and angular velocity by central differences."""
    a, b = trajectory.poses(np.array([t - dt, t + dt]))
    rel = invert(a) @ b
    w = rel[:3, :3]
    angle = np.arccos(np.clip((np.trace(w) - 1) / 2, -1, 1))
    axis = np.array([w[2, 1] - w[1, 2], w[0, 2] - w[2, 0], w[1, 0] - w[0, 1]])
    omega = axis / (2 * np.sin(angle)) * angle if angle > 1e-9 else 0.5 * axis
    return np.concatenate([rel[:3, 3], omega]) / (2 * dt)


def _refuse_mixing(out_dir: Path, bag: Path, horto: bool) -> None:
    """Refuse a file as the output folder, or a folder holding an earlier simulated sequence whose
    bag or ``horto/`` this run would leave beside its own (another world, sensor or format; no
    ``--horto`` this time)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"{out_dir}: exists and is not a folder")
    if not (out_dir / "simulation.yaml").is_file():
        return
    left = [p for p in sorted(out_dir.iterdir()) if p != bag and (p.suffix == ".bag" or (p / "metadata.yaml").is_file())]
    if not horto and (out_dir / "horto").exists():
        left.append(out_dir / "horto")
    if left:
        names = ", ".join(p.name + ("/" if p.is_dir() else "") for p in left)
        raise ConfigError(f"{out_dir}: holds an earlier simulated sequence whose {names} this run would leave beside "
                          "its own; remove them or choose another folder")


def simulate(config: SimConfig, out_dir: str | Path, *, horto: bool = False, progress: Progress | None = None) -> SimResult:
    """Simulate ``config`` and write the sequence into ``out_dir`` (see the module docstring)."""
    out_dir = Path(out_dir)
    path = bag_path(out_dir, config.resolved())
    _refuse_mixing(out_dir, path, horto)
    out_dir.mkdir(parents=True, exist_ok=True)
    # Everything is written into a staging folder and moved in as one set at the end, so a run
    # that fails leaves an earlier sequence in out_dir whole, not mixed with half of this one.
    staging = Path(tempfile.mkdtemp(prefix=".slam-pr-simulate.tmp-", dir=out_dir))
    try:
        result = _simulate_into(config, staging, path, horto, progress)
        replace_together(out_dir, {p.name: p for p in staging.iterdir()})
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return result


def _simulate_into(config: SimConfig, out_dir: Path, final_bag: Path, horto: bool, progress: Progress | None) -> SimResult:
    """Write the sequence into ``out_dir`` (the staging folder); the result names ``final_bag``."""
    path = out_dir / final_bag.name
    sim = Simulation(config)
    cfg = sim.config
    frame = FRAME_LIDAR[sim.spec.layout]
    fixes = sim.fixes
    lat = lon = alt = None
    if fixes is not None:
        lat, lon, alt = enu_to_geodetic(fixes.enu, sim.datum)
    points_total = 0

    def recorded(bag: BagWriter) -> Iterator[SimScan]:
        """Write each sweep (and the fixes before it) to the bag, then yield it."""
        nonlocal points_total
        g = 0
        for k, scan in enumerate(sim.sweeps()):
            while fixes is not None and g < len(fixes.stamps_ns) and START_NS + fixes.stamps_ns[g] <= scan.stamp_ns:
                bag.write_navsatfix(
                    TOPIC_GNSS, int(START_NS + fixes.stamps_ns[g]), FRAME_GNSS,
                    float(lat[g]), float(lon[g]), float(alt[g]), fixes.covariance[g], int(fixes.status[g]),
                )
                g += 1
            bag.write_pointcloud(TOPIC_POINTS, scan.records, scan.stamp_ns, frame)
            t = (scan.stamp_ns - START_NS) * 1e-9
            bag.write_odometry(TOPIC_GT, scan.stamp_ns, FRAME_WORLD, frame, scan.pose, _twist(sim.trajectory, t))
            points_total += scan.num_points()
            if progress is not None:
                progress(k + 1, sim.num_scans)
            yield scan

    with BagWriter(path, cfg.format) as bag:
        scans = recorded(bag)
        if horto:
            from pr_model.horto import write_sequence

            gps = None
            if fixes is not None:
                # The fixes at each scan's stamp, in the world (ENU) frame, as slam-pr export
                # writes gps.txt.
                gps = positions_at(START_NS + fixes.stamps_ns, fixes.enu, sim.stamps_ns, GPS_TXT_GAP_NS)
            write_sequence(
                out_dir / "horto", (scan.deskewed() for scan in scans), sim.poses, timestamps=sim.stamps_ns,
                labels=sim.world.segments.label(sim.poses[:, :2, 3]), gps=gps, overwrite=True,
            )
            boxes = sim.world.segments.to_row_boxes(sim.poses[:, :3, 3])
            atomic_write_text(out_dir / "horto" / "row_boxes.json", json.dumps(boxes.to_dict(), indent=1) + "\n")
        else:
            for _ in scans:
                pass
    write_tum(out_dir / "ground_truth.tum", sim.stamps_ns, sim.poses)
    sim.world.segments.save(out_dir / "segments.json")
    atomic_write_text(out_dir / "segments.geojson", json.dumps(sim.world.segments.to_geojson(sim.datum)) + "\n")
    result = SimResult(
        out_dir=final_bag.parent,
        bag=final_bag,
        config=cfg,
        num_scans=sim.num_scans,
        lost_scans=sim.lost_scans,
        num_fixes=0 if fixes is None else len(fixes.stamps_ns),
        path_length=float(np.interp((sim.stamps_ns[-1] - START_NS) * 1e-9, sim.trajectory.t, sim.trajectory.s)) if sim.num_scans else 0.0,
        duration=(int(sim.stamps_ns[-1] - sim.stamps_ns[0]) * 1e-9 + 1.0 / sim.spec.rate_hz) if sim.num_scans else 0.0,
        mean_points=points_total / max(1, sim.num_scans),
    )
    record = {
        "config": cfg.model_dump(mode="json"),
        "derived": {
            **result.summary(),
            "start_stamp_ns": START_NS,
            "datum": sim.datum.to_dict(),
            "frames": {"world": "ENU at the datum; rows along x", "lidar": frame, "gnss_antenna": "at the LiDAR origin"},
            "topics": {"points": TOPIC_POINTS, "ground_truth": TOPIC_GT, **({"gnss": TOPIC_GNSS} if fixes is not None else {})},
            "sensor": {k: (list(v) if isinstance(v, tuple) else v) for k, v in sim.spec.__dict__.items()},
            "world_triangles": sim.world.mesh.num_triangles,
        },
    }
    atomic_write_text(out_dir / "simulation.yaml", yaml.safe_dump(record, sort_keys=False))
    _plot_overview(sim, out_dir / "overview.png")
    return result


def _plot_overview(sim: Simulation, path: Path) -> None:
    from slam_pr.plots import plot_site
    from slam_pr.sim.mesh import material_id

    mesh = sim.world.mesh
    leaf = mesh.materials == material_id("leaf")
    solid = ~leaf & ~np.isin(mesh.materials, [material_id("ground"), material_id("grass"), material_id("concrete")])
    foliage = mesh.vertices[mesh.faces[leaf][:, 0], :2]
    cfg = sim.config
    plot_site(
        path,
        sim.world.segments,
        sim.poses[:, :2, 3],
        foliage_xy=foliage[:: max(1, len(foliage) // 60000)],
        solids=mesh.vertices[mesh.faces[solid]][:, :, :2],
        gnss_xy=None if sim.fixes is None else sim.fixes.enu[:, :2],
        title=f"{cfg.world.kind}, {cfg.sensor.name}, {cfg.trajectory.laps} laps, seed {cfg.seed}: {sim.num_scans} scans",
    )
