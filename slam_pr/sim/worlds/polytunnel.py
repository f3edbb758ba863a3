"""Table-top strawberries under multi-span polytunnels: tables on legs with plants on top and
hanging below, steel hoops every 2 m, purlins, and a patchy plastic cover that returns only some
beams (polythene is partly transparent to a 905 nm LiDAR)."""

from __future__ import annotations

import numpy as np

from slam_pr.sim.config import WorldParams
from slam_pr.sim.mesh import MeshBuilder, random_leaves, seasonal_leaves
from slam_pr.sim.terrain import Terrain
from slam_pr.sim.worlds import headlands
from slam_pr.sim.worlds.base import World, plant_rows_y, site_bounds

HEADLAND_DEPTH = 7.0
ROWS_PER_SPAN = 3  # table rows per tunnel span; tunnel legs stand in line with the tables
HOOP_SPACING = 2.0
LEG_HEIGHT = 1.9
COVER_KEEP = 0.25  # fraction of cover patches that return a beam


def _hoop_profile(y0: float, y1: float, n: int = 24) -> np.ndarray:
    """(K, 2) y, z of a tunnel hoop: vertical legs, then a round arch."""
    mid, half = 0.5 * (y0 + y1), 0.5 * (y1 - y0)
    a = np.linspace(np.pi, 0, n)
    arch = np.stack([mid + half * np.cos(a), LEG_HEIGHT + 0.6 * half * np.sin(a)], 1)
    return np.concatenate([[[y0, 0.0]], arch, [[y1, 0.0]]])


def build(params: WorldParams) -> World:
    rng = np.random.default_rng(params.seed)
    terrain = Terrain(rng, relief=0.12, bumps=0.02)
    b = MeshBuilder()
    terrain.add_mesh(b, rng, site_bounds(params, HEADLAND_DEPTH), resolution=0.3, roughness=0.015, material="grass")
    length = params.row_length
    ys = plant_rows_y(params)
    leaves = []
    for y in ys:
        legs = np.arange(0.2, length, 2.5)
        zl = terrain.height(legs, np.full_like(legs, y))
        for side in (-0.15, 0.15):
            b.cylinders(np.stack([legs, np.full_like(legs, y + side), zl], 1),
                        np.stack([legs, np.full_like(legs, y + side), zl + 1.0], 1), 0.02, "metal", sides=5)
        zc = float(terrain.height(length / 2, y))
        b.box([length / 2, y, zc + 1.0], [length, 0.35, 0.15], 0.0, "plastic")  # growing gutter
        px = np.arange(0.15, length, params.plant_spacing) + rng.normal(0, 0.03)
        pz = terrain.height(px, np.full_like(px, y)) + 1.0
        for x, z in zip(px, pz):
            n = int(rng.integers(18, 30))
            top = rng.normal(0, 1, (n, 3)) * [0.1, 0.11, 0.07] + [x, y, z + 0.18]
            hang = rng.uniform(-1, 1, (int(rng.integers(4, 9)), 3)) * [0.12, 0.02, 0.15]
            hang += [x, y + rng.choice([-0.2, 0.2]), z - 0.15]
            leaves.append(np.concatenate([top, hang]))
    b.triangles(seasonal_leaves(random_leaves(rng, np.concatenate(leaves), 0.08), params.foliage, params.seed), "leaf")
    # Tunnel spans between leg lines; hoops every HOOP_SPACING along the rows.
    legs_y = ys[::ROWS_PER_SPAN]
    if legs_y[-1] < ys[-1]:
        legs_y = np.append(legs_y, ys[-1])
    hoop_x = np.arange(-1.0, length + 1.0 + 1e-6, HOOP_SPACING)
    for y0, y1 in zip(legs_y[:-1], legs_y[1:]):
        prof = _hoop_profile(float(y0), float(y1))
        for x in hoop_x:
            zg = terrain.height(np.full(len(prof), x), prof[:, 0])
            b.polyline_tubes(np.stack([np.full(len(prof), x), prof[:, 0], prof[:, 1] + zg.min()], 1), 0.025, "metal")
        for k in (len(prof) // 2, 3, len(prof) - 4):  # ridge and shoulder purlins
            zk = prof[k, 1] + float(terrain.height(length / 2, prof[k, 0]))
            b.cylinders([[-1.0, prof[k, 0], zk]], [[length + 1.0, prof[k, 0], zk]], 0.02, "metal", sides=5)
        # Cover: patches over the arch; most are left out so that beams pass through.
        cx = np.arange(-1.0, length + 1.0, 0.6)
        arch = prof[1:-1]
        for i in range(len(arch) - 1):
            keep = rng.uniform(size=len(cx)) < COVER_KEEP
            for x in cx[keep]:
                z0 = float(terrain.height(x, arch[i, 0]))
                p = np.array([[x, arch[i, 0], arch[i, 1] + z0 + 0.03], [x + 0.6, arch[i, 0], arch[i, 1] + z0 + 0.03],
                              [x + 0.6, arch[i + 1, 0], arch[i + 1, 1] + z0 + 0.03], [x, arch[i + 1, 0], arch[i + 1, 1] + z0 + 0.03]])
                b.triangles(np.stack([p[[0, 1, 2]], p[[0, 2, 3]]]), "plastic")
    headlands.populate(b, terrain, rng, "west", -HEADLAND_DEPTH + 1.0, float(ys[0]), float(ys[-1]))
    headlands.populate(b, terrain, rng, "east", length + HEADLAND_DEPTH - 1.0, float(ys[0]), float(ys[-1]))
    return World.assemble(params, b.build(), terrain, HEADLAND_DEPTH, (59.6660, 10.7680, 95.0))  # As, Norway
