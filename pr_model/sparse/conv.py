"""Sparse 3-D convolution (submanifold, strided, transposed) as gather -> matmul -> index_add_.

Weight layout ``(K, in, out)``, K = kernel_size^3 with offsets ordered as in
:func:`pr_model.sparse.kernel_map.kernel_offsets` (x-major). A dense ``nn.Conv3d`` weight
``w (out, in, kx, ky, kz)`` is ``w.permute(2, 3, 4, 1, 0).reshape(K, in, out)`` here; a dense
``nn.ConvTranspose3d`` weight ``w (in, out, kx, ky, kz)`` is ``w.permute(2, 3, 4, 0, 1).reshape(K, in, out)``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from pr_model.sparse.kernel_map import KernelMap
from pr_model.sparse.tensor import SparseTensor


def _autocast_dtype(t: Tensor) -> torch.dtype | None:
    """The lower-precision dtype autocast would use for a matmul on ``t``'s device, else None."""
    dev = t.device.type
    try:
        if torch.is_autocast_enabled(dev):
            return torch.get_autocast_dtype(dev)
    except TypeError:  # torch < 2.4: no device argument
        if dev == "cpu" and torch.is_autocast_cpu_enabled():
            return torch.get_autocast_cpu_dtype()
        if dev == "cuda" and torch.is_autocast_enabled():
            return torch.get_autocast_gpu_dtype()
    return None


class _KernelMapProduct(torch.autograd.Function):
    """``sum_k scatter(gather(feats, in_k) @ weight[k], out_k)`` with a hand-written backward.

    Autograd through the per-offset gathers would give every offset a zero-filled gradient the
    size of all of ``feats`` (and of all of ``weight`` for ``weight[k]``), summed afterwards:
    that cost more than the matmuls. Here the backward accumulates into one buffer each:
    ``grad_feats[in_k] += grad_out[out_k] @ weight[k].T`` and
    ``grad_weight[k] = feats[in_k].T @ grad_out[out_k]``.
    """

    @staticmethod
    def forward(ctx, feats: Tensor, weight: Tensor, kmap: KernelMap, acc: torch.dtype) -> Tensor:
        ctx.save_for_backward(feats, weight)
        ctx.kmap = kmap
        if kmap.identity is not None:
            out = (feats @ weight[kmap.identity]).to(acc)
        else:
            out = torch.zeros((kmap.n_out, weight.shape[2]), dtype=acc, device=feats.device)
        for k, in_k, out_k in kmap.pairs():
            out.index_add_(0, out_k, (feats.index_select(0, in_k) @ weight[k]).to(acc))
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        feats, weight = ctx.saved_tensors
        kmap: KernelMap = ctx.kmap
        g = grad_out.to(feats.dtype)
        grad_feats = grad_weight = None
        need_feats, need_weight = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        if need_weight:
            grad_weight = torch.zeros_like(weight)
        if need_feats:
            if kmap.identity is not None:
                grad_feats = (g @ weight[kmap.identity].T).to(feats.dtype)
            else:
                grad_feats = torch.zeros_like(feats)
        if need_weight and kmap.identity is not None:
            grad_weight[kmap.identity] = feats.T @ g
        for k, in_k, out_k in kmap.pairs():
            g_k = g.index_select(0, out_k)
            if need_feats:
                grad_feats.index_add_(0, in_k, g_k @ weight[k].T)
            if need_weight:
                grad_weight[k] = feats.index_select(0, in_k).T @ g_k
        return grad_feats, grad_weight, None, None


def apply_kernel_map(feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:
    """Output features (kmap.n_out, out) of ``sum_k scatter(gather(feats, in_k) @ weight[k], out_k)``.

    Offset by offset: the gathered block of one offset is small enough to stay in cache, which
    on CPU beats one gather of all pairs (a concatenated buffer of pairs x channels) by 2-3x.
    Within one offset no output row repeats, so each ``index_add_`` is race-free and the sum
    order is fixed: the result is deterministic on CPU and CUDA.

    Under autocast the inputs are cast once (not per offset) and the matmuls run in the autocast
    dtype, while the sum over offsets is accumulated in ``feats``' dtype.
    """
    acc = torch.promote_types(feats.dtype, weight.dtype)
    low = _autocast_dtype(feats)
    if low is not None and low != acc:
        feats, weight = feats.to(low), weight.to(low)
    else:
        feats, weight = feats.to(acc), weight.to(acc)
    return _KernelMapProduct.apply(feats, weight, kmap, acc)


class SparseConv3d(nn.Module):
    """Sparse 3-D convolution on a :class:`SparseTensor`.

    - ``stride == 1``: submanifold — outputs on the input voxels only; output ``o`` reads inputs
      ``o + d * dilation * s`` (s = input tensor stride) for each kernel offset ``d``.
    - ``stride = t > 1``: strided — outputs on ``unique(floor(c / (s t)) * s t)`` (tensor stride
      ``s t``), output ``o`` reading inputs ``o + d * dilation * s``. This equals a dense
      ``conv3d(stride=t, padding=(k-1)//2 * dilation, dilation)`` on the stride-``s`` grid, with
      the origin at voxel 0, sampled at the output voxels.
    - ``transposed=True, stride = t``: from tensor stride ``S`` back to the coordinates the
      matching strided conv (same kernel, stride, dilation) came from, at stride ``S / t``, with
      the same pairs reversed: equal to a dense ``conv_transpose3d(stride=t,
      padding=(k-1)//2 * dilation, dilation)`` sampled at those voxels.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        transposed: bool = False,
        bias: bool = False,
        dilation: int = 1,
    ) -> None:
        super().__init__()
        if stride < 1 or dilation < 1:
            raise ValueError(f"stride and dilation must be >= 1, got {stride}, {dilation}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride, self.dilation, self.transposed = kernel_size, stride, dilation, transposed
        self.kernel_volume = kernel_size**3
        self.weight = nn.Parameter(torch.empty(self.kernel_volume, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # nn.Conv3d's default (kaiming-uniform, a = sqrt 5): U(+-1/sqrt(fan_in)), fan_in = in * K
        bound = 1.0 / math.sqrt(self.in_channels * self.kernel_volume)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def kernel_map(self, x: SparseTensor) -> tuple[KernelMap, int]:
        """The kernel map this layer applies to ``x`` and the output tensor stride."""
        cache, s, k, t, r = x.cache, x.stride, self.kernel_size, self.stride, self.dilation
        if self.transposed:
            if s % t:
                raise ValueError(f"transposed conv with stride {t} on a tensor at stride {s}")
            return cache.strided(s // t, k, t, r).transposed() if t > 1 else cache.submanifold(s, k, r).transposed(), s // t
        if t == 1:
            return cache.submanifold(s, k, r), s
        return cache.strided(s, k, t, r), s * t

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.num_channels != self.in_channels:
            raise ValueError(f"expected {self.in_channels} channels, got {x.num_channels}")
        kmap, out_stride = self.kernel_map(x)
        out = apply_kernel_map(x.feats, self.weight, kmap)
        if self.bias is not None:
            out = out + self.bias
        return SparseTensor(x.cache.coords[out_stride], out, out_stride, x.cache)

    def extra_repr(self) -> str:
        s = f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}"
        if self.dilation != 1:
            s += f", dilation={self.dilation}"
        if self.transposed:
            s += ", transposed=True"
        if self.bias is None:
            s += ", bias=False"
        return s


class FeatureWise(nn.Module):
    """Apply a per-row module (BatchNorm1d, ReLU, Dropout, Linear) to a SparseTensor's features."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(self.module(x.feats))
