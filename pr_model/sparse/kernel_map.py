"""Coordinate hashing and kernel maps for sparse 3-D convolution, in plain PyTorch.

A coordinate set is hashed by linearising each ``[batch, x, y, z]`` row to one int64 key inside
the set's (padded) bounding box; a neighbour is found with ``torch.searchsorted`` in the sorted
keys, or by indexing a dense grid of the box where that is small (the coarse strides).
A *kernel map* lists, for every kernel offset, the (input row, output row) pairs it connects, so a
convolution is gather -> matmul -> ``index_add_`` per offset. Maps are built once per coordinate
set and kept in a :class:`CoordinateCache` that every tensor derived from the same input batch
shares, so the two residual blocks of a stage (and the transposed conv that undoes a strided one)
reuse them.

Conventions (see :mod:`pr_model.sparse` for the full statement):

- A tensor at stride ``s`` has coordinates that are multiples of ``s`` in the finest voxel grid.
- Kernel offsets of a size-``k`` kernel are ``d in [-(k-1)//2, k-1-(k-1)//2]`` per axis (k = 3:
  -1, 0, 1; k = 2: 0, 1), ordered x-major (x slowest, z fastest), i.e. the order of a dense
  ``weight[..., kx, ky, kz]`` flattened. On a tensor at stride ``s`` with dilation ``r`` an offset
  moves by ``d * r * s`` voxels of the finest grid.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor


def kernel_offsets(kernel_size: int, device: torch.device | str | None = None) -> Tensor:
    """(k^3, 3) int64 offsets of a cubic kernel, x-major, centred as described in the module doc."""
    if kernel_size < 1:
        raise ValueError(f"kernel_size must be >= 1, got {kernel_size}")
    lo = -((kernel_size - 1) // 2)
    r = torch.arange(lo, lo + kernel_size, device=device)
    return torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(-1, 3)


class CoordinateTable:
    """Row lookup for an (N, 4) ``[batch, x, y, z]`` coordinate set at tensor stride ``stride``.

    Coordinates are divided by the stride and linearised to int64 keys inside the set's bounding
    box, padded by ``margin`` cells on each side. The padding makes a neighbour query cheap: for
    an offset ``d`` of at most ``margin`` cells per axis, the key of ``c + d`` is ``key(c) +
    delta(d)`` and cannot alias another cell, so no bounds test is needed. Keys are found with
    ``torch.searchsorted`` in the sorted keys, or — when the padded box is small compared with
    the number of queries (coarse strides) — in a dense int32 grid of the box, which is faster.
    """

    #: a dense grid is built only when its cells number at most this many times the queries ...
    DENSE_CELLS_PER_QUERY = 16
    #: ... and at most this many cells (int32: 128 MiB)
    DENSE_MAX_CELLS = 1 << 25

    def __init__(self, coords: Tensor, stride: int = 1, margin: int = 2) -> None:
        if coords.ndim != 2 or coords.shape[1] != 4:
            raise ValueError(f"coords must be (N, 4) [batch, x, y, z], got {tuple(coords.shape)}")
        self.stride, self.margin = int(stride), int(margin)
        self.coords = coords
        self.n = int(coords.shape[0])
        dev = coords.device
        units = coords.clone()
        units[:, 1:] = torch.div(coords[:, 1:], self.stride, rounding_mode="floor")
        if self.n:
            pad = torch.tensor([0, margin, margin, margin], device=dev)
            self.lo = units.min(dim=0).values - pad
            self.size = units.max(dim=0).values + pad - self.lo + 1
        else:
            self.lo = torch.zeros(4, dtype=torch.long, device=dev)
            self.size = torch.ones(4, dtype=torch.long, device=dev)
        sz = self.size.tolist()
        self.volume = sz[0] * sz[1] * sz[2] * sz[3]
        self._mult_list = [sz[1] * sz[2] * sz[3], sz[2] * sz[3], sz[3], 1]
        self.mult = torch.tensor(self._mult_list, device=dev)
        self.keys = ((units - self.lo) * self.mult).sum(dim=1)  # (N,) key of each row
        self.sorted_keys, self.order = torch.sort(self.keys)
        if self.n > 1 and bool((self.sorted_keys[1:] == self.sorted_keys[:-1]).any()):
            raise ValueError("duplicate voxel coordinates: voxelise each cloud first (sparse_quantize)")
        self._grid: Tensor | None = None

    def delta(self, offset_cells: Tensor) -> Tensor:
        """Key increment of (..., 3) offsets given in cells of this table's stride."""
        return (offset_cells * self.mult[1:]).sum(dim=-1)

    def _use_grid(self, n_queries: int) -> bool:
        if self._grid is None:
            if self.volume > self.DENSE_MAX_CELLS or self.volume > self.DENSE_CELLS_PER_QUERY * max(n_queries, 1):
                return False
            grid = torch.full((self.volume,), -1, dtype=torch.int32, device=self.keys.device)
            grid[self.keys] = torch.arange(self.n, dtype=torch.int32, device=grid.device)
            self._grid = grid
        return True

    def find(self, keys: Tensor) -> Tensor:
        """Rows of in-box ``keys`` (any shape), -1 where absent."""
        if self.n == 0:
            return torch.full_like(keys, -1)
        if self._use_grid(keys.numel()):
            return self._grid[keys].long()
        pos = torch.searchsorted(self.sorted_keys, keys).clamp_(max=self.n - 1)
        hit = self.sorted_keys[pos] == keys
        return torch.where(hit, self.order[pos], torch.full_like(pos, -1))

    def neighbours(self, offset_cells: Tensor) -> Tensor:
        """(K, N): row of ``coords[i] + offset_cells[k] * stride`` for each row i, -1 where absent."""
        if bool((offset_cells.abs() > self.margin).any()):  # beyond the padding: bounds-checked path
            q = self.coords.unsqueeze(0).repeat(offset_cells.shape[0], 1, 1)
            q[..., 1:] += offset_cells.unsqueeze(1) * self.stride
            return self.lookup(q)
        return self.find(self.keys.unsqueeze(0) + self.delta(offset_cells).unsqueeze(1))

    def cell_keys(self, batch: Tensor, cells: Tensor, reach: int = 0) -> tuple[Tensor, Tensor]:
        """Keys of cells (..., 3) (in cells of this stride) of clouds ``batch`` (...), and a mask
        of those whose box of ``reach`` further cells on the + side lies inside the padded box
        (so ``key + delta(d)`` is valid for 0 <= d <= reach)."""
        lo, size, mult = self.lo.tolist(), self.size.tolist(), self._mult_list
        rel = batch - lo[0]
        ok = (rel >= 0) & (rel < size[0])
        key = rel * mult[0]
        for a in range(1, 4):
            rel = cells[..., a - 1] - lo[a]
            ok &= (rel >= 0) & (rel < size[a] - reach)
            key += rel * mult[a]
        return key, ok

    def find_valid(self, key: Tensor, ok: Tensor) -> Tensor:
        """:meth:`find` where ``ok``, -1 elsewhere."""
        rows = self.find(torch.where(ok, key, torch.zeros_like(key)))
        return rows.masked_fill_(~ok, -1)

    def lookup(self, query: Tensor) -> Tensor:
        """Row of each (..., 4) query coordinate (finest-grid voxels), -1 where absent."""
        s = self.stride
        cells = torch.div(query[..., 1:], s, rounding_mode="floor")
        key, ok = self.cell_keys(query[..., 0], cells)
        if s != 1:
            ok &= (query[..., 1:] == cells * s).all(dim=-1)
        return self.find_valid(key, ok)


