"""Apple/cherry orchard on a trellis: trunks, permeable canopies of many small leaves with a
different random shape per tree, trellis posts and wires, rough grass ground."""

from __future__ import annotations

import numpy as np

from slam_pr.sim.config import WorldParams
from slam_pr.sim.mesh import MeshBuilder, random_leaves, seasonal_leaves
from slam_pr.sim.terrain import Terrain
from slam_pr.sim.worlds import headlands
from slam_pr.sim.worlds.base import World, plant_rows_y, site_bounds

HEADLAND_DEPTH = 9.0
LEAF_SIZE = 0.12  # m, side of a leaf triangle (a small cluster of real leaves)
LEAF_DENSITY = 300.0  # leaves per m^3 of canopy: a beam's mean free path in the canopy is ~1 m
POST_SPACING = 10.0
WIRE_HEIGHTS = (0.8, 1.4, 2.0, 2.6)


def _canopy_points(rng: np.random.Generator, center: np.ndarray, axes: np.ndarray, n: int) -> np.ndarray:
    """``n`` points inside a lumpy ellipsoid: radius modulated by random low-order lobes."""
    lobes = rng.normal(0, 0.18, size=(3, 2))
    pts = np.empty((0, 3))
    while len(pts) < n:
        u = rng.uniform(-1, 1, size=(2 * n, 3))
        r = np.linalg.norm(u, axis=1)
        theta = np.arctan2(u[:, 1], u[:, 0])
        phi = np.arccos(np.clip(u[:, 2] / np.maximum(r, 1e-9), -1, 1))
        limit = 1.0 + sum(
            lobes[k, 0] * np.cos((k + 1) * theta) * np.sin(phi) + lobes[k, 1] * np.cos((k + 1) * phi) for k in range(3)
        )
        pts = np.concatenate([pts, u[r < limit]])
    return center + pts[:n] * axes


def _tree(b: MeshBuilder, rng: np.random.Generator, x: float, y: float, z0: float, leaves: list) -> None:
    top = z0 + rng.uniform(2.7, 3.3)
    canopy_base = z0 + rng.uniform(0.6, 0.9)
    radius = rng.uniform(0.05, 0.08)
    lean = rng.normal(0, 0.05, size=2)
    b.cylinders([[x, y, z0]], [[x + lean[0], y + lean[1], canopy_base]], radius, "bark", sides=7)
    b.cylinders([[x + lean[0], y + lean[1], canopy_base]], [[x + 2 * lean[0], y + 2 * lean[1], top]], radius * 0.6, "bark", sides=6)
    nb = int(rng.integers(4, 8))
    h = rng.uniform(canopy_base + 0.1, top - 0.4, nb)
    az = rng.uniform(0, 2 * np.pi, nb)
    length = rng.uniform(0.35, 0.7, nb)
    p0 = np.stack([np.full(nb, x + 1.5 * lean[0]), np.full(nb, y + 1.5 * lean[1]), h], 1)
    p1 = p0 + np.stack([np.cos(az) * length, np.sin(az) * length * 0.8, rng.uniform(0.05, 0.3, nb)], 1)
    b.cylinders(p0, p1, rng.uniform(0.012, 0.025, nb), "bark", sides=5)
    axes = np.array([rng.uniform(0.5, 0.8), rng.uniform(0.45, 0.7), (top - canopy_base) / 2 + 0.1])
    center = np.array([x + rng.normal(0, 0.1), y + rng.normal(0, 0.08), (top + canopy_base) / 2 + 0.1])
    volume = 4.0 / 3.0 * np.pi * np.prod(axes)
    leaves.append(_canopy_points(rng, center, axes, int(LEAF_DENSITY * volume)))


def build(params: WorldParams) -> World:
    rng = np.random.default_rng(params.seed)
    terrain = Terrain(rng, relief=0.25, bumps=0.03)
    b = MeshBuilder()
    bounds = site_bounds(params, HEADLAND_DEPTH)
    terrain.add_mesh(b, rng, bounds, resolution=0.3, roughness=0.025, material="grass")
    length = params.row_length
    leaf_centers: list[np.ndarray] = []
    for y_row in plant_rows_y(params):
        n = max(1, int(round((length - 0.6) / params.plant_spacing)) + 1)
        xs = np.linspace(0.3, length - 0.3, n) + rng.normal(0, 0.05 * params.plant_spacing, n)
        # A few missing trees (replants) break the regularity a little, as in real rows.
        keep = rng.uniform(size=n) > 0.04
        for x in xs[keep]:
            y = y_row + rng.normal(0, 0.04)
            _tree(b, rng, float(x), float(y), float(terrain.height(x, y)), leaf_centers)
        posts = np.arange(-0.5, length + 0.5 + 1e-6, POST_SPACING)
        post_z = terrain.height(posts, np.full_like(posts, y_row))
        b.boxes(np.stack([posts, np.full_like(posts, y_row), post_z + 1.5], 1), [0.1, 0.1, 3.0], 0.0, "wood")
        for h in WIRE_HEIGHTS:
            wx = np.linspace(-0.5, length + 0.5, int(length / 2.5) + 2)
            sag = 0.04 * np.sin(np.pi * ((wx + 0.5) % POST_SPACING) / POST_SPACING)
            pts = np.stack([wx, np.full_like(wx, y_row), terrain.height(wx, np.full_like(wx, y_row)) + h - sag], 1)
            b.polyline_tubes(pts, 0.005, "wire", sides=3)
    leaves = np.concatenate(leaf_centers)
    b.triangles(seasonal_leaves(random_leaves(rng, leaves, LEAF_SIZE), params.foliage, params.seed), "leaf")
    ys = plant_rows_y(params)
    headlands.populate(b, terrain, rng, "west", -HEADLAND_DEPTH + 1.0, float(ys[0]), float(ys[-1]))
    headlands.populate(b, terrain, rng, "east", length + HEADLAND_DEPTH - 1.0, float(ys[0]), float(ys[-1]))
    return World.assemble(params, b.build(), terrain, HEADLAND_DEPTH, (51.2873, 0.4486, 35.0))  # East Malling, Kent
