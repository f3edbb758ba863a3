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

Each transfer is a sparse (CSR) matrix, built once and cached in the SparseTensor's cache per
(stride, mode, point set), so the three fusions of SPVCNN look each stride up once. Where it is
the identity (one point per voxel at its centre, SPVCNN's ``pres = vres``) the features are
returned unchanged. Gradients flow to the features (not to the positions).
"""

from __future__ import annotations

import warnings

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
    dtype = torch.float64 if x.feats.dtype == torch.float64 else torch.float32  # never bf16/fp16 positions
    pos = x.coords[:, 1:].to(dtype) + 0.5 * x.stride
    return PointTensor(x.feats, pos, x.batch, source=(x.cache, x.stride))


class _Transfer:
    """A cached linear map between points and voxels: ``out = matrix @ feats`` with a sparse
    CSR ``matrix`` (rows = outputs), or the identity. One sparse matmul reads each source row
    from cache and writes each output once, where gather -> weight -> index_add would stream a
    (pairs x channels) intermediate (8 x slower for trilinear at stride 16)."""

    __slots__ = ("pos", "matrix", "identity")

    def __init__(self, pos: Tensor, matrix: Tensor | None) -> None:
        self.pos, self.matrix, self.identity = pos, matrix, matrix is None

    def __call__(self, feats: Tensor) -> Tensor:
        if self.identity:
            return feats
        a = self.matrix
        if a.dtype != feats.dtype:
            a = a.to(feats.dtype)
        # sparse matmul kernels lack reduced precision on CPU: keep it out of autocast
        with torch.autocast(feats.device.type, enabled=False):
            return a @ feats


def _csr(rows: Tensor, cols: Tensor, values: Tensor, shape: tuple[int, int]) -> Tensor | None:
    """CSR matrix of entries sorted by row; None when it is the identity."""
    n_rows, n_cols = shape
    if n_rows == n_cols and rows.numel() == n_rows:
        ar = torch.arange(n_rows, device=rows.device)
        if bool(((rows == ar) & (cols == ar) & (values == 1)).all()):
            return None
    crow = torch.zeros(n_rows + 1, dtype=torch.long, device=rows.device)
    crow[1:] = torch.bincount(rows, minlength=n_rows).cumsum(0)
    with warnings.catch_warnings():  # "sparse CSR support is in beta": matmul with it is stable
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, cols, values, shape, check_invariants=False)


def _own_voxels(x: SparseTensor, points: PointTensor) -> Tensor:
    s = x.stride
    table = x.cache.table(s)
    cells = torch.div(torch.floor(points.pos), s, rounding_mode="floor").long()
    return table.find_valid(*table.cell_keys(points.batch, cells))


def _from_voxels_of(x: SparseTensor, points: PointTensor) -> bool:
    return points.source is not None and points.source[0] is x.cache and points.source[1] == x.stride


def _cached(x: SparseTensor, points: PointTensor, key: tuple, build) -> _Transfer:
    key = key + (id(points.pos),)
    m = x.cache.extra.get(key)
    if m is None or m.pos is not points.pos:  # the entry holds pos, so its id cannot be reused
        m = _Transfer(points.pos, build())
        x.cache.extra[key] = m
    return m


def _voxelize_matrix(x: SparseTensor, points: PointTensor) -> Tensor | None:
    idx = _own_voxels(x, points)
    hit = idx >= 0
    voxel = idx[hit]
    order = torch.argsort(voxel, stable=True)
    voxel, point = voxel[order], hit.nonzero().squeeze(1)[order]
    counts = torch.bincount(voxel, minlength=len(x))
    values = 1.0 / counts[voxel].to(points.pos.dtype)
    return _csr(voxel, point, values, (len(x), len(points)))


def voxelize(points: PointTensor, x: SparseTensor) -> SparseTensor:
    """Scatter-mean of ``points.feats`` into the voxels of ``x`` (at ``x.stride``).

    Returns a SparseTensor on ``x``'s voxels; a voxel with no point gets zeros, a point whose
    voxel is not in ``x`` is dropped.
    """
    if _from_voxels_of(x, points):
        return x.replace(points.feats)
    m = _cached(x, points, ("voxelize", x.stride), lambda: _voxelize_matrix(x, points))
    return x.replace(m(points.feats))


def _nearest_matrix(x: SparseTensor, points: PointTensor) -> Tensor | None:
    idx = _own_voxels(x, points)
    hit = idx >= 0
    rows = hit.nonzero().squeeze(1)
    return _csr(rows, idx[hit], torch.ones(rows.numel(), dtype=points.pos.dtype, device=rows.device), (len(points), len(x)))


def _trilinear_matrix(x: SparseTensor, points: PointTensor) -> Tensor | None:
    n, s = len(points), x.stride
    table = x.cache.table(s)
    u = points.pos / s - 0.5  # in cells of stride s, relative to voxel centres
    lo = torch.floor(u)
    frac = u - lo
    key, ok = table.cell_keys(points.batch, lo.long(), reach=1)
    bits = torch.tensor([[(c >> (2 - a)) & 1 for a in range(3)] for c in range(8)], device=lo.device)  # (8, 3) x-major
    idx = table.find_valid(key[:, None] + table.delta(bits)[None, :], ok[:, None].expand(n, 8))  # (N, 8)
    wx, wy, wz = (torch.stack([1 - frac[:, a], frac[:, a]], dim=1) for a in range(3))  # (N, 2) each
    w = (wx[:, :, None, None] * wy[:, None, :, None] * wz[:, None, None, :]).reshape(n, 8)
    w = w.masked_fill_(idx < 0, 0)
    w = w / w.sum(dim=1, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny)
    keep = w > 0
    rows = torch.arange(n, device=lo.device)[:, None].expand(n, 8)[keep]  # row-major: sorted by point
    return _csr(rows, idx[keep], w[keep], (n, len(x)))


def devoxelize(x: SparseTensor, points: PointTensor, mode: str = "trilinear") -> Tensor:
    """(N, C) features of ``x`` at ``points`` (see the module doc); zeros for a point with no
    voxel of ``x`` around it."""
    if _from_voxels_of(x, points):
        return x.feats
    if mode == "nearest":
        m = _cached(x, points, ("nearest", x.stride), lambda: _nearest_matrix(x, points))
    elif mode == "trilinear":
        m = _cached(x, points, ("trilinear", x.stride), lambda: _trilinear_matrix(x, points))
    else:
        raise ValueError(f"mode must be 'nearest' or 'trilinear', got {mode!r}")
    return m(x.feats)
