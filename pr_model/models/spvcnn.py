"""SPVCNN backbone (Tang et al., ECCV 2020) as SPVSoAP3D uses it: stage 1, the local features F.

A sparse voxel U-Net (stem, 4 strided encoder stages down to tensor stride 16, 4 transposed
decoder stages with skips) and a point branch of point-wise MLPs fused with it at strides 1, 16,
4 and 1 (SPVNAS' point-voxel fusion: devoxelize, add the MLP of the previous point features,
voxelize again). With the point resolution equal to the voxel resolution (pres = vres = 0.1 m)
the points are the voxels themselves, one per voxel at its centre.

Channels are ``int(cr * c)`` for c in 32, 32, 64, 128, 256, 256, 128, 96, 96; at the paper's
cr = 0.64: 20, 20, 40, 81, 163, 163, 81, 61, 61. The head is a bias-carrying ``Linear(61 -> c)``
without activation; c = 16 in the paper.

Differences from the reference implementation (torchsparse), none of which changes the layer
list: the 1x1 shortcut convolution is an ``nn.Linear`` without bias (the same map); trilinear
devoxelization places a coarse voxel's feature at its cell centre rather than its min corner
(see :mod:`pr_model.sparse.point_voxel`).

Input: a :class:`~pr_model.sparse.SparseTensor` at stride 1 of a batch of voxelised clouds,
features (N, in_channels) (x, y, z, intensity in the reference). Output: features F (N, c) and
the batch index (N,) of each row, row i belonging to input voxel i, for per-cloud pooling. A
cloud's F does not depend on the rest of the batch in eval mode.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from pr_model.sparse import SparseConv3d, SparseTensor, devoxelize, sparse_cat, voxel_centres, voxelize

BASE_CHANNELS = (32, 32, 64, 128, 256, 256, 128, 96, 96)


def spvcnn_channels(cr: float) -> list[int]:
    """Channel widths at channel ratio ``cr``, truncated as the reference does."""
    return [int(cr * c) for c in BASE_CHANNELS]


class ConvBNReLU(nn.Module):
    """Sparse conv (or transposed conv) -> BatchNorm -> ReLU."""

    def __init__(self, cin: int, cout: int, kernel_size: int = 3, stride: int = 1, transposed: bool = False) -> None:
        super().__init__()
        self.conv = SparseConv3d(cin, cout, kernel_size, stride, transposed=transposed)
        self.bn = nn.BatchNorm1d(cout)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.conv(x)
        return y.replace(torch.relu_(self.bn(y.feats)))


class ResidualBlock(nn.Module):
    """relu(BN(conv3(relu(BN(conv3(x))))) + shortcut(x)); the shortcut is a 1x1 conv + BN when
    the width changes."""

    def __init__(self, cin: int, cout: int, kernel_size: int = 3) -> None:
        super().__init__()
        self.conv1 = SparseConv3d(cin, cout, kernel_size)
        self.bn1 = nn.BatchNorm1d(cout)
        self.conv2 = SparseConv3d(cout, cout, kernel_size)
        self.bn2 = nn.BatchNorm1d(cout)
        self.shortcut = None if cin == cout else nn.Sequential(nn.Linear(cin, cout, bias=False), nn.BatchNorm1d(cout))

    def forward(self, x: SparseTensor) -> SparseTensor:
        h = self.conv1(x)
        h = self.conv2(h.replace(torch.relu_(self.bn1(h.feats))))
        skip = x.feats if self.shortcut is None else self.shortcut(x.feats)
        return h.replace(torch.relu_(self.bn2(h.feats) + skip))


class EncoderStage(nn.Sequential):
    """k2/s2 conv + BN + ReLU, then two residual blocks."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(ConvBNReLU(cin, cin, 2, 2), ResidualBlock(cin, cout), ResidualBlock(cout, cout))