@dataclass
class KernelMap:
    """Pairs (input row, output row) per kernel offset, concatenated offset by offset.

    ``in_idx[a:b]``, ``out_idx[a:b]`` for ``(k, a, b)`` in ``segments`` are the pairs of offset
    ``k``; within one offset every output row occurs at most once. ``identity`` is the offset
    whose pairs are the identity (the centre of a submanifold kernel): it is applied as a plain
    matmul over all rows and its pairs are not stored.
    """

    in_idx: Tensor
    out_idx: Tensor
    segments: list[tuple[int, int, int]]
    n_in: int
    n_out: int
    kernel_volume: int
    identity: int | None = None
    _transposed: KernelMap | None = field(default=None, repr=False)
    _pairs: list[tuple[int, Tensor, Tensor]] | None = field(default=None, repr=False)

    def pairs(self) -> list[tuple[int, Tensor, Tensor]]:
        """``[(offset, in_idx_k, out_idx_k), ...]`` for the offsets with pairs (identity excluded)."""
        if self._pairs is None:
            self._pairs = [(k, self.in_idx[a:b], self.out_idx[a:b]) for k, a, b in self.segments]
        return self._pairs

    def transposed(self) -> KernelMap:
        """The same pairs with inputs and outputs swapped (for a transposed convolution)."""
        if self._transposed is None:
            self._transposed = KernelMap(
                self.out_idx, self.in_idx, self.segments, self.n_out, self.n_in, self.kernel_volume, self.identity
            )
            self._transposed._transposed = self
        return self._transposed


