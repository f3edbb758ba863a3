"""PointNetVLAD (Uy & Lee 2018) as the SPVSoAP3D paper ran it as a baseline.

    cloud -> sample num_points xyz -> / scale
          -> T-Net 3x3 -> MLP 64-64 -> T-Net 64x64 -> MLP 64-128-1024   (F: per-point features)
          -> NetVLAD, 64 clusters, projection to 256, context gating      (D, L2-normalised)

Input conventions (sensor or sub-map frame, metres):

* Only x, y, z are used; intensity is ignored, as in PointNetVLAD.
* Sampling (:func:`pr_model.data.sampling.sample_indices`, shared with SPVSoAP3D). A cloud with
  at least ``num_points`` finite points gives ``num_points`` of them drawn without replacement.
  At test time (``train=False``) the draw comes from a generator with a fixed seed, so the same
  cloud always gives the same descriptor and the subsample is uniform over the cloud (a stride
  over a ring-ordered scan would alias with the scan lines). In training the caller's ``rng``
  draws (a fresh unseeded one when none is given). A cloud with fewer points keeps every point
  once and fills the rest with duplicates drawn with replacement, since the network takes exactly
  ``num_points``; only then are points repeated.
* Normalisation: coordinates are divided by a fixed ``scale`` (m), not centred, so the sensor
  origin stays the origin and a descriptor depends on the cloud alone. With the default 30 m,
  most returns of an orchard scan fall in [-1, 1]; farther points are kept, not clipped.
* No augmentation here: the training loop applies the rotation about z.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar

import numpy as np
import torch
from torch import nn

from pr_model.data.sampling import sample_indices
from pr_model.models.base import PlaceRecognitionModel, as_cloud
from pr_model.models.netvlad import NetVLAD


class PointwiseMLP(nn.Module):
    """Shared MLP on (B, N, C) point features: Linear + BN + ReLU per layer, widths[0] -> widths[-1].

    Point-wise Linear on channel-last features is PointNet's 1x1 convolution; on CPU it runs
    about twice as fast as Conv1d with kernel 1."""

    def __init__(self, widths: Sequence[int]) -> None:
        super().__init__()
        self.linears = nn.ModuleList(nn.Linear(a, b, bias=False) for a, b in zip(widths[:-1], widths[1:]))
        self.norms = nn.ModuleList(nn.BatchNorm1d(b) for b in widths[1:])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, _ = x.shape
        for linear, norm in zip(self.linears, self.norms):
            x = torch.relu_(norm(linear(x).reshape(b * n, -1))).reshape(b, n, -1)
        return x


class TNet(nn.Module):
    """PointNet's transform network: (B, N, k) -> (B, k, k) transform T, applied as x @ T.

    Shared MLP k-64-128-1024, max over points, then FC 512-256-k*k. The last layer starts at
    zero, so T starts as the identity and the untrained network passes its input through."""

    def __init__(self, k: int) -> None:
        super().__init__()
        self.k = k
        self.mlp = PointwiseMLP([k, 64, 128, 1024])
        self.fc = nn.Sequential(
            nn.Linear(1024, 512, bias=False), nn.BatchNorm1d(512), nn.ReLU(inplace=True),
            nn.Linear(512, 256, bias=False), nn.BatchNorm1d(256), nn.ReLU(inplace=True),
        )
        self.out = nn.Linear(256, k * k)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.register_buffer("identity", torch.eye(k).flatten(), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        g = self.mlp(x).amax(dim=1)
        return (self.out(self.fc(g)) + self.identity).view(-1, self.k, self.k)


class PointNetFeatures(nn.Module):
    """F: (B, N, 3) points -> (B, N, feature_dim) per-point features, with both T-Nets."""

    def __init__(self, feature_dim: int = 1024) -> None:
        super().__init__()
        self.input_transform = TNet(3)
        self.mlp1 = PointwiseMLP([3, 64, 64])
        self.feature_transform = TNet(64)
        self.mlp2 = PointwiseMLP([64, 64, 128, feature_dim])

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        x = torch.bmm(points, self.input_transform(points))
        x = self.mlp1(x)
        x = torch.bmm(x, self.feature_transform(x))
        return self.mlp2(x)


class PointNetVLAD(PlaceRecognitionModel):
    """PointNetVLAD: PointNet features (F) aggregated by NetVLAD with gating into D (256, L2).

    Args:
        num_points: points per cloud after sampling (10 000 in the paper).
        clusters: NetVLAD clusters K.
        output_dim: descriptor width d.
        scale: metres that map to 1 in the normalised coordinates.
        feature_dim: width of PointNet's last layer (1024 in PointNetVLAD).
        gating: context gating after the NetVLAD projection.
    """

    name: ClassVar[str] = "pointnetvlad"

    def __init__(
        self,
        num_points: int = 10_000,
        clusters: int = 64,
        output_dim: int = 256,
        scale: float = 30.0,
        feature_dim: int = 1024,
        gating: bool = True,
    ) -> None:
        if num_points < 1 or scale <= 0:
            raise ValueError(f"num_points must be >= 1 and scale > 0, got {num_points}, {scale}")
        super().__init__(
            num_points=num_points, clusters=clusters, output_dim=output_dim, scale=scale,
            feature_dim=feature_dim, gating=gating,
        )
        self.num_points, self.scale = num_points, float(scale)
        self.backbone = PointNetFeatures(feature_dim)
        self.aggregator = NetVLAD(feature_dim, clusters, output_dim, gating=gating)

    @property
    def descriptor_dim(self) -> int:
        return self.aggregator.output_dim

    def preprocess(
        self, points: np.ndarray, *, train: bool = False, rng: np.random.Generator | None = None
    ) -> torch.Tensor:
        """(num_points, 3) float32 tensor of normalised xyz (see the module docstring)."""
        xyz = as_cloud(points)[:, :3]
        draw = (rng if rng is not None else np.random.default_rng()) if train else None
        xyz = xyz[sample_indices(len(xyz), self.num_points, draw, fill=True)] / np.float32(self.scale)
        return torch.from_numpy(np.ascontiguousarray(xyz, dtype=np.float32))

    def collate(self, items: Sequence[torch.Tensor]) -> torch.Tensor:
        return torch.stack(list(items))

    def forward(self, batch: torch.Tensor) -> torch.Tensor:
        """(B, num_points, 3) normalised points -> (B, d) L2-normalised descriptors."""
        return self.aggregator(self.backbone(batch))
