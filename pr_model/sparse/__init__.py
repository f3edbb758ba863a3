"""Sparse voxel convolution in plain PyTorch (runs unchanged on CPU and CUDA, with autograd).

Conventions
-----------
- Voxel coordinates are int64 ``[batch, x, y, z]`` in voxels of the finest grid; voxel i spans
  [i, i+1) voxel sizes (``sparse_quantize`` floors). Clouds are concatenated, never padded.
- A tensor at *tensor stride* s has x, y, z that are multiples of s. A strided convolution
  (stride t) maps stride s to stride s t with outputs ``unique(floor(c / (s t)) * s t)``
  (floor, so negative coordinates are fine); a transposed one maps back to the coordinates
  cached from that strided convolution. The coarse grids are anchored at coordinate 0, so shift
  each cloud to start at 0 (subtract its minimum) to make them independent of where it lies.
- Kernel offsets of size k: ``-(k-1)//2 .. k-1-(k-1)//2`` per axis, x-major; weights (K, in, out).
  Dense equivalents: submanifold = ``conv3d(padding=(k-1)//2 * dilation)`` at the input voxels;
  strided = ``conv3d(stride=t, padding=(k-1)//2 * dilation)`` on the stride-s grid at the output
  voxels; transposed = ``conv_transpose3d(stride=t, padding=(k-1)//2 * dilation)`` at the finer
  voxels (see ``tests/test_sparse.py``).
- Output rows are sorted by (batch, x, y, z) at every coarser stride, and a cloud's result does
  not depend on the other clouds in its batch.

API
---
``SparseTensor(coords, feats, stride=1)``, ``sparse_quantize(xyz, voxel_size)``,
``batch_sparse([(coords, feats), ...])``, ``sparse_cat``, ``SparseConv3d``, ``FeatureWise``,
``PointTensor``, ``voxel_centres``, ``voxelize``, ``devoxelize``.
"""

from pr_model.sparse.conv import FeatureWise, SparseConv3d, apply_kernel_map
from pr_model.sparse.kernel_map import CoordinateCache, CoordinateTable, KernelMap, kernel_offsets
from pr_model.sparse.point_voxel import PointTensor, devoxelize, voxel_centres, voxelize
from pr_model.sparse.tensor import SparseTensor, batch_sparse, sparse_cat, sparse_quantize

__all__ = [
    "CoordinateCache",
    "CoordinateTable",
    "FeatureWise",
    "KernelMap",
    "PointTensor",
    "SparseConv3d",
    "SparseTensor",
    "apply_kernel_map",
    "batch_sparse",
    "devoxelize",
    "kernel_offsets",
    "sparse_cat",
    "sparse_quantize",
    "voxel_centres",
    "voxelize",
]
