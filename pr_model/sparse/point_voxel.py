"""Point <-> voxel transfers for point-voxel networks (SPVCNN's point branch).

Positions are in voxels of the finest grid: a point at ``pos`` lies in finest voxel
``floor(pos)`` (voxel i spans [i, i+1), as :func:`~pr_model.sparse.sparse_quantize` assigns
it), and in voxel ``floor(pos / s) * s`` of a tensor at stride ``s``. A voxel's feature is taken
to sit at its cell centre, ``(v + s/2)`` — the reference (torchsparse) puts it at the cell's min
corner ``v``, which shifts coarse interpolation by half a coarse cell towards -x, -y, -z.

- :func:`voxelize`: scatter-mean of point features into the voxels of a SparseTensor.
- :func:`devoxelize`: voxel features at the points, from the point's own voxel (``"nearest"``)
  or trilinearly from the 8 voxels whose centres surround it (``"trilinear"``; absent voxels
  get weight 0 and the rest are renormalised).

Index maps are cached in the SparseTensor's cache per (stride, mode, point set), so the three
fusions of SPVCNN look each stride up once. Where a map is the identity (one point per voxel
at its centre, SPVCNN's ``pres = vres``) the transfer returns the features unchanged.
"""

from __future__ import annotations

import torch
from torch import Tensor

from pr_model.sparse.tensor import SparseTensor


class PointTensor:
    """Features on points: ``feats`` (N, C), ``pos`` (N, 3) float positions in finest-voxel
    units, ``batch`` (N,) int64 cloud index.

    ``source = (cache, stride)`` records that point i is the centre of voxel i of the tensor at
    ``stride`` in ``cache`` (set by :func:`voxel_centres`), so transfers to and from that tensor
    are known to be the identity without a look-up.
    """

    __slots__ = ("feats", "pos", "batch", "source")

    def __init__(self, feats: Tensor, pos: Tensor, batch: Tensor, source: tuple | None = None) -> None:
        if pos.ndim != 2 or pos.shape[1] != 3 or feats.shape[0] != pos.shape[0] or batch.shape != pos.shape[:1]:
            raise ValueError(f"need feats (N, C), pos (N, 3), batch (N,); got {feats.shape}, {pos.shape}, {batch.shape}")
        self.feats, self.pos, self.batch, self.source = feats, pos, batch.long(), source

    def replace(self, feats: Tensor) -> PointTensor:
        return PointTensor(feats, self.pos, self.batch, self.source)

    def __len__(self) -> int:
        return int(self.pos.shape[0])


def voxel_centres(x: SparseTensor) -> PointTensor:
    """One point per voxel of ``x`` at its cell centre, carrying its features (SPVCNN with
    point resolution = voxel resolution)."""
    pos = x.coords[:, 1:].to(x.feats.dtype if x.feats.is_floating_point() else torch.float32) + 0.5 * x.stride
    return PointTensor(x.feats, pos, x.batch, source=(x.cache, x.stride))


class _PointMap:
    """Cached point -> voxel rows (N, P) and weights; ``identity`` when point i is voxel i alone."""

    __slots__ = ("pos", "point_idx", "voxel_idx", "weight", "counts", "identity")

    def __init__(self, pos, point_idx, voxel_idx, weight, counts, identity):
        self.pos, self.point_idx, self.voxel_idx, self.weight = pos, point_idx, voxel_idx, weight
        self.counts, self.identity = counts, identity


def _own_voxels(x: SparseTensor, points: PointTensor) -> Tensor:
    s = x.stride
    table = x.cache.table(s)
    cells = torch.div(torch.floor(points.pos), s, rounding_mode="floor").long()
    return table.find_valid(*table.cell_keys(points.batch, cells))


def _from_voxels_of(x: SparseTensor, points: PointTensor) -> bool:
    return points.source is not None and points.source[0] is x.cache and points.source[1] == x.stride


def _is_identity(idx: Tensor, n_voxels: int) -> bool:
    return idx.numel() == n_voxels and bool((idx == torch.arange(n_voxels, device=idx.device)).all())


