"""Tomatoes in a Venlo glasshouse: tall dense plant walls on high wires, heating-pipe rails in
each path, columns, gutters and trusses, glass walls that return only some beams, a concrete
service path at each end. Flat floor, and no GNSS inside."""

from __future__ import annotations

import numpy as np

from slam_pr.sim.config import WorldParams
from slam_pr.sim.mesh import MeshBuilder, random_leaves, seasonal_leaves
from slam_pr.sim.terrain import Terrain
from slam_pr.sim.worlds import headlands
from slam_pr.sim.worlds.base import World, lanes_y, plant_rows_y

HEADLAND_DEPTH = 7.5  # the bulb turns reach 5.8 m beyond the rows; service objects stand beyond them
TURN_REACH = 6.5  # m beyond the rows kept free of columns
LEAF_DENSITY = 300.0  # per m^3 of plant wall: mean free path ~0.6 m with 15 cm leaves
ROOF_HEIGHT = 4.5
BAY_ROWS = 4  # plant rows per structural bay
GLASS_KEEP = 0.1


def build(params: WorldParams) -> World:
    rng = np.random.default_rng(params.seed)
    terrain = Terrain(rng, flat=True)
    b = MeshBuilder()
    length = params.row_length
    ys = plant_rows_y(params)
    x0, x1 = -HEADLAND_DEPTH - 1.5, length + HEADLAND_DEPTH + 1.5
    y0, y1 = float(ys[0]) - 1.0, float(ys[-1]) + 1.0
    terrain.add_mesh(b, rng, (x0, x1, y0, y1), resolution=0.4, roughness=0.003, material="concrete")
    leaves, stems0, stems1 = [], [], []
    for y in ys:
        b.box([length / 2, y, 0.3], [length, 0.25, 0.12], 0.0, "plastic")  # growing gutter
        sx = np.arange(0.2, length, params.plant_spacing)
        lean = rng.normal(0, 0.05, (len(sx), 2))
        stems0.append(np.stack([sx, np.full_like(sx, y), np.full_like(sx, 0.35)], 1))
        stems1.append(np.stack([sx + lean[:, 0], y + lean[:, 1], np.full_like(sx, 3.4)], 1))
        volume = length * 0.6 * 2.8
        n = int(LEAF_DENSITY * volume)
        # Density varies along the row (older and younger plants, de-leafed stretches).
        u = rng.uniform(size=n)
        keep = u < 0.6 + 0.4 * np.sin(rng.uniform(0, 2 * np.pi) + np.linspace(0, 6 * np.pi, n)) ** 2
        pts = rng.uniform([0.0, y - 0.3, 0.5], [length, y + 0.3, 3.3], (n, 3))[keep]
        leaves.append(pts)
        b.cylinders([[0.0, y, 3.5]], [[length, y, 3.5]], 0.004, "wire", sides=3)  # high wire
    b.cylinders(np.concatenate(stems0), np.concatenate(stems1), 0.01, "leaf", sides=4)
    b.triangles(seasonal_leaves(random_leaves(rng, np.concatenate(leaves), 0.15), params.foliage, params.seed), "leaf")
    for y in lanes_y(params):
        for side in (-0.275, 0.275):
            b.cylinders([[-0.2, y + side, 0.1]], [[length + 0.2, y + side, 0.1]], 0.026, "metal", sides=8)
    # Structure: columns on bay lines, gutters along x, trusses across.
    col_y = ys[::BAY_ROWS]
    col_x = np.arange(x0 + 1.0, x1 - 0.5, 4.0)
    # The main paths at the row ends are kept clear for the robot's turns (they reach 5.8 m
    # beyond the rows): no columns there, as trolleys turn there in a real glasshouse too.
    clear = ((col_x > -TURN_REACH) & (col_x < 0.0)) | ((col_x > length) & (col_x < length + TURN_REACH))
    cx, cy = np.meshgrid(col_x[~clear], col_y)
    b.boxes(np.stack([cx.ravel(), cy.ravel(), np.full(cx.size, ROOF_HEIGHT / 2)], 1), [0.1, 0.1, ROOF_HEIGHT], 0.0, "metal")
    for y in col_y:
        b.box([(x0 + x1) / 2, y, ROOF_HEIGHT], [x1 - x0, 0.2, 0.15], 0.0, "metal")
    for x in col_x:
        b.cylinders([[x, y0, ROOF_HEIGHT - 0.3]], [[x, y1, ROOF_HEIGHT - 0.3]], 0.03, "metal", sides=5)
    # Walls: a concrete kicker, mullions every metre, and glass that returns a few beams.
    for wx in (x0, x1):
        b.box([wx, (y0 + y1) / 2, 0.3], [0.15, y1 - y0, 0.6], 0.0, "concrete")
        my = np.arange(y0, y1, 1.0)
        b.boxes(np.stack([np.full_like(my, wx), my, np.full_like(my, ROOF_HEIGHT / 2)], 1), [0.06, 0.06, ROOF_HEIGHT], 0.0, "metal")
    for wy in (y0, y1):
        b.box([(x0 + x1) / 2, wy, 0.3], [x1 - x0, 0.15, 0.6], 0.0, "concrete")
        mx = np.arange(x0, x1, 1.0)
        b.boxes(np.stack([mx, np.full_like(mx, wy), np.full_like(mx, ROOF_HEIGHT / 2)], 1), [0.06, 0.06, ROOF_HEIGHT], 0.0, "metal")
    _glass(b, rng, x0, x1, y0, y1)
    _service_paths(b, terrain, rng, length, float(ys[0]), float(ys[-1]))
    return World.assemble(params, b.build(), terrain, HEADLAND_DEPTH, (52.0100, 4.2100, 0.0))  # Westland, the Netherlands


