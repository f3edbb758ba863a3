"""Optional forward-parity check against spconv 2.x (never required; import only when installed).

spconv is not a dependency: its CPU build cannot backpropagate, and our plain-PyTorch ops run on
CPU and CUDA alike. This module only checks that our convolutions compute what spconv computes
on the same voxels and weights. Written against the documented spconv 2.x API; it could not be
run where this library was developed (spconv was not installed), so its test skips there.

Correspondence: spconv indices are ``[batch, i, j, k]`` at the layer's own resolution, ours are
``[batch, x, y, z]`` multiples of the tensor stride, so ``index = coord // stride``. Our strided
convolution matches spconv's ``SparseConv3d(kernel 2, stride 2, padding 0)`` (both output the
cells that hold an input); for odd strided kernels spconv also outputs cells that only the
kernel's reach touches, so those are not compared.
"""

from __future__ import annotations

import torch

from pr_model.sparse.conv import SparseConv3d
from pr_model.sparse.tensor import SparseTensor


def _spconv():
    try:
        import spconv.pytorch as spconv
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("spconv is not installed; this backend is optional (pip install spconv-cu12x on a GPU)") from e
    return spconv


def _load_weight(theirs: torch.nn.Module, ours: SparseConv3d) -> None:
    """Copy our (K, in, out) weight into a spconv layer, whichever of its layouts it uses."""
    k, cin, cout = ours.kernel_size, ours.in_channels, ours.out_channels
    w = ours.weight.detach().reshape(k, k, k, cin, cout)
    shape = tuple(theirs.weight.shape)
    if shape == (cout, k, k, k, cin):  # spconv 2.x default
        w = w.permute(4, 0, 1, 2, 3)
    elif shape != (k, k, k, cin, cout):  # spconv 1.x layout
        raise ValueError(f"unknown spconv weight layout {shape}")
    with torch.no_grad():
        theirs.weight.copy_(w.contiguous())


def to_spconv(x: SparseTensor):
    """Our tensor as a ``spconv.SparseConvTensor`` (indices at the tensor's own resolution)."""
    spconv = _spconv()
    idx = x.coords.clone()
    idx[:, 1:] = torch.div(idx[:, 1:], x.stride, rounding_mode="floor")
    if bool((idx[:, 1:] < 0).any()):
        raise ValueError("spconv needs non-negative indices; shift the cloud by a multiple of 16 first")
    # a multiple of 16 per axis, so spconv's strided outputs (floor((D - k) / s) + 1) keep every cell
    shape = ((idx[:, 1:].max(0).values // 16 + 1) * 16).tolist()
    # contiguous: spconv reads the index buffer as row-major, and a strided view gives wrong pairs
    return spconv.SparseConvTensor(x.feats.contiguous(), idx.int().contiguous(), shape, int(idx[:, 0].max()) + 1)


def _sorted_feats(indices: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
    key = indices.long()
    order = torch.argsort(((key[:, 0] * 4096 + key[:, 1]) * 4096 + key[:, 2]) * 4096 + key[:, 3])
    return feats[order]


def compare_with_spconv(x: SparseTensor, in_channels: int, out_channels: int) -> dict[str, float]:
    """Max abs difference between ours and spconv for submanifold k3, strided k2/s2 and the
    inverse of that strided conv, on ``x`` (stride 1, non-negative coordinates, float32)."""
    spconv = _spconv()
    algo = {}
    if hasattr(spconv, "ConvAlgo"):
        algo = {"algo": spconv.ConvAlgo.Native}
    subm = SparseConv3d(in_channels, out_channels, 3).to(x.feats.device)
    down = SparseConv3d(out_channels, out_channels, 2, stride=2).to(x.feats.device)
    up = SparseConv3d(out_channels, in_channels, 2, stride=2, transposed=True).to(x.feats.device)
    t_subm = spconv.SubMConv3d(in_channels, out_channels, 3, padding=1, bias=False, indice_key="s1", **algo)
    t_down = spconv.SparseConv3d(out_channels, out_channels, 2, stride=2, padding=0, bias=False, indice_key="d1", **algo)
    t_up = spconv.SparseInverseConv3d(out_channels, in_channels, 2, indice_key="d1", bias=False, **algo)
    for t, o in ((t_subm, subm), (t_down, down), (t_up, up)):
        t.to(x.feats.device)
        _load_weight(t, o)

    with torch.no_grad():
        a = subm(x)
        b = down(a)
        c = up(b)
        st = to_spconv(x)
        sa = t_subm(st)
        sb = t_down(sa)
        sc = t_up(sb)
    # Both sides are compared in (batch, i, j, k) order; ours are sorted that way already.
    errors = {
        "submanifold": (_sorted_feats(sa.indices, sa.features) - _sorted_feats(st.indices, a.feats)).abs().max().item(),
        "strided": (_sorted_feats(sb.indices, sb.features) - b.feats).abs().max().item(),
        "transposed": (_sorted_feats(sc.indices, sc.features) - _sorted_feats(st.indices, c.feats)).abs().max().item(),
    }
    return errors