def _segments(offsets: list[int], counts: list[int], start: int = 0) -> list[tuple[int, int, int]]:
    """``(offset, a, b)`` for consecutive blocks of ``counts`` pairs, empty blocks left out."""
    segments, a = [], start
    for k, c in zip(offsets, counts):
        if c:
            segments.append((k, a, a + c))
        a += c
    return segments


def _group_pairs(in_idx: Tensor, out_idx: Tensor, offset_id: Tensor, kernel_volume: int) -> tuple[Tensor, Tensor, list]:
    """Sort pairs by offset (stable, so each offset keeps output order) and list the segments."""
    order = torch.argsort(offset_id, stable=True)
    counts = torch.bincount(offset_id, minlength=kernel_volume).tolist()
    return in_idx[order], out_idx[order], _segments(list(range(kernel_volume)), counts)


def build_submanifold_map(table: CoordinateTable, kernel_size: int, dilation: int = 1) -> KernelMap:
    """Kernel map of a convolution whose outputs are its inputs (the rows of ``table``).

    For an odd kernel the offsets come in pairs ``d, -d`` connecting the same pairs in opposite
    directions, so only half of them are searched.
    """
    dev = table.keys.device
    offsets = kernel_offsets(kernel_size, dev) * dilation  # in cells of the table's stride
    K, n = offsets.shape[0], table.n
    odd = kernel_size % 2 == 1
    centre = K // 2 if odd else int(torch.nonzero((offsets == 0).all(dim=1))[0])
    searched = list(range(K // 2)) if odd else [k for k in range(K) if k != centre]
    empty = torch.zeros(0, dtype=torch.long, device=dev)
    if not searched or n == 0:
        return KernelMap(empty, empty, [], n, n, K, identity=centre if n else None)
    nbr = table.neighbours(offsets[searched])  # (S, n): input row feeding output row o via offset k
    hit = nbr >= 0
    j, o = hit.nonzero(as_tuple=True)  # row-major: grouped by searched offset, outputs ascending
    i = nbr[j, o]
    segments = _segments(searched, hit.sum(dim=1).tolist())
    if odd:  # offset -d: the same pairs with input and output swapped
        segments += [(K - 1 - k, a + i.numel(), b + i.numel()) for k, a, b in segments]
        i, o = torch.cat([i, o]), torch.cat([o, i])
    return KernelMap(i, o, segments, n, n, K, identity=centre)


def downsample_coords(coords: Tensor, factor: int) -> tuple[Tensor, Tensor]:
    """Unique ``[b, floor(x/f)*f, floor(y/f)*f, floor(z/f)*f]`` of ``coords`` and each row's output row.

    Output rows are sorted by (batch, x, y, z), so a cloud's coarse coordinates and their order
    do not depend on the other clouds in the batch.
    """
    down = coords.clone()
    down[:, 1:] = torch.div(coords[:, 1:], factor, rounding_mode="floor") * factor
    if coords.shape[0] == 0:
        return down, torch.zeros(0, dtype=torch.long, device=coords.device)
    lo = down.min(dim=0).values
    size = (down.max(dim=0).values - lo) // torch.tensor([1, factor, factor, factor], device=coords.device) + 1
    sz = size.tolist()
    mult = torch.tensor([sz[1] * sz[2] * sz[3], sz[2] * sz[3], sz[3], 1], device=coords.device)
    cells = down - lo
    cells[:, 1:] //= factor
    uniq, inverse = torch.unique((cells * mult).sum(dim=1), sorted=True, return_inverse=True)
    out = torch.empty((uniq.numel(), 4), dtype=coords.dtype, device=coords.device)
    out[inverse] = down  # rows mapping to the same key hold the same coordinates
    return out, inverse


def build_strided_map(
    in_table: CoordinateTable,
    in_coords: Tensor,
    out_coords: Tensor,
    kernel_size: int,
    in_stride: int,
    dilation: int = 1,
    inverse: Tensor | None = None,
) -> KernelMap:
    """Kernel map from a set at ``in_stride`` to a coarser set ``out_coords``: output ``o`` reads
    input ``o + d * dilation * in_stride`` for every offset ``d``.

    When the kernel tiles the stride exactly (kernel 2, stride 2, dilation 1 — SPVCNN's case) each
    input feeds exactly one output through one offset, known from ``inverse`` (each input's output
    row, from :func:`downsample_coords`), so nothing is searched.
    """
    K = kernel_size**3
    step = dilation * in_stride
    dev = in_coords.device
    if inverse is not None and kernel_size == 2 and dilation == 1:
        rel = torch.div(in_coords[:, 1:] - out_coords[inverse, 1:], step, rounding_mode="floor")
        offset_id = (rel[:, 0] * 2 + rel[:, 1]) * 2 + rel[:, 2]
        rows = torch.arange(in_coords.shape[0], device=dev)
        in_idx, out_idx, segments = _group_pairs(rows, inverse, offset_id, K)
        return KernelMap(in_idx, out_idx, segments, in_coords.shape[0], out_coords.shape[0], K)
    offsets = kernel_offsets(kernel_size, dev) * step
    q = out_coords.unsqueeze(0).repeat(K, 1, 1)
    q[..., 1:] += offsets.unsqueeze(1)
    nbr = in_table.lookup(q)  # (K, n_out), bounds-checked: coarse outputs can lie off the fine box
    hit = nbr >= 0
    offset_id, out_idx = hit.nonzero(as_tuple=True)  # row-major: grouped by offset already
    in_idx = nbr[offset_id, out_idx]
    segments = _segments(list(range(K)), torch.bincount(offset_id, minlength=K).tolist())
    return KernelMap(in_idx, out_idx, segments, in_coords.shape[0], out_coords.shape[0], K)


class CoordinateCache:
    """Coordinates per tensor stride and the tables and kernel maps built on them.

    One cache belongs to one input batch; every :class:`~pr_model.sparse.SparseTensor` computed
    from it shares it. ``builds`` counts kernel maps built (not reused), for tests and profiling.
    ``extra`` holds other derived indices (the point-voxel maps of :mod:`point_voxel`).
    """

    def __init__(self) -> None:
        self.coords: dict[int, Tensor] = {}
        self.tables: dict[int, CoordinateTable] = {}
        self.kernel_maps: dict[tuple, KernelMap] = {}
        self.extra: dict[tuple, object] = {}
        self.builds = 0
        self._inverse: dict[tuple[int, int], Tensor] = {}

    def register(self, stride: int, coords: Tensor) -> Tensor:
        """Record ``coords`` as the set at ``stride`` (the first one registered wins)."""
        return self.coords.setdefault(stride, coords)

    def table(self, stride: int) -> CoordinateTable:
        if stride not in self.tables:
            self.tables[stride] = CoordinateTable(self.coords[stride], stride)
        return self.tables[stride]

    def submanifold(self, stride: int, kernel_size: int, dilation: int = 1) -> KernelMap:
        key = ("subm", stride, kernel_size, dilation)
        kmap = self.kernel_maps.get(key)
        if kmap is None:
            kmap = build_submanifold_map(self.table(stride), kernel_size, dilation)
            self.kernel_maps[key] = kmap
            self.builds += 1
        return kmap

    def downsampled(self, stride: int, factor: int) -> Tensor:
        """Coordinates at ``stride * factor`` derived from those at ``stride`` (cached)."""
        out_stride = stride * factor
        if out_stride not in self.coords:
            out, inverse = downsample_coords(self.coords[stride], out_stride)
            self.coords[out_stride] = out
            self._inverse[(stride, out_stride)] = inverse
        return self.coords[out_stride]

    def strided(self, stride: int, kernel_size: int, conv_stride: int, dilation: int = 1) -> KernelMap:
        """Map of a strided conv from the set at ``stride`` to the set at ``stride * conv_stride``."""
        key = ("strided", stride, kernel_size, conv_stride, dilation)
        kmap = self.kernel_maps.get(key)
        if kmap is None:
            if stride not in self.coords:
                raise KeyError(
                    f"no coordinates at tensor stride {stride}: a transposed convolution needs the "
                    f"finer coordinates of the strided convolution it undoes"
                )
            out = self.downsampled(stride, conv_stride)
            inverse = self._inverse.get((stride, stride * conv_stride)) if kernel_size == conv_stride else None
            kmap = build_strided_map(
                self.table(stride), self.coords[stride], out, kernel_size, stride, dilation, inverse
            )
            self.kernel_maps[key] = kmap
            self.builds += 1
        return kmap
