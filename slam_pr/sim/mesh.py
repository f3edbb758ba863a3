"""Triangle meshes with a material per face, built from simple primitives, and ray casting.

All coordinates are in the world frame (x east, y north, z up), metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Material name -> (id, diffuse reflectivity in [0, 1]). Reflectivity drives simulated intensity
# and, through the return energy, dropouts at long range.
MATERIALS: dict[str, tuple[int, float]] = {
    "ground": (0, 0.18),
    "grass": (1, 0.30),
    "bark": (2, 0.22),
    "leaf": (3, 0.45),
    "wood": (4, 0.35),
    "metal": (5, 0.70),
    "wire": (6, 0.60),
    "plastic": (7, 0.55),
    "concrete": (8, 0.40),
    "painted": (9, 0.80),
    "fruit": (10, 0.50),
}
REFLECTIVITY = np.array([r for _, r in sorted(MATERIALS.values())], dtype=np.float32)


def material_id(name: str) -> int:
    return MATERIALS[name][0]


@dataclass
class Mesh:
    vertices: np.ndarray  # (V, 3) float32
    faces: np.ndarray  # (F, 3) uint32
    materials: np.ndarray  # (F,) uint8, ids of MATERIALS

    @property
    def num_triangles(self) -> int:
        return len(self.faces)


_BOX_CORNERS = np.array(
    [[x, y, z] for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], dtype=np.float64
)
_BOX_FACES = np.array(
    [
        [0, 2, 1], [1, 2, 3],  # bottom
        [4, 5, 6], [5, 7, 6],  # top
        [0, 1, 4], [1, 5, 4],  # -y
        [2, 6, 3], [3, 6, 7],  # +y
        [0, 4, 2], [2, 4, 6],  # -x
        [1, 3, 5], [3, 7, 5],  # +x
    ],
    dtype=np.int64,
)


class MeshBuilder:
    """Accumulates primitives; ``build()`` concatenates them into one ``Mesh``."""

    def __init__(self) -> None:
        self._vertices: list[np.ndarray] = []
        self._faces: list[np.ndarray] = []
        self._materials: list[np.ndarray] = []
        self._count = 0

    def add(self, vertices: np.ndarray, faces: np.ndarray, material: str) -> None:
        vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        self._vertices.append(vertices)
        self._faces.append(faces + self._count)
        self._materials.append(np.full(len(faces), material_id(material), dtype=np.uint8))
        self._count += len(vertices)

    def triangles(self, corners: np.ndarray, material: str) -> None:
        """Free triangles, (T, 3, 3) corner coordinates (leaves, plastic patches)."""
        corners = np.asarray(corners, dtype=np.float64).reshape(-1, 3, 3)
        self.add(corners.reshape(-1, 3), np.arange(3 * len(corners)).reshape(-1, 3), material)

    def boxes(self, centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray | float, material: str) -> None:
        """Axis-aligned-then-yawed boxes: (B, 3) centres, (B, 3) or (3,) sizes, (B,) yaws."""
        centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
        sizes = np.broadcast_to(np.asarray(sizes, dtype=np.float64), centers.shape)
        yaws = np.broadcast_to(np.asarray(yaws, dtype=np.float64), (len(centers),))
        c, s = np.cos(yaws), np.sin(yaws)
        local = _BOX_CORNERS[None] * sizes[:, None, :]  # (B, 8, 3)
        x = c[:, None] * local[..., 0] - s[:, None] * local[..., 1]
        y = s[:, None] * local[..., 0] + c[:, None] * local[..., 1]
        verts = np.stack([x, y, local[..., 2]], axis=-1) + centers[:, None, :]
        faces = _BOX_FACES[None] + 8 * np.arange(len(centers))[:, None, None]
        self.add(verts.reshape(-1, 3), faces.reshape(-1, 3), material)

    def box(self, center, size, yaw: float = 0.0, material: str = "wood") -> None:
        self.boxes(np.asarray(center)[None], np.asarray(size)[None], np.array([yaw]), material)

    def cylinders(self, p0: np.ndarray, p1: np.ndarray, radius: np.ndarray | float, material: str, sides: int = 8) -> None:
        """Open tubes from (C, 3) points p0 to p1 with (C,) radii (trunks, posts, pipes, hoops)."""
        p0 = np.asarray(p0, dtype=np.float64).reshape(-1, 3)
        p1 = np.asarray(p1, dtype=np.float64).reshape(-1, 3)
        radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(p0),))
        axis = p1 - p0
        length = np.linalg.norm(axis, axis=1, keepdims=True)
        axis = axis / np.maximum(length, 1e-9)
        helper = np.where(np.abs(axis[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
        u = np.cross(axis, helper)
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        v = np.cross(axis, u)
        ang = np.linspace(0, 2 * np.pi, sides, endpoint=False)
        ring = np.cos(ang)[None, :, None] * u[:, None, :] + np.sin(ang)[None, :, None] * v[:, None, :]
        ring = ring * radius[:, None, None]
        verts = np.concatenate([p0[:, None, :] + ring, p1[:, None, :] + ring], axis=1)  # (C, 2S, 3)
        i = np.arange(sides)
        j = (i + 1) % sides
        quad = np.concatenate([np.stack([i, j, i + sides], 1), np.stack([j, j + sides, i + sides], 1)])
        faces = quad[None] + 2 * sides * np.arange(len(p0))[:, None, None]
        self.add(verts.reshape(-1, 3), faces.reshape(-1, 3), material)

    def polyline_tubes(self, points: np.ndarray, radius: float, material: str, sides: int = 6) -> None:
        """A bent tube along (K, 3) points (hoops, branches, rails)."""
        points = np.asarray(points, dtype=np.float64)
        self.cylinders(points[:-1], points[1:], radius, material, sides)

    def heightfield(self, xs: np.ndarray, ys: np.ndarray, z: np.ndarray, material: str) -> None:
        """A surface z[i, j] over the grid (xs[j], ys[i])."""
        gx, gy = np.meshgrid(xs, ys)
        verts = np.stack([gx, gy, z], axis=-1).reshape(-1, 3)
        ny, nx = z.shape
        idx = np.arange(nx * ny).reshape(ny, nx)
        a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
        c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
        faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
        self.add(verts, faces, material)

    def build(self) -> Mesh:
        if not self._faces:
            raise ValueError("empty mesh")
        return Mesh(
            vertices=np.concatenate(self._vertices).astype(np.float32),
            faces=np.concatenate(self._faces).astype(np.uint32),
            materials=np.concatenate(self._materials),
        )


def random_leaves(rng: np.random.Generator, centers: np.ndarray, size: float) -> np.ndarray:
    """Randomly oriented roughly equilateral triangles of side ~``size`` around (T, 3) centres."""
    n = len(centers)
    normal = rng.normal(size=(n, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    helper = np.where(np.abs(normal[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(normal, u)
    scale = size * rng.uniform(0.6, 1.4, size=(n, 1)) / np.sqrt(3.0)
    phase = rng.uniform(0, 2 * np.pi, size=(n, 1))
    angles = phase + np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])[None]
    corners = centers[:, None, :] + scale[:, :, None] * (
        np.cos(angles)[..., None] * u[:, None, :] + np.sin(angles)[..., None] * v[:, None, :]
    )
    return corners


def seasonal_leaves(corners: np.ndarray, foliage: float, seed: int) -> np.ndarray:
    """The leaves of ``corners`` (T, 3, 3) present at ``foliage`` (the fraction kept, 1 = all).

    Drawn from a generator of their own (``seed`` and a fixed tag), so the world's generator, and
    with it every other part of the world, is the same whatever the season; a leaf present at a
    lower foliage is present at every higher one.
    """
    if foliage >= 1.0:
        return corners
    keep = np.random.default_rng([seed, 0x1EAF]).uniform(size=len(corners)) < foliage
    return corners[keep]


class RayCaster:
    """Open3D (Embree) ray casting against a ``Mesh``; returns range, face material and normal."""

    def __init__(self, mesh: Mesh) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.mesh = mesh
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.faces))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(R, 3) origins and unit directions -> range (inf on miss), material id, |cos incidence|."""
        rays = np.empty((len(origins), 6), dtype=np.float32)
        rays[:, :3], rays[:, 3:] = origins, directions
        hit = self._scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays))
        rng = hit["t_hit"].numpy().astype(np.float64)
        ok = np.isfinite(rng)
        material = np.zeros(len(rng), dtype=np.uint8)
        material[ok] = self.mesh.materials[hit["primitive_ids"].numpy()[ok]]
        cos_inc = np.abs(np.einsum("ij,ij->i", hit["primitive_normals"].numpy(), rays[:, 3:]))
        return rng, material, cos_inc