class DecoderStage(nn.Module):
    """k2/s2 transposed conv + BN + ReLU, concatenation with the encoder skip, two residual blocks."""

    def __init__(self, cin: int, cout: int, cskip: int) -> None:
        super().__init__()
        self.up = ConvBNReLU(cin, cout, 2, 2, transposed=True)
        self.blocks = nn.Sequential(ResidualBlock(cout + cskip, cout), ResidualBlock(cout, cout))

    def forward(self, x: SparseTensor, skip: SparseTensor) -> SparseTensor:
        return self.blocks(sparse_cat([self.up(x), skip]))


def point_mlp(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, cout), nn.BatchNorm1d(cout), nn.ReLU(inplace=True))


class SPVCNN(nn.Module):
    """SPVCNN: per-voxel local features F (N, c) of a batch of voxelised clouds."""

    def __init__(self, cr: float = 0.64, in_channels: int = 4, out_channels: int = 16, dropout: float = 0.3) -> None:
        super().__init__()
        cs = spvcnn_channels(cr)
        if min(cs) < 1:
            raise ValueError(f"cr={cr} leaves a layer without channels ({cs}); cr must be at least "
                             f"{1 / min(BASE_CHANNELS):.4g}")
        self.channels = cs
        self.in_channels, self.out_channels = in_channels, out_channels
        self.stem = nn.Sequential(ConvBNReLU(in_channels, cs[0]), ConvBNReLU(cs[0], cs[0]))
        self.stage1 = EncoderStage(cs[0], cs[1])
        self.stage2 = EncoderStage(cs[1], cs[2])
        self.stage3 = EncoderStage(cs[2], cs[3])
        self.stage4 = EncoderStage(cs[3], cs[4])
        self.up1 = DecoderStage(cs[4], cs[5], cs[3])
        self.up2 = DecoderStage(cs[5], cs[6], cs[2])
        self.up3 = DecoderStage(cs[6], cs[7], cs[1])
        self.up4 = DecoderStage(cs[7], cs[8], cs[0])
        self.point_transforms = nn.ModuleList([point_mlp(cs[0], cs[4]), point_mlp(cs[4], cs[6]), point_mlp(cs[6], cs[8])])
        self.dropout = nn.Dropout(dropout)
        self.head = nn.Linear(cs[8], out_channels)

    def forward(self, x: SparseTensor) -> tuple[Tensor, Tensor]:
        """``x`` at tensor stride 1 -> (F (N, c), batch index (N,)), rows in the order of ``x``."""
        if x.stride != 1:
            raise ValueError(f"SPVCNN takes a tensor at stride 1, got stride {x.stride}")
        x0 = self.stem(x)
        z0 = voxel_centres(x0)  # pres = vres: one point per voxel, at its centre
        z0 = z0.replace(devoxelize(x0, z0))
        x1 = self.stage1(voxelize(z0, x0))
        x2 = self.stage2(x1)
        x3 = self.stage3(x2)
        x4 = self.stage4(x3)

        z1 = z0.replace(devoxelize(x4, z0) + self.point_transforms[0](z0.feats))
        y1 = voxelize(z1, x4)
        y1 = self.up1(y1.replace(self.dropout(y1.feats)), x3)
        y2 = self.up2(y1, x2)

        z2 = z1.replace(devoxelize(y2, z1) + self.point_transforms[1](z1.feats))
        y3 = voxelize(z2, y2)
        y3 = self.up3(y3.replace(self.dropout(y3.feats)), x1)
        y4 = self.up4(y3, x0)

        z3 = z2.replace(devoxelize(y4, z2) + self.point_transforms[2](z2.feats))
        return self.head(z3.feats), z3.batch


def voxelise_clouds(clouds: Sequence[Tensor], voxel_size: float = 0.1) -> SparseTensor:
    """Reference input pipeline: one point per voxel (the lowest-index point), coordinates shifted
    to start at 0 per cloud, features = that point's raw x, y, z, intensity. For tests and
    profiling; the model's own ``preprocess`` decides normalisation and sampling."""
    from pr_model.sparse import batch_sparse, sparse_quantize

    items = []
    for pts in clouds:
        pts = torch.as_tensor(pts, dtype=torch.float32)
        coords, _, first = sparse_quantize(pts[:, :3], voxel_size)
        items.append((coords - coords.min(0).values, pts[first]))
    return batch_sparse(items)
