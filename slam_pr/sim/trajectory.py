"""The robot's drive: serpentine laps through the rows with U-turns in the headlands.

Lap 1 drives the rows from south to north, alternating direction; lap 2 drives them back from
north to south, so each row is revisited in the opposite direction; lap 3 repeats lap 1 (a
same-direction revisit), and so on. Adjacent rows are joined by a U-turn; a row driven twice in
a row (a lap boundary) by a bulb turn. The robot starts at rest, accelerates, slows in turns,
and pitches and rolls with the ground. Poses are of the LiDAR (sensor frame) in the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_pr.geometry import pose_matrix, rpy_to_matrix
from slam_pr.sim.config import TrajectoryParams
from slam_pr.sim.worlds.base import World

DS = 0.02  # m, path sampling
ROW_OVERSHOOT = 1.0  # m driven beyond the rows' ends before turning
LATERAL_ACCEL = 0.35  # m/s^2, comfortable for a skid-steer platform on grass
WHEELBASE, TRACK = 0.8, 0.6  # m, Husky-like
VIB_WAVELENGTH = (0.8, 3.0)  # m of travel per rocking cycle over bumps (0.4-1.6 Hz in the rows)
VIB_TILT_DEG = 0.6  # pitch and roll shake amplitude of a mast on rough grass
VIB_YAW_DEG = 0.3  # skid-steer yaw wobble
VIB_HEAVE = 0.004  # m


def _arc(start: np.ndarray, heading: float, radius: float, sweep: float) -> tuple[np.ndarray, float]:
    """Points of a circular arc from ``start`` (turning left for sweep > 0), and the end heading."""
    n = max(2, int(abs(sweep) * radius / DS) + 1)
    turn = np.sign(sweep)
    center = start + radius * turn * np.array([-np.sin(heading), np.cos(heading)])
    a0 = heading - turn * np.pi / 2
    a = a0 + np.linspace(0, sweep, n)
    return center + radius * np.stack([np.cos(a), np.sin(a)], 1), heading + sweep


def _line(start: np.ndarray, end: np.ndarray) -> np.ndarray:
    n = max(2, int(np.linalg.norm(end - start) / DS) + 1)
    return start + np.linspace(0, 1, n)[:, None] * (end - start)


def u_turn(start: np.ndarray, heading: float, lateral: float, radius: float, run_out: float = 0.5) -> list[np.ndarray]:
    """A turn from ``start`` (heading ``heading``) back onto the parallel line ``lateral`` m to the
    left (negative: right), heading the other way. Wide offsets use two quarter arcs and a
    straight; narrow ones (down to zero: the same row) a bulb turn, curvature never above 1/radius."""
    side = 1.0 if lateral >= 0 else -1.0
    d = abs(lateral)
    fwd = np.array([np.cos(heading), np.sin(heading)])
    left = np.array([-fwd[1], fwd[0]]) * side
    p = start + run_out * fwd
    pieces = [_line(start, p)]
    if d >= 2 * radius:
        arc1, h = _arc(p, heading, radius, side * np.pi / 2)
        q = arc1[-1] + (d - 2 * radius) * left
        arc2, h = _arc(q, h, radius, side * np.pi / 2)
        pieces += [arc1, _line(arc1[-1], q), arc2]
    else:
        # Bulb: turn away by beta, round by pi + 2 beta, back by beta; solve beta for the offset.
        def end_offset(beta: float) -> np.ndarray:
            a1, h1 = _arc(p, heading, radius, -side * beta)
            a2, h2 = _arc(a1[-1], h1, radius, side * (np.pi + 2 * beta))
            a3, _ = _arc(a2[-1], h2, radius, -side * beta)
            return [a1, a2, a3]

        lo, hi = 0.0, np.pi / 2
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            off = float(np.dot(end_offset(mid)[-1][-1] - p, left))
            lo, hi = (mid, hi) if off > d else (lo, mid)
        pieces += end_offset(0.5 * (lo + hi))
    end = pieces[-1][-1]
    pieces.append(_line(end, end - run_out * fwd))
    return pieces


def traversals(rows: int, laps: int) -> list[tuple[int, int]]:
    """(row index, direction +1 east / -1 west) for each row drive, lap after lap.

    Each drive ends at the other end of its row, so the direction simply alternates; at a lap
    boundary the last row is driven again, the other way."""
    order = [i for lap in range(laps) for i in (range(rows) if lap % 2 == 0 else range(rows - 1, -1, -1))]
    return [(row, 1 if k % 2 == 0 else -1) for k, row in enumerate(order)]


def _unique(points: np.ndarray) -> np.ndarray:
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-6])
    return points[keep]


@dataclass
class Trajectory:
    """Continuous-time sensor trajectory; ``poses(t)`` gives 4x4 world-from-sensor poses."""

    t: np.ndarray  # (K,) s, from 0
    s: np.ndarray  # (K,) arc length, m
    xy: np.ndarray  # (K, 2)
    yaw: np.ndarray  # (K,) unwrapped heading, rad
    world: World
    params: TrajectoryParams
    vib: np.ndarray  # (3, 4, n) shake waves: wavenumber (rad/m), amplitude, phase

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def poses(self, times: np.ndarray) -> np.ndarray:
        times = np.asarray(times, dtype=np.float64)
        s = np.interp(times, self.t, self.s)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        yaw = np.interp(s, self.s, self.yaw)
        c, si = np.cos(yaw), np.sin(yaw)
        # The ground under the front, rear, left and right wheels, in one call.
        along_x, along_y, across_x, across_y = c * WHEELBASE / 2, si * WHEELBASE / 2, si * TRACK / 2, c * TRACK / 2
        hf, hr, hl, hri = self.world.terrain.height(
            np.concatenate([x + along_x, x - along_x, x - across_x, x + across_x]),
            np.concatenate([y + along_y, y - along_y, y + across_y, y - across_y]),
        ).reshape(4, -1)
        # Ground roughness shakes the platform as a function of distance travelled.
        k, a, ph = self.vib
        shake = (a[None] * np.sin(s[:, None, None] * k[None] + ph[None])).sum(-1)  # (M, 4)
        pitch = -np.arctan2(hf - hr, WHEELBASE) + shake[:, 0]
        roll = np.arctan2(hl - hri, TRACK) + shake[:, 1]
        z = 0.25 * (hf + hr + hl + hri) + shake[:, 3]
        rot = rpy_to_matrix(roll, pitch, yaw + shake[:, 2])
        up = rot[..., :, 2]
        origin = np.stack([x, y, z], 1) + self.params.sensor_height * up
        return pose_matrix(origin, rot)


def plan(world: World, params: TrajectoryParams, rng: np.random.Generator) -> Trajectory:
    """Plan the serpentine drive through ``world`` and time it with the speed profile."""
    length = world.row_length
    spacing = float(world.params.row_spacing)
    radius = float(np.clip(spacing / 2, 1.2, 2.0))
    drives = traversals(len(world.lanes), params.laps)
    first_row = drives[0][0]
    x_west, x_east = -ROW_OVERSHOOT, length + ROW_OVERSHOOT
    start = np.array([x_west - 2.0, world.lanes[first_row]])
    pieces: list[np.ndarray] = [start[None]]
    for k, (row, direction) in enumerate(drives):
        y = world.lanes[row]
        a = np.array([x_west if direction > 0 else x_east, y])
        b = np.array([x_east if direction > 0 else x_west, y])
        pieces.append(_line(pieces[-1][-1], a))
        pieces.append(_line(a, b))
        if k + 1 < len(drives):
            lateral = world.lanes[drives[k + 1][0]] - y
            heading = 0.0 if direction > 0 else np.pi
            # Lateral offset is to the left of travel: north when heading west is to the right.
            pieces += u_turn(b, heading, lateral * direction, radius)
    last = pieces[-1][-1]
    last_dir = drives[-1][1]
    pieces.append(_line(last, last + np.array([2.0 * last_dir, 0.0])))
    xy = _unique(np.concatenate(pieces))
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    s_grid = np.arange(0.0, s[-1], DS)
    xy = np.stack([np.interp(s_grid, s, xy[:, 0]), np.interp(s_grid, s, xy[:, 1])], 1)
    d = np.gradient(xy, DS, axis=0)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    # Smooth heading over ~0.3 m: a real platform does not turn instantly at a line-arc joint.
    w = int(0.3 / DS)
    kernel = np.ones(w) / w
    yaw = np.convolve(np.pad(yaw, (w // 2, w - 1 - w // 2), mode="edge"), kernel, mode="valid")
    curvature = np.abs(np.gradient(yaw, DS))
    v_limit = np.where(
        curvature < 0.05,
        params.row_speed,
        np.clip(np.sqrt(LATERAL_ACCEL / np.maximum(curvature, 1e-6)), params.turn_speed, params.row_speed),
    )
    v = v_limit.copy()
    v[0] = 0.0
    v[-1] = 0.0
    two_a_ds = 2 * params.acceleration * DS
    for i in range(1, len(v)):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + two_a_ds))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + two_a_ds))
    dt = 2 * DS / np.maximum(v[:-1] + v[1:], 1e-6)
    t = np.concatenate([[0.0], np.cumsum(dt)]) + params.start_pause
    # Hold still during the pause: prepend a sample at t = 0 with the same place.
    t = np.concatenate([[0.0], t])
    s_grid = np.concatenate([[0.0], s_grid])
    xy = np.concatenate([xy[:1], xy])
    yaw = np.concatenate([yaw[:1], yaw])
    # Platform shake from rough ground: pitch, roll, yaw (rad) and heave (m) as sums of waves in
    # distance travelled, so that it stops when the robot stops.
    n = 4
    amplitude = np.array([np.deg2rad(VIB_TILT_DEG), np.deg2rad(VIB_TILT_DEG), np.deg2rad(VIB_YAW_DEG), VIB_HEAVE])
    if world.params.kind == "greenhouse":
        amplitude *= 0.3  # pipe rails and concrete: a smoother ride
    vib = np.stack(
        [
            2 * np.pi / rng.uniform(*VIB_WAVELENGTH, (4, n)),
            np.repeat(amplitude[:, None], n, axis=1) / np.sqrt(n),
            rng.uniform(0, 2 * np.pi, (4, n)),
        ]
    )  # (3, 4, n): wavenumber, amplitude, phase
    return Trajectory(t=t, s=s_grid, xy=xy, yaw=yaw, world=world, params=params, vib=vib)