def _glass(b: MeshBuilder, rng: np.random.Generator, x0: float, x1: float, y0: float, y1: float) -> None:
    panes = []
    for wx in (x0, x1):
        for y in np.arange(y0, y1, 1.0):
            for z in np.arange(0.6, ROOF_HEIGHT, 1.0):
                if rng.uniform() < GLASS_KEEP:
                    panes.append([[wx, y, z], [wx, y + 1, z], [wx, y + 1, z + 1], [wx, y, z + 1]])
    for wy in (y0, y1):
        for x in np.arange(x0, x1, 1.0):
            for z in np.arange(0.6, ROOF_HEIGHT, 1.0):
                if rng.uniform() < GLASS_KEEP:
                    panes.append([[x, wy, z], [x + 1, wy, z], [x + 1, wy, z + 1], [x, wy, z + 1]])
    if panes:
        p = np.asarray(panes, dtype=np.float64)
        b.triangles(np.concatenate([p[:, [0, 1, 2]], p[:, [0, 2, 3]]]), "plastic")


def _service_paths(b: MeshBuilder, t: Terrain, rng: np.random.Generator, length: float, ya: float, yb: float) -> None:
    """Trolleys, crates and tanks along the end paths, different at each end."""
    width = yb - ya
    for k in range(3):
        y = ya + (k + 0.5) * width / 3 + rng.uniform(-0.8, 0.8)
        x = -HEADLAND_DEPTH + 0.2
        b.box([x, y, 0.5], [1.2, 0.6, 0.05], 0.0, "metal")  # pipe-rail trolley deck
        b.cylinders([[x - 0.5, y - 0.25, 0.05], [x + 0.5, y - 0.25, 0.05]], [[x - 0.5, y - 0.25, 0.5], [x + 0.5, y - 0.25, 0.5]], 0.02, "metal")
    headlands.bins(b, t, -HEADLAND_DEPTH + 0.2, ya + 0.8 * width, np.pi / 2, rng)
    headlands.tank(b, t, length + HEADLAND_DEPTH - 0.6, ya + 0.3 * width, r=0.7, h=1.8)
    b.box([length + HEADLAND_DEPTH - 0.5, ya + 0.7 * width, 1.0], [0.8, 2.0, 2.0], 0.0, "painted")  # irrigation unit
