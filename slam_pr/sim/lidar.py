"""Spinning LiDARs: Velodyne VLP-32C-like and Ouster OS1-16/64-like, with the sensor moving
during the sweep (each column fired from its own pose), range noise, dropouts, a return-energy
limit, intensity and per-point time in the driver's own conventions:

* ``vlp32``: unorganised cloud, fields x y z intensity ring time; ``header.stamp`` is the END of
  the sweep and ``time`` is float32 seconds relative to it (negative), like velodyne_pointcloud.
* ``os16`` / ``os64``: organised cloud (beams x 1024 columns) with NaN where there is no return;
  ``header.stamp`` is the START of the sweep and ``t`` is uint32 nanoseconds from it, like the
  Ouster ROS driver (which also pads each point to 48 bytes).

Points are expressed in the sensor frame at the instant each was measured (not deskewed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_pr.io.pointcloud2 import ouster_dtype, velodyne_dtype
from slam_pr.sim.mesh import REFLECTIVITY, RayCaster, material_id
from slam_pr.sim.trajectory import Trajectory

# Velodyne VLP-32C laser elevations (deg), from its user manual.
VLP32C_ELEVATIONS = (
    -25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667, -4.0, -3.667, -3.333, -3.0,
    -2.667, -2.333, -2.0, -1.667, -1.333, -1.0, -0.667, -0.333, 0.0, 0.333, 0.667, 1.0, 1.333,
    1.667, 2.333, 3.333, 4.667, 7.0, 10.333, 15.0,
)


@dataclass(frozen=True)
class LidarSpec:
    name: str
    elevations_deg: tuple[float, ...]  # one per beam, ascending
    columns: int  # firings per revolution
    rate_hz: float
    range_noise: float  # m, 1-sigma
    dropout: float  # probability a return is lost at random
    min_range: float
    max_range: float  # m, for a bright (reflectivity 0.3) target head-on
    layout: str  # "velodyne" or "ouster"
    # Intrinsic calibration errors, drawn once per sensor (1-sigma per beam): the driver reports
    # points along the nominal beam angles while the lasers fire slightly off them.
    elevation_error_deg: float = 0.08
    azimuth_error_deg: float = 0.05
    range_bias: float = 0.015
    # Mixed pixels: the fraction of leaf returns whose beam footprint also covers what lies behind
    # the leaf, so that the sensor reports a range in between (a uniform blend of the leaf's and
    # the next surface's). They streak along the beams, fixed to the sensor rather than the world.
    mixed_pixels: float = 0.0

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.rate_hz))


SPECS: dict[str, LidarSpec] = {
    "vlp32": LidarSpec("vlp32", VLP32C_ELEVATIONS, 1800, 10.0, 0.03, 0.03, 1.0, 100.0, "velodyne"),
    "os16": LidarSpec("os16", tuple(np.linspace(-16.6, 16.6, 16).tolist()), 1024, 10.0, 0.02, 0.02, 0.8, 100.0, "ouster"),
    "os64": LidarSpec("os64", tuple(np.linspace(-22.5, 22.5, 64).tolist()), 1024, 10.0, 0.02, 0.02, 0.8, 100.0, "ouster"),
}


# Foliage moves in the wind: a beam that hit a leaf in the static mesh misses it with this
# probability (and flies on), and leaf returns jitter in range. Canopy returns therefore do not
# repeat from sweep to sweep, as in a real orchard, and registration leans on trunks and posts.
FOLIAGE_PASS = 0.35
FOLIAGE_JITTER = 0.05  # m, 1-sigma
_LEAF = material_id("leaf")


@dataclass
class SimScan:
    """One simulated sweep: the PointCloud2 records, its header stamp, and the true pose."""

    records: np.ndarray  # structured, (N,) velodyne or (beams, columns) ouster
    stamp_ns: int
    pose: np.ndarray  # 4x4 world-from-sensor at stamp_ns (the ground truth)
    column_poses: np.ndarray  # (columns, 4, 4) world-from-sensor at each firing
    column: np.ndarray  # firing index of each record (same shape as records)

    def num_points(self) -> int:
        return int(np.count_nonzero(np.isfinite(self.records["x"])))

    def deskewed(self) -> np.ndarray:
        """(N, 4) x y z intensity of the returns in the sensor frame at ``stamp_ns``, motion
        removed with the true trajectory (what perfect deskewing would give)."""
        rec = self.records.reshape(-1)
        ok = np.isfinite(rec["x"])
        rec, col = rec[ok], self.column.reshape(-1)[ok]
        xyz = np.stack([rec["x"], rec["y"], rec["z"]], 1).astype(np.float64)
        rel = (np.linalg.inv(self.pose) @ self.column_poses)[col]
        xyz = (rel[:, :3, :3] @ xyz[:, :, None])[:, :, 0] + rel[:, :3, 3]
        return np.concatenate([xyz, rec["intensity"][:, None]], 1).astype(np.float32)


class Lidar:
    """Simulates sweeps of ``spec`` along ``trajectory`` in the world of ``caster``."""

    def __init__(self, spec: LidarSpec, caster: RayCaster, rng: np.random.Generator) -> None:
        self.spec = spec
        self.caster = caster
        self.rng = rng
        el = np.deg2rad(np.asarray(spec.elevations_deg))
        # Clockwise spin seen from above, as both makers' sensors turn.
        azimuth = -2 * np.pi * np.arange(spec.columns) / spec.columns
        self._dirs = _directions(el[None, :], azimuth[:, None])  # (columns, beams, 3), nominal
        calib = np.random.default_rng([rng.integers(1 << 31), 7])
        el_true = el + np.deg2rad(calib.normal(0, spec.elevation_error_deg, spec.beams))
        az_true = azimuth[:, None] + np.deg2rad(calib.normal(0, spec.azimuth_error_deg, spec.beams))[None, :]
        self._true_dirs = _directions(el_true[None, :], az_true)
        self._range_bias = np.tile(calib.normal(0, spec.range_bias, spec.beams), spec.columns)
        self._stamp_in_sweep_ns = spec.period_ns if spec.layout == "velodyne" else 0
        self._column_ns = np.round((np.arange(spec.columns) + 0.5) * spec.period_ns / spec.columns).astype(np.int64)
        # Per ray, in firing order (column-major, as the directions are flattened).
        shape = (spec.columns, spec.beams)
        self._ray_beam = np.broadcast_to(np.arange(spec.beams)[None, :], shape).reshape(-1)
        self._ray_column = np.broadcast_to(np.arange(spec.columns)[:, None], shape).reshape(-1)
        self._ray_ns = np.broadcast_to(self._column_ns[:, None], shape).reshape(-1)

    def sweep(self, trajectory: Trajectory, index: int, start_ns: int) -> SimScan:
        """Sweep ``index`` (0-based), the sequence starting at epoch ``start_ns``."""
        spec = self.spec
        sweep_start = index * spec.period_ns  # ns since the sequence start
        col_t = (sweep_start + self._column_ns) * 1e-9
        poses = trajectory.poses(col_t)  # (columns, 4, 4)
        dirs_world = (self._true_dirs @ np.swapaxes(poses[:, :3, :3], 1, 2)).reshape(-1, 3)
        origins = np.broadcast_to(poses[:, None, :3, 3], (spec.columns, spec.beams, 3)).reshape(-1, 3)
        rng_true, material, cos_inc = self._cast_through_foliage(origins, dirs_world)
        reflect = REFLECTIVITY[material]
        # Return energy ~ reflectivity * cos(incidence) / range^2; max_range is for 0.3 head-on.
        reach = spec.max_range * np.sqrt(np.clip(reflect * cos_inc, 0, None) / 0.3)
        sigma = np.where(material == _LEAF, np.hypot(spec.range_noise, FOLIAGE_JITTER), spec.range_noise)
        measured = rng_true + self._range_bias + sigma * self.rng.standard_normal(rng_true.shape)
        ok = (
            np.isfinite(rng_true)
            & (rng_true <= np.minimum(reach, spec.max_range))
            & (measured >= spec.min_range)
            & (self.rng.uniform(size=rng_true.shape) >= spec.dropout)
        )
        dirs = self._dirs.reshape(-1, 3)
        stamp_rel = sweep_start + self._stamp_in_sweep_ns  # velodyne: end of sweep; ouster: start
        if spec.layout == "velodyne":
            idx = np.flatnonzero(ok)
            xyz = (dirs[idx] * measured[idx, None]).astype(np.float32)
            rec = np.zeros(len(idx), dtype=velodyne_dtype())
            rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
            shade = reflect[idx] * (0.3 + 0.7 * cos_inc[idx])
            rec["intensity"] = np.clip(255 * shade + self.rng.normal(0, 3, ok.shape)[idx], 0, 255)
            rec["ring"] = self._ray_beam[idx]
            rec["time"] = (self._ray_ns[idx] - spec.period_ns) * 1e-9
            column = self._ray_column[idx]
        else:
            xyz = (dirs * np.where(ok, measured, 0.0)[:, None]).astype(np.float32)
            shade = reflect * (0.3 + 0.7 * cos_inc)
            # Organised: rows are beams from the top down, as the Ouster driver orders them.
            rec = np.zeros((spec.beams, spec.columns), dtype=ouster_dtype())
            grid = lambda a: a.reshape(spec.columns, spec.beams).T[::-1]  # noqa: E731
            okg = grid(ok)
            for axis, name in enumerate("xyz"):
                rec[name] = np.where(okg, grid(xyz[:, axis]), np.nan)
            signal = shade * 3000.0 / (1.0 + (np.nan_to_num(measured, posinf=1e3) / 15.0) ** 2)
            rec["intensity"] = np.where(okg, grid(signal + self.rng.normal(0, 5, signal.shape)).clip(0), 0)
            rec["t"] = grid(self._ray_ns).astype(np.uint32)
            rec["reflectivity"] = np.where(okg, grid(np.clip(reflect * 255, 0, 255)), 0).astype(np.uint16)
            rec["ring"] = np.arange(spec.beams)[:, None]
            rec["ambient"] = self.rng.poisson(60, rec.shape).astype(np.uint16)
            rec["range"] = np.where(okg, grid(np.round(np.where(ok, measured, 0) * 1000)), 0).astype(np.uint32)
            column = grid(self._ray_column)
        pose = trajectory.poses(np.array([stamp_rel * 1e-9]))[0]
        return SimScan(records=rec, stamp_ns=start_ns + stamp_rel, pose=pose, column_poses=poses, column=column)

    def _cast_through_foliage(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rng, material, cos_inc = self.caster.cast(origins, dirs)
        offset = np.zeros_like(rng)
        for u in self.rng.uniform(size=(2, len(rng))):  # at most two leaves swayed out of a beam's way
            passed = np.flatnonzero((material == _LEAF) & (u < FOLIAGE_PASS))
            if len(passed) == 0:
                break
            step = rng[passed] + 0.01
            offset[passed] += step
            r2, m2, c2 = self.caster.cast(origins[passed] + dirs[passed] * offset[passed, None], dirs[passed])
            rng[passed], material[passed], cos_inc[passed] = r2, m2, c2
        rng = rng + offset
        if self.spec.mixed_pixels > 0:
            self._mix_leaf_edges(rng, material, origins, dirs)
        return rng, material, cos_inc

    def _mix_leaf_edges(self, rng: np.ndarray, material: np.ndarray, origins: np.ndarray, dirs: np.ndarray) -> None:
        """Turn ``spec.mixed_pixels`` of the leaf returns into mixed pixels, in place."""
        u = self.rng.uniform(size=(2, len(rng)))
        mixed = (material == _LEAF) & np.isfinite(rng) & (u[0] < self.spec.mixed_pixels)
        idx = np.flatnonzero(mixed)
        start = rng[idx] + 0.01
        behind, _, _ = self.caster.cast(origins[idx] + dirs[idx] * start[:, None], dirs[idx])
        # Nothing behind within reach: the blend is with open sky, up to 5 m past the leaf.
        far = np.where(np.isfinite(behind), start + behind, start + 5.0)
        rng[idx] += u[1, idx] * (far - rng[idx])

    def stamp_offsets_ns(self, count: int) -> np.ndarray:
        """``header.stamp`` of sweeps 0..count-1, ns after the sequence start."""
        return np.arange(count, dtype=np.int64) * self.spec.period_ns + self._stamp_in_sweep_ns


def _directions(elevation: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    """Unit vectors (..., 3) for broadcastable elevation and azimuth arrays (radians)."""
    elevation, azimuth = np.broadcast_arrays(elevation, azimuth)
    ce = np.cos(elevation)
    return np.stack([ce * np.cos(azimuth), ce * np.sin(azimuth), np.sin(elevation)], axis=-1)
