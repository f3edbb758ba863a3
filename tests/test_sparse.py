"""Sparse convolution and point-voxel ops agree with dense PyTorch at the active voxels."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pr_model.sparse import (
    PointTensor,
    SparseConv3d,
    SparseTensor,
    batch_sparse,
    devoxelize,
    kernel_offsets,
    sparse_cat,
    sparse_quantize,
    voxel_centres,
    voxelize,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


D = 8  # dense grid side, in voxels of the finest grid


def random_sparse(seed: int, batch: int = 2, side: int = D, occupancy: float = 0.3, channels: int = 3, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    occupied = torch.rand(batch, side, side, side, generator=g) < occupancy
    coords = occupied.nonzero()  # (N, 4) [b, x, y, z], sorted
    feats = torch.randn(coords.shape[0], channels, generator=g, dtype=dtype)
    return SparseTensor(coords, feats)


def to_dense(x: SparseTensor, side: int) -> torch.Tensor:
    """(B, C, side, side, side) dense grid of a tensor at stride s (index = coord / s)."""
    b = int(x.coords[:, 0].max()) + 1
    dense = x.feats.new_zeros((b, side, side, side, x.num_channels))
    c = x.coords.clone()
    c[:, 1:] //= x.stride
    dense = dense.index_put((c[:, 0], c[:, 1], c[:, 2], c[:, 3]), x.feats)
    return dense.permute(0, 4, 1, 2, 3)


def sample(dense: torch.Tensor, coords: torch.Tensor, stride: int) -> torch.Tensor:
    c = coords.clone()
    c[:, 1:] //= stride
    return dense.permute(0, 2, 3, 4, 1)[c[:, 0], c[:, 1], c[:, 2], c[:, 3]]


def conv_weight(conv: SparseConv3d) -> torch.Tensor:
    """Our (K, in, out) weight as a dense conv3d weight (out, in, k, k, k)."""
    k = conv.kernel_size
    return conv.weight.reshape(k, k, k, conv.in_channels, conv.out_channels).permute(4, 3, 0, 1, 2)


def deconv_weight(conv: SparseConv3d) -> torch.Tensor:
    """Our (K, in, out) weight as a dense conv_transpose3d weight (in, out, k, k, k)."""
    k = conv.kernel_size
    return conv.weight.reshape(k, k, k, conv.in_channels, conv.out_channels).permute(3, 4, 0, 1, 2)


# -- voxelisation and batching -----------------------------------------------------------------


def test_sparse_quantize_floors_and_keeps_the_first_point_of_each_voxel():
    pts = np.array([[0.05, 0.0, 0.0], [0.15, 0.0, 0.0], [0.09, 0.02, 0.0], [-0.01, 0.0, 0.0], [0.11, 0.0, 0.0]])
    coords, inverse, first = sparse_quantize(pts, 0.1)
    assert coords.tolist() == [[-1, 0, 0], [0, 0, 0], [1, 0, 0]]
    assert inverse.tolist() == [1, 2, 1, 0, 2]
    assert first.tolist() == [3, 0, 1]
    assert np.array_equal(coords[inverse], np.floor(pts / 0.1).astype(np.int64))
    again = sparse_quantize(torch.as_tensor(pts), 0.1)
    assert all(torch.equal(torch.as_tensor(a), b) for a, b in zip((coords, inverse, first), again))


def test_batch_sparse_concatenates_clouds_without_padding():
    a = (np.array([[0, 0, 0], [1, 2, 3]]), np.ones((2, 4), np.float32))
    b = (np.array([[5, 5, 5]]), np.zeros((1, 4), np.float32))
    x = batch_sparse([a, b])
    assert x.coords.tolist() == [[0, 0, 0, 0], [0, 1, 2, 3], [1, 5, 5, 5]]
    assert x.feats.shape == (3, 4) and x.feats.dtype == torch.float32 and x.stride == 1


# -- convolution vs dense ------------------------------------------------------------------------


@pytest.mark.parametrize("kernel_size, dilation", [(3, 1), (3, 2), (3, 3), (2, 1), (1, 1), (5, 1)])
def test_submanifold_conv_equals_dense_conv_at_the_input_voxels(kernel_size, dilation):
    x = random_sparse(0)
    conv = SparseConv3d(3, 5, kernel_size, dilation=dilation, bias=True).double()
    y = conv(x)
    assert torch.equal(y.coords, x.coords) and y.stride == 1
    lo = (kernel_size - 1) // 2 * dilation
    hi = (kernel_size - 1) * dilation - lo  # even kernels reach one further on the + side
    dense = F.pad(to_dense(x, D), (lo, hi, lo, hi, lo, hi))
    ref = F.conv3d(dense, conv_weight(conv), conv.bias, dilation=dilation)
    torch.testing.assert_close(y.feats, sample(ref, x.coords, 1))


@pytest.mark.parametrize("kernel_size, dilation", [(2, 1), (3, 1), (3, 2)])
@pytest.mark.parametrize("in_stride", [1, 2])
def test_strided_conv_equals_dense_strided_conv_at_the_output_voxels(kernel_size, dilation, in_stride):
    fine = random_sparse(1, side=D)
    fine = SparseTensor(fine.coords * torch.tensor([1, in_stride, in_stride, in_stride]), fine.feats, in_stride)
    conv = SparseConv3d(3, 4, kernel_size, stride=2, dilation=dilation).double()
    y = conv(fine)
    assert y.stride == 2 * in_stride
    expected = torch.unique(
        torch.cat([fine.coords[:, :1], torch.div(fine.coords[:, 1:], 2 * in_stride, rounding_mode="floor") * 2 * in_stride], 1),
        dim=0,
    )
    assert torch.equal(y.coords, expected)  # unique floor(c / 2s) * 2s, sorted by (b, x, y, z)
    p = (kernel_size - 1) // 2 * dilation
    ref = F.conv3d(to_dense(fine, D), conv_weight(conv), stride=2, padding=p, dilation=dilation)
    torch.testing.assert_close(y.feats, sample(ref, y.coords, 2 * in_stride))


@pytest.mark.parametrize("kernel_size", [2, 3])
def test_transposed_conv_returns_to_the_fine_voxels_and_equals_dense_transposed_conv(kernel_size):
    fine = random_sparse(2)
    down = SparseConv3d(3, 4, kernel_size, stride=2).double()
    up = SparseConv3d(4, 2, kernel_size, stride=2, transposed=True).double()
    coarse = down(fine)
    coarse = coarse.replace(torch.randn_like(coarse.feats))
    y = up(coarse)
    assert torch.equal(y.coords, fine.coords) and y.stride == 1
    p = (kernel_size - 1) // 2
    ref = F.conv_transpose3d(to_dense(coarse, D // 2), deconv_weight(up), stride=2, padding=p, output_padding=kernel_size % 2)
    assert ref.shape[-1] == D
    torch.testing.assert_close(y.feats, sample(ref, y.coords, 1))


def test_transposed_conv_without_a_matching_strided_conv_says_so():
    x = SparseTensor(torch.tensor([[0, 0, 0, 0], [0, 2, 0, 0]]), torch.zeros(2, 1), stride=2)
    with pytest.raises(KeyError, match="finer coordinates"):
        SparseConv3d(1, 1, 2, stride=2, transposed=True)(x)


def test_gradients_match_dense_autograd():
    x = random_sparse(3, batch=1, side=5, occupancy=0.4, channels=2)
    feats = x.feats.clone().requires_grad_(True)
    x = x.replace(feats)
    subm = SparseConv3d(2, 3, 3).double()
    down = SparseConv3d(3, 3, 2, stride=2).double()
    up = SparseConv3d(3, 2, 2, stride=2, transposed=True).double()
    out = up(down(subm(x)))
    r = torch.randn_like(out.feats)
    (out.feats * r).sum().backward()
    sparse_grads = [feats.grad.clone()] + [m.weight.grad.clone() for m in (subm, down, up)]

    feats.grad = None
    for m in (subm, down, up):
        m.weight.grad = None
    # Dense reference: the submanifold conv is a dense conv masked to the input voxels.
    dense = to_dense(x, 6)
    h = F.conv3d(F.pad(dense, (1, 1) * 3), conv_weight(subm))
    h = h * (to_dense(x.replace(torch.ones_like(feats[:, :1])), 6) > 0)
    h = F.conv3d(h, conv_weight(down), stride=2)
    h = F.conv_transpose3d(h * (F.max_pool3d(to_dense(x.replace(torch.ones_like(feats[:, :1])), 6), 2) > 0), deconv_weight(up), stride=2)
    (sample(h, x.coords, 1) * r).sum().backward()
    dense_grads = [feats.grad] + [m.weight.grad for m in (subm, down, up)]
    for s, d in zip(sparse_grads, dense_grads):
        torch.testing.assert_close(s, d)


def test_translation_by_a_multiple_of_the_stride_changes_nothing_even_into_negative_coordinates():
    x = random_sparse(4, channels=2)
    torch.manual_seed(0)
    net = torch.nn.Sequential(SparseConv3d(2, 3, 3), SparseConv3d(3, 3, 3, stride=2), SparseConv3d(3, 2, 3, stride=2, transposed=True)).double()
    shifted = SparseTensor(x.coords - torch.tensor([0, 6, 10, 2]), x.feats)
    torch.testing.assert_close(net(x).feats, net(shifted).feats)


def test_kernel_maps_are_built_once_per_coordinate_set_and_reused():
    x = random_sparse(5)
    a, b = SparseConv3d(3, 3), SparseConv3d(3, 3)
    down, up = SparseConv3d(3, 3, 2, stride=2), SparseConv3d(3, 3, 2, stride=2, transposed=True)
    x = x.replace(x.feats.float())
    y = b(a(x))
    assert x.cache.builds == 1 and a.kernel_map(x)[0] is b.kernel_map(y)[0]
    z = down(y)
    assert x.cache.builds == 2
    assert b(up(z)).cache.builds == 2  # the transposed conv reuses the strided map, reversed
    assert up.kernel_map(z)[0] is down.kernel_map(y)[0].transposed()


def test_dense_grid_and_sorted_key_lookups_build_the_same_kernel_maps(monkeypatch):
    from pr_model.sparse.kernel_map import CoordinateTable, build_submanifold_map

    x = random_sparse(12, side=10)
    grid = build_submanifold_map(CoordinateTable(x.coords), 3)
    assert CoordinateTable(x.coords)._use_grid(10_000)  # small box: the dense grid is used
    monkeypatch.setattr(CoordinateTable, "DENSE_MAX_CELLS", 0)
    table = CoordinateTable(x.coords)
    search = build_submanifold_map(table, 3)
    assert table._grid is None
    assert grid.segments == search.segments
    assert torch.equal(grid.in_idx, search.in_idx) and torch.equal(grid.out_idx, search.out_idx)
    q = torch.tensor([[0, -1, 0, 0], [5, 0, 0, 0], [0, 100, 0, 0], [0, 0, 0, -3]])
    assert table.lookup(q).tolist() == [-1, -1, -1, -1]  # outside the box: absent, never aliased


def test_duplicate_voxels_are_refused():
    x = SparseTensor(torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3]]), torch.ones(2, 1))
    with pytest.raises(ValueError, match="duplicate"):
        SparseConv3d(1, 1)(x)


def test_kernel_offsets_are_x_major_and_centred():
    off = kernel_offsets(3)
    assert off.shape == (27, 3) and off[0].tolist() == [-1, -1, -1] and off[1].tolist() == [-1, -1, 0]
    assert off[13].tolist() == [0, 0, 0]
    assert kernel_offsets(2).tolist()[:2] == [[0, 0, 0], [0, 0, 1]]


def test_a_cloud_convolved_alone_equals_the_same_cloud_inside_a_batch():
    a, b = random_sparse(6, batch=1), random_sparse(7, batch=1, side=10)
    torch.manual_seed(0)
    net = torch.nn.Sequential(SparseConv3d(3, 4), SparseConv3d(4, 4, 2, stride=2), SparseConv3d(4, 4), SparseConv3d(4, 2, 2, stride=2, transposed=True)).double()
    both = SparseTensor(torch.cat([b.coords, a.coords + torch.tensor([1, 0, 0, 0])]), torch.cat([b.feats, a.feats]))
    out = net(both)
    torch.testing.assert_close(out.feats[out.batch == 1], net(a).feats)


def test_sparse_cat_joins_channels_on_the_same_voxels():
    x = random_sparse(8)
    y = sparse_cat([x, x.replace(x.feats[:, :1])])
    assert y.num_channels == 4 and y.cache is x.cache
    with pytest.raises(ValueError):
        sparse_cat([x, random_sparse(8)])


# -- point <-> voxel ---------------------------------------------------------------------------


def test_voxelize_is_the_mean_of_the_points_in_each_voxel():
    x = SparseTensor(torch.tensor([[0, 0, 0, 0], [0, 2, 0, 0], [1, 0, 0, 0]]), torch.zeros(3, 1), stride=2)
    pos = torch.tensor([[0.5, 1.9, 0.1], [1.2, 0.0, 0.0], [2.5, 0.0, 0.0], [0.1, 0.1, 0.1], [9.0, 9.0, 9.0]])
    pts = PointTensor(torch.tensor([[1.0], [3.0], [5.0], [7.0], [100.0]]), pos, torch.tensor([0, 0, 0, 1, 0]))
    v = voxelize(pts, x)
    assert v.feats.flatten().tolist() == [2.0, 5.0, 7.0]  # the point outside every voxel is dropped


def test_point_voxel_round_trip_at_voxel_centres_is_exact():
    x = random_sparse(9, channels=4, dtype=torch.float32)
    centres = voxel_centres(x)  # knows it is x's voxels: the identity without a look-up
    general = PointTensor(centres.feats, centres.pos, centres.batch)  # the same points, looked up
    for pts in (centres, general):
        for mode in ("nearest", "trilinear"):
            back = devoxelize(x, pts, mode)
            assert torch.equal(back, x.feats)
            assert torch.equal(voxelize(pts.replace(back), x).feats, x.feats)
    # points off the centres: nearest still returns their own voxel
    off = PointTensor(x.feats, x.coords[:, 1:] + torch.rand(len(x), 3), x.batch)
    assert torch.equal(devoxelize(x, off, "nearest"), x.feats)


def test_devoxelize_at_a_coarse_stride_reads_the_voxel_each_point_fell_into():
    x = random_sparse(13, channels=2, dtype=torch.float32)
    pts = voxel_centres(x)
    coarse = SparseConv3d(2, 3, 2, stride=2)(x)
    near = devoxelize(coarse, pts, "nearest")
    own = torch.div(x.coords[:, 1:], 2, rounding_mode="floor") * 2
    rows = coarse.cache.table(2).lookup(torch.cat([x.batch[:, None], own], 1))
    assert torch.equal(near, coarse.feats[rows])
    avg = voxelize(pts, coarse)  # mean of the fine voxels in each coarse one
    expected = torch.zeros(len(coarse), 2).index_add_(0, rows, x.feats) / torch.bincount(rows)[:, None]
    torch.testing.assert_close(avg.feats, expected)


def test_trilinear_devoxelize_reproduces_a_linear_field_between_coarse_voxel_centres():
    s = 4
    coords = torch.stack(torch.meshgrid(*[torch.arange(0, 4 * s, s)] * 3, indexing="ij"), -1).reshape(-1, 3)
    centres = coords.double() + s / 2
    field = lambda p: (p * torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)).sum(-1, keepdim=True) + 1.0  # noqa: E731
    x = SparseTensor(torch.cat([torch.zeros(len(coords), 1, dtype=torch.long), coords], 1), field(centres), stride=s)
    g = torch.Generator().manual_seed(0)
    pos = s / 2 + torch.rand(50, 3, generator=g, dtype=torch.float64) * 3 * s  # inside the hull of the centres
    out = devoxelize(x, PointTensor(torch.zeros(50, 1), pos, torch.zeros(50, dtype=torch.long)), "trilinear")
    torch.testing.assert_close(out, field(pos))


def test_point_voxel_ops_pass_gradients():
    x = random_sparse(10, channels=2).replace(random_sparse(10, channels=2).feats.requires_grad_(True))
    pts = PointTensor(torch.randn(len(x), 2, dtype=torch.float64, requires_grad=True), x.coords[:, 1:] + 0.7, x.batch)
    coarse = SparseConv3d(2, 2, 2, stride=2).double()(x)
    (devoxelize(coarse, pts).sum() + voxelize(pts, coarse).feats.sum()).backward()
    assert x.feats.grad.abs().sum() > 0 and pts.feats.grad.abs().sum() > 0


# -- optional spconv backend ---------------------------------------------------------------------


@pytest.mark.skipif(importlib.util.find_spec("spconv") is None, reason="spconv is not installed (optional; CPU build cannot backpropagate)")
def test_spconv_backend_forward_matches_ours():
    from pr_model.sparse.spconv_backend import compare_with_spconv

    x = random_sparse(11, dtype=torch.float32)
    for err in compare_with_spconv(x, in_channels=3, out_channels=4).values():
        assert err < 1e-4
