"""Distinct objects in the headlands (sheds, fences, vehicles, bins, tanks), so that the two ends
of a plantation, unlike its rows, can be told apart."""

from __future__ import annotations

import numpy as np

from slam_pr.sim.mesh import MeshBuilder
from slam_pr.sim.terrain import Terrain


def shed(b: MeshBuilder, t: Terrain, x: float, y: float, yaw: float, w: float = 4.0, d: float = 3.0, h: float = 2.6) -> None:
    z = float(t.height(x, y))
    b.box([x, y, z + h / 2], [w, d, h], yaw, "wood")
    # Pitched roof as two slanted slabs.
    c, s = np.cos(yaw), np.sin(yaw)
    for side in (-1, 1):
        off = side * d / 4
        cx, cy = x - s * off, y + c * off
        roof = MeshBuilder()
        roof.box([0, 0, 0], [w + 0.4, d / 2 + 0.3, 0.08], 0.0, "metal")
        m = roof.build()
        tilt = side * np.deg2rad(20)
        rx = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
        rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        verts = m.vertices @ (rz @ rx).T + [cx, cy, z + h + d / 4 * np.tan(abs(tilt))]
        b.add(verts, m.faces, "metal")


def fence(b: MeshBuilder, t: Terrain, x: float, y0: float, y1: float, rng: np.random.Generator) -> None:
    """A post-and-rail fence along y at x (post every ~2.5 m, three rails)."""
    ys = np.arange(y0, y1 + 1e-6, rng.uniform(2.2, 2.8))
    zs = t.height(np.full_like(ys, x), ys)
    b.boxes(np.stack([np.full_like(ys, x), ys, zs + 0.6], 1), [0.12, 0.12, 1.2], 0.0, "wood")
    for h in (0.35, 0.7, 1.05):
        mid = 0.5 * (ys[:-1] + ys[1:])
        zm = t.height(np.full_like(mid, x), mid)
        b.boxes(np.stack([np.full_like(mid, x), mid, zm + h], 1), np.stack([np.full_like(mid, 0.04), np.diff(ys), np.full_like(mid, 0.1)], 1), 0.0, "wood")


def tractor(b: MeshBuilder, t: Terrain, x: float, y: float, yaw: float) -> None:
    z = float(t.height(x, y))
    c, s = np.cos(yaw), np.sin(yaw)

    def at(fwd: float, left: float) -> tuple[float, float]:
        return x + c * fwd - s * left, y + s * fwd + c * left

    b.box([*at(0.3, 0), z + 1.1], [2.6, 1.1, 0.9], yaw, "painted")  # bonnet and body
    b.box([*at(-0.6, 0), z + 2.0], [1.2, 1.3, 1.4], yaw, "metal")  # cab
    for fwd, left, r, wd in ((-0.9, 0.85, 0.75, 0.45), (-0.9, -0.85, 0.75, 0.45), (1.2, 0.75, 0.45, 0.3), (1.2, -0.75, 0.45, 0.3)):
        cx, cy = at(fwd, left)
        ax, ay = -s * wd / 2, c * wd / 2
        b.cylinders([[cx - ax, cy - ay, z + r]], [[cx + ax, cy + ay, z + r]], r, "ground", sides=12)


def trailer(b: MeshBuilder, t: Terrain, x: float, y: float, yaw: float) -> None:
    z = float(t.height(x, y))
    b.box([x, y, z + 0.9], [3.5, 1.8, 0.1], yaw, "metal")
    c, s = np.cos(yaw), np.sin(yaw)
    for side in (-1, 1):
        b.box([x - s * side * 0.9, y + c * side * 0.9, z + 1.15], [3.5, 0.05, 0.5], yaw, "metal")


def bins(b: MeshBuilder, t: Terrain, x: float, y: float, yaw: float, rng: np.random.Generator) -> None:
    """Stacks of 1.2 x 1.0 x 0.75 m fruit bins."""
    c, s = np.cos(yaw), np.sin(yaw)
    for k in range(int(rng.integers(2, 6))):
        fx = k * 1.3
        bx, by = x + c * fx, y + s * fx
        z = float(t.height(bx, by))
        for level in range(int(rng.integers(1, 4))):
            b.box([bx, by, z + 0.375 + 0.76 * level], [1.2, 1.0, 0.75], yaw, "wood")


def tank(b: MeshBuilder, t: Terrain, x: float, y: float, r: float = 1.0, h: float = 2.2) -> None:
    z = float(t.height(x, y))
    b.cylinders([[x, y, z]], [[x, y, z + h]], r, "plastic", sides=16)
    b.box([x, y, z + h], [1.4 * r, 1.4 * r, 0.05], 0.0, "plastic")


def populate(b: MeshBuilder, t: Terrain, rng: np.random.Generator, side: str, x_near: float, y0: float, y1: float) -> None:
    """Headland objects at distance ``x_near`` beyond the rows' end on ``side`` ('west'/'east').

    The two headlands get different kinds of objects. ``x_near`` leaves room for U-turns.
    """
    sign = -1.0 if side == "west" else 1.0
    width = y1 - y0

    def ypos(frac: float) -> float:
        return y0 + frac * width + rng.uniform(-1.0, 1.0)

    fence(b, t, x_near + sign * rng.uniform(5.0, 6.5), y0 - 4.0, y1 + 4.0, rng)
    if side == "west":
        shed(b, t, x_near + sign * 3.0, ypos(0.25), rng.uniform(-0.2, 0.2))
        bins(b, t, x_near + sign * 1.0, ypos(0.7), np.pi / 2 + rng.uniform(-0.1, 0.1), rng)
    else:
        tractor(b, t, x_near + sign * 2.5, ypos(0.3), np.pi / 2 + rng.uniform(-0.3, 0.3))
        trailer(b, t, x_near + sign * 2.5, ypos(0.75), np.pi / 2 + rng.uniform(-0.2, 0.2))
        tank(b, t, x_near + sign * 4.0, ypos(1.0) + 2.0)
