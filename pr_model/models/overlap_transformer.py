"""OverlapTransformer (Ma et al. 2022) as the SPVSoAP3D paper ran it: on a BEV image, not a range image.

    cloud -> BEV image, 3 x S x S (max height, point density, intensity)
          -> column CNN: (k x 1) convolutions that halve the rows and keep the columns
             -> one 1 x W feature row, one feature vector per image column
          -> 1x1 conv to d_model, one transformer encoder layer (d_model 256, 4 heads),
             concatenated with its input, 1x1 conv to local_dim     (F-bar: W column features)
          -> NetVLAD, 64 clusters, projection to 256, context gating (D, L2-normalised)

As in the original, the CNN's kernels span rows only, so columns stay separate until the
transformer, and there is no positional encoding: NetVLAD then treats the columns as an unordered
set. (The original compresses the elevation rows of a 64 x 900 range image; here it compresses
the y rows of the BEV.)

BEV image (sensor or sub-map frame, metres). The square |x|, |y| < ``bev_range`` (40 m) is cut
into S x S cells (S = ``image_size`` = 256, so 0.3125 m cells); points outside it are ignored.
Pixel [row, col] covers y in [-R + row c, -R + (row + 1) c) and x in [-R + col c, ...), with c the
cell size: columns run along x (forward), rows along y (left). Channels, each in [0, 1]:

0. max height: max z of the cell's points mapped linearly from ``height_range`` (-3 m, 5 m in
   the sensor frame) to [0, 1] and clipped; 0 for an empty cell.
1. density: min(1, log(1 + n) / log(1 + ``density_norm``)), n the cell's point count.
2. intensity: mean intensity of the cell's points divided by ``intensity_scale``; when that is
   None (default), by the cloud's 99th-percentile intensity inside the square, since sensors
   report intensity on different scales (VLP-32: 0-255, Ouster: larger). Clipped to 1.

The image depends on the cloud alone (no sampling), so preprocessing is deterministic in both
modes; the training loop applies the rotation-about-z augmentation to the cloud.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar

import numpy as np
import torch
from torch import nn

from pr_model.models.base import PlaceRecognitionModel, as_cloud
from pr_model.models.netvlad import NetVLAD


def bev_image(
    cloud: np.ndarray,
    image_size: int = 256,
    bev_range: float = 40.0,
    height_range: tuple[float, float] = (-3.0, 5.0),
    density_norm: float = 64.0,
    intensity_scale: float | None = None,
) -> np.ndarray:
    """(3, S, S) float32 BEV image of an (N, 4) cloud; layout and channels in the module docstring."""
    s = image_size
    cell = 2.0 * bev_range / s
    col = np.floor((cloud[:, 0] + bev_range) / cell).astype(np.int64)
    row = np.floor((cloud[:, 1] + bev_range) / cell).astype(np.int64)
    inside = (col >= 0) & (col < s) & (row >= 0) & (row < s)
    pts, cells = cloud[inside], (row * s + col)[inside]
    image = np.zeros((3, s * s), np.float32)
    if len(pts) == 0:
        return image.reshape(3, s, s)
    z_lo, z_hi = height_range
    height = np.clip((pts[:, 2] - z_lo) / (z_hi - z_lo), 0.0, 1.0)
    np.maximum.at(image[0], cells, height)
    count = np.bincount(cells, minlength=s * s)
    image[1] = np.minimum(1.0, np.log1p(count) / np.log1p(density_norm))
    scale = intensity_scale if intensity_scale is not None else float(np.percentile(pts[:, 3], 99))
    if scale > 0:
        mean_intensity = np.bincount(cells, weights=pts[:, 3], minlength=s * s) / np.maximum(count, 1)
        image[2] = np.clip(mean_intensity / scale, 0.0, 1.0)
    return image.reshape(3, s, s)


class ColumnCNN(nn.Module):
    """(B, C, H, W) image -> (B, channels[-1], W): (k x 1) conv + BN + ReLU layers, the first with
    stride 1 and kernel 5, the rest with kernel 3 and stride 2 over rows, then a max over the rows
    that remain (none for H = 256 and the default eight stride-2 layers)."""

    def __init__(self, in_channels: int, channels: Sequence[int]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = in_channels
        for i, c_out in enumerate(channels):
            k, stride = (5, 1) if i == 0 else (3, 2)
            layers += [
                nn.Conv2d(c_in, c_out, (k, 1), stride=(stride, 1), padding=(k // 2, 0), bias=False),
                nn.BatchNorm2d(c_out),
                nn.ReLU(inplace=True),
            ]
            c_in = c_out
        self.layers = nn.Sequential(*layers)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.layers(image).amax(dim=2)


class OverlapTransformer(PlaceRecognitionModel):
    """OverlapTransformer on a 3-channel BEV image; descriptor D is 256-D, L2-normalised.

    Args:
        image_size: S, BEV pixels per side.
        bev_range: half side of the BEV square (m).
        height_range: z (m) mapped to 0 and 1 in the height channel.
        density_norm: point count at which the density channel saturates.
        intensity_scale: intensity mapped to 1; None = per-cloud 99th percentile.
        column_channels: widths of the column CNN's layers (first stride 1, rest stride 2).
        d_model, heads, feedforward_dim, dropout: the transformer encoder layer.
        local_dim: width of the column features fed to NetVLAD (1024 in the original).
        clusters, output_dim, gating: NetVLAD.
    """

    name: ClassVar[str] = "overlap_transformer"

    def __init__(
        self,
        image_size: int = 256,
        bev_range: float = 40.0,
        height_range: tuple[float, float] = (-3.0, 5.0),
        density_norm: float = 64.0,
        intensity_scale: float | None = None,
        column_channels: Sequence[int] = (16, 32, 64, 64, 64, 128, 128, 128, 128),
        d_model: int = 256,
        heads: int = 4,
        feedforward_dim: int = 1024,
        dropout: float = 0.0,
        local_dim: int = 1024,
        clusters: int = 64,
        output_dim: int = 256,
        gating: bool = True,
    ) -> None:
        if image_size < 1 or bev_range <= 0 or height_range[1] <= height_range[0]:
            raise ValueError(
                f"bad BEV settings: image_size {image_size}, bev_range {bev_range}, height_range {height_range}"
            )
        super().__init__(
            image_size=image_size, bev_range=bev_range, height_range=tuple(height_range),
            density_norm=density_norm, intensity_scale=intensity_scale,
            column_channels=tuple(column_channels), d_model=d_model, heads=heads,
            feedforward_dim=feedforward_dim, dropout=dropout, local_dim=local_dim,
            clusters=clusters, output_dim=output_dim, gating=gating,
        )
        self.column_cnn = ColumnCNN(3, column_channels)
        self.to_model = nn.Sequential(
            nn.Conv1d(column_channels[-1], d_model, 1, bias=False), nn.BatchNorm1d(d_model), nn.ReLU(inplace=True)
        )
        self.transformer = nn.TransformerEncoder(
            nn.TransformerEncoderLayer(
                d_model, heads, dim_feedforward=feedforward_dim, dropout=dropout, batch_first=True
            ),
            num_layers=1,
            enable_nested_tensor=False,
        )
        self.to_local = nn.Sequential(
            nn.Conv1d(2 * d_model, local_dim, 1, bias=False), nn.BatchNorm1d(local_dim), nn.ReLU(inplace=True)
        )
        self.aggregator = NetVLAD(local_dim, clusters, output_dim, gating=gating)

    @property
    def descriptor_dim(self) -> int:
        return self.aggregator.output_dim

    def preprocess(
        self, points: np.ndarray, *, train: bool = False, rng: np.random.Generator | None = None
    ) -> torch.Tensor:
        """(3, S, S) float32 BEV image tensor (see the module docstring); ``train``/``rng`` unused."""
        c = self.config
        image = bev_image(
            as_cloud(points), c["image_size"], c["bev_range"], c["height_range"], c["density_norm"],
            c["intensity_scale"],
        )
        return torch.from_numpy(image)

    def collate(self, items: Sequence[torch.Tensor]) -> torch.Tensor:
        return torch.stack(list(items))

    def column_features(self, image: torch.Tensor) -> torch.Tensor:
        """F-bar: (B, 3, S, S) BEV images -> (B, S, local_dim), one feature per image column."""
        x = self.to_model(self.column_cnn(image))  # (B, d_model, W)
        attended = self.transformer(x.transpose(1, 2)).transpose(1, 2)
        return self.to_local(torch.cat([x, attended], dim=1)).transpose(1, 2)

    def forward(self, batch: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) BEV images -> (B, d) L2-normalised descriptors."""
        return self.aggregator(self.column_features(batch))