def _voxelize_map(x: SparseTensor, points: PointTensor) -> _PointMap:
    key = ("voxelize", x.stride, id(points.pos))
    m = x.cache.extra.get(key)
    if m is None or m.pos is not points.pos:
        idx = _own_voxels(x, points)
        rows = torch.arange(len(points), device=idx.device)
        hit = idx >= 0
        point_idx, voxel_idx = rows[hit], idx[hit]
        counts = torch.bincount(voxel_idx, minlength=len(x)).clamp_(min=1)
        m = _PointMap(points.pos, point_idx, voxel_idx, None, counts, _is_identity(idx, len(x)))
        x.cache.extra[key] = m
    return m


def voxelize(points: PointTensor, x: SparseTensor) -> SparseTensor:
    """Scatter-mean of ``points.feats`` into the voxels of ``x`` (at ``x.stride``).

    Returns a SparseTensor on ``x``'s voxels; a voxel with no point gets zeros, a point whose
    voxel is not in ``x`` is dropped.
    """
    if _from_voxels_of(x, points):
        return x.replace(points.feats)
    m = _voxelize_map(x, points)
    if m.identity:
        return x.replace(points.feats)
    f = points.feats
    out = f.new_zeros((len(x), f.shape[1])).index_add_(0, m.voxel_idx, f.index_select(0, m.point_idx))
    return x.replace(out / m.counts.unsqueeze(1).to(out.dtype))


def _devoxelize_map(x: SparseTensor, points: PointTensor, mode: str) -> _PointMap:
    key = ("devoxelize", x.stride, mode, id(points.pos))
    m = x.cache.extra.get(key)
    if m is not None and m.pos is points.pos:
        return m
    n = len(points)
    rows = torch.arange(n, device=points.pos.device)
    if mode == "nearest":
        idx = _own_voxels(x, points)
        hit = idx >= 0
        m = _PointMap(points.pos, rows[hit], idx[hit], None, None, _is_identity(idx, len(x)))
    elif mode == "trilinear":
        s = x.stride
        table = x.cache.table(s)
        u = points.pos / s - 0.5  # in coarse cells, relative to voxel centres
        lo = torch.floor(u)
        frac = u - lo
        key, ok = table.cell_keys(points.batch, lo.long(), reach=1)
        bits = torch.tensor([[(c >> (2 - a)) & 1 for a in range(3)] for c in range(8)], device=lo.device)  # (8, 3)
        idx = table.find_valid(key[:, None] + table.delta(bits)[None, :], ok[:, None].expand(n, 8))  # (N, 8)
        wx, wy, wz = (torch.stack([1 - frac[:, a], frac[:, a]], dim=1) for a in range(3))  # (N, 2) each
        w = (wx[:, :, None, None] * wy[:, None, :, None] * wz[:, None, None, :]).reshape(n, 8)
        w = w.masked_fill_(idx < 0, 0)
        w = w / w.sum(dim=1, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny)
        keep = w > 0
        point_idx = rows[:, None].expand(n, 8)[keep]
        voxel_idx, weight = idx[keep], w[keep]
        identity = _is_identity(point_idx, n) and _is_identity(voxel_idx, len(x)) and bool((weight == 1).all())
        m = _PointMap(points.pos, point_idx, voxel_idx, weight, None, identity)
    else:
        raise ValueError(f"mode must be 'nearest' or 'trilinear', got {mode!r}")
    x.cache.extra[key] = m
    return m


def devoxelize(x: SparseTensor, points: PointTensor, mode: str = "trilinear") -> Tensor:
    """(N, C) features of ``x`` at ``points`` (see the module doc); zeros for a point with no
    voxel of ``x`` around it."""
    if _from_voxels_of(x, points):
        return x.feats
    m = _devoxelize_map(x, points, mode)
    if m.identity:
        return x.feats
    g = x.feats.index_select(0, m.voxel_idx)
    if m.weight is not None:
        g = g * m.weight.unsqueeze(1).to(g.dtype)
    return g.new_zeros((len(points), x.feats.shape[1])).index_add_(0, m.point_idx, g)
