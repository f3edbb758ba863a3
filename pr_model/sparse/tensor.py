"""The sparse voxel tensor, voxelisation of a point cloud, and batching without padding."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from pr_model.sparse.kernel_map import CoordinateCache


class SparseTensor:
    """Features on the occupied voxels of a batch of clouds.

    ``coords``: (N, 4) int64 ``[batch, x, y, z]``, unique rows, in voxels of the finest grid; at
    tensor stride ``s`` every x, y, z is a multiple of ``s``. ``feats``: (N, C), row i belongs to
    ``coords[i]``. ``cache`` holds the coordinates of every stride reached from the same input
    and the kernel maps built on them; tensors derived from this one share it (see
    :meth:`replace`), so repeated layers reuse their kernel maps.
    """

    __slots__ = ("coords", "feats", "stride", "cache")

    def __init__(self, coords: Tensor, feats: Tensor, stride: int = 1, cache: CoordinateCache | None = None) -> None:
        if coords.ndim != 2 or coords.shape[1] != 4:
            raise ValueError(f"coords must be (N, 4) [batch, x, y, z], got {tuple(coords.shape)}")
        if feats.ndim != 2 or feats.shape[0] != coords.shape[0]:
            raise ValueError(f"feats must be (N, C) with N = {coords.shape[0]}, got {tuple(feats.shape)}")
        if coords.dtype != torch.long:
            coords = coords.long()
        self.coords = coords
        self.feats = feats
        self.stride = int(stride)
        if cache is None:
            cache = CoordinateCache()
        self.cache = cache
        registered = cache.register(self.stride, coords)
        if registered is not coords and registered.shape != coords.shape:
            raise ValueError(f"the cache already holds a different coordinate set at stride {self.stride}")

    @property
    def batch(self) -> Tensor:
        """(N,) cloud index of each row."""
        return self.coords[:, 0]

    @property
    def num_channels(self) -> int:
        return int(self.feats.shape[1])

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    def replace(self, feats: Tensor) -> SparseTensor:
        """Same voxels (and cache), new features."""
        return SparseTensor(self.coords, feats, self.stride, self.cache)

    def to(self, device: torch.device | str, non_blocking: bool = False) -> SparseTensor:
        """A copy on ``device`` with a fresh cache (kernel maps live on one device)."""
        return SparseTensor(
            self.coords.to(device, non_blocking=non_blocking), self.feats.to(device, non_blocking=non_blocking), self.stride
        )

    def __repr__(self) -> str:
        return f"SparseTensor(N={len(self)}, C={self.num_channels}, stride={self.stride}, device={self.feats.device})"


def sparse_cat(tensors: Sequence[SparseTensor]) -> SparseTensor:
    """Concatenate the channels of tensors on the same voxels (a U-Net skip connection)."""
    first = tensors[0]
    for t in tensors[1:]:
        if t.stride != first.stride or len(t) != len(first) or t.cache is not first.cache:
            raise ValueError("sparse_cat needs tensors on the same voxels (same stride and cache)")
    return first.replace(torch.cat([t.feats for t in tensors], dim=1))


def sparse_quantize(points_xyz, voxel_size: float):
    """Voxelise a cloud: ``coords = floor(xyz / voxel_size)``, voxel i spanning [i, i+1) voxels.

    Returns ``(coords (M, 3) int64, inverse (N,) voxel row of each point, unique_index (M,) the
    lowest-index point of each voxel)``, voxels sorted by (x, y, z). Deterministic. NumPy in ->
    NumPy out, tensor in -> tensor out (same device). Coordinates are absolute; subtract the
    per-cloud minimum (as the reference does) before batching so that the coarse grids of a
    strided network are anchored to the cloud rather than to the world origin.
    """
    as_numpy = not isinstance(points_xyz, Tensor)
    xyz = torch.as_tensor(np.asarray(points_xyz) if as_numpy else points_xyz)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise ValueError(f"points must be (N, 3+), got {tuple(xyz.shape)}")
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    # float64 so a coordinate just below a voxel boundary is not rounded across it
    coords = torch.floor(xyz[:, :3].double() / voxel_size).long()
    n = coords.shape[0]
    if n == 0:
        empty = torch.zeros(0, dtype=torch.long, device=coords.device)
        out = (coords, empty, empty.clone())
        return tuple(t.numpy() for t in out) if as_numpy else out
    lo = coords.min(dim=0).values
    size = coords.max(dim=0).values - lo + 1
    rel = coords - lo
    key = (rel[:, 0] * size[1] + rel[:, 1]) * size[2] + rel[:, 2]
    _, inverse = torch.unique(key, sorted=True, return_inverse=True)
    m = int(inverse.max()) + 1
    first = torch.full((m,), n, dtype=torch.long, device=coords.device)
    first.scatter_reduce_(0, inverse, torch.arange(n, device=coords.device), reduce="amin")
    out = (coords[first], inverse, first)
    return tuple(t.numpy() for t in out) if as_numpy else out


def batch_sparse(items: Sequence[tuple], stride: int = 1) -> SparseTensor:
    """Batch clouds ``[(coords (Mi, 3) int, feats (Mi, C)), ...]`` into one SparseTensor.

    Rows are concatenated in order with the cloud index as the batch column; nothing is padded.
    Each cloud's voxel coordinates must be unique.
    """
    if len(items) == 0:
        raise ValueError("batch_sparse needs at least one cloud")
    coords, feats = [], []
    for b, (c, f) in enumerate(items):
        c = torch.as_tensor(c).long()
        f = torch.as_tensor(f)
        if c.ndim != 2 or c.shape[1] != 3 or f.ndim != 2 or f.shape[0] != c.shape[0]:
            raise ValueError(f"cloud {b}: need coords (M, 3) and feats (M, C), got {tuple(c.shape)}, {tuple(f.shape)}")
        coords.append(torch.cat([torch.full((c.shape[0], 1), b, dtype=torch.long, device=c.device), c], dim=1))
        feats.append(f)
    feats = torch.cat(feats)
    return SparseTensor(torch.cat(coords), feats if feats.is_floating_point() else feats.float(), stride)
