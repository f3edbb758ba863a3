"""Rolling ground: a smooth random height field that the robot drives on (pitch and roll come
from it) plus small-scale roughness (grass, ruts) that only the LiDAR sees."""

from __future__ import annotations

import numpy as np

from slam_pr.sim.mesh import MeshBuilder


class Terrain:
    """Height z = h(x, y) in metres as a sum of random plane waves.

    Args:
        rng: random generator (the world's seed).
        relief: amplitude of the long waves (15-60 m wavelength), metres.
        bumps: amplitude of the short waves (2-6 m wavelength), metres.
        flat: a greenhouse floor is flat: all amplitudes zero.
    """

    def __init__(self, rng: np.random.Generator, relief: float = 0.25, bumps: float = 0.03, flat: bool = False):
        waves = []
        for amplitude, (lo, hi), n in ((relief, (15.0, 60.0), 4), (bumps, (2.0, 6.0), 6)):
            wavelength = rng.uniform(lo, hi, n)
            direction = rng.uniform(0, 2 * np.pi, n)
            k = (2 * np.pi / wavelength)[:, None] * np.stack([np.cos(direction), np.sin(direction)], 1)
            a = np.zeros(n) if flat else amplitude * rng.uniform(0.5, 1.0, n) / np.sqrt(n)
            waves.append((k, a, rng.uniform(0, 2 * np.pi, n)))
        self._k = np.concatenate([w[0] for w in waves])
        self._a = np.concatenate([w[1] for w in waves])
        self._phase = np.concatenate([w[2] for w in waves])

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        arg = x[..., None] * self._k[:, 0] + y[..., None] * self._k[:, 1] + self._phase
        return np.sum(self._a * np.sin(arg), axis=-1)

    def add_mesh(
        self,
        builder: MeshBuilder,
        rng: np.random.Generator,
        bounds: tuple[float, float, float, float],
        resolution: float = 0.3,
        roughness: float = 0.02,
        material: str = "ground",
    ) -> None:
        """Add the ground over ``bounds`` = (xmin, xmax, ymin, ymax) with per-vertex roughness."""
        xmin, xmax, ymin, ymax = bounds
        xs = np.arange(xmin, xmax + resolution, resolution)
        ys = np.arange(ymin, ymax + resolution, resolution)
        gx, gy = np.meshgrid(xs, ys)
        z = self.height(gx, gy) + rng.normal(0, roughness, gx.shape)
        builder.heightfield(xs, ys, z, material)
