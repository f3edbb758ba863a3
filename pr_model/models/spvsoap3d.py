"""SPVSoAP3D (the paper's model) and LOGG3D-Net (its closest baseline), on one SPVCNN backbone.

Input pipeline (both): optionally only the points within ``crop_radius`` (2-D, m; None keeps all,
as the paper), then ``num_points`` (10 000) points sampled without replacement
(deterministically at test time), voxelised at ``voxel_size`` (0.1 m) with one point per voxel,
coordinates shifted to start at 0 per cloud. Features are normalised, unlike the reference
(raw metric x y z and raw intensity): x y z / ``xyz_scale`` (30 m) and intensity / its 99th
percentile in the cloud (clipped at 1.5), which makes Velodyne (0-255) and Ouster (photon
counts) intensities comparable.

SPVSoAP3D = SPVCNN (F) -> second-order average pooling (F-bar) -> Log-Euclidean (F-bar^e) ->
power normalisation (F-bar^r) -> FC + L2 (D). ``fc``, ``log`` and ``pn`` switch stages off for
the paper's ablation; with all three off the descriptor is the L2-normalised flattened F-bar.
LOGG3D-Net (as the paper ran it) = SPVCNN -> second-order max pooling -> matrix power 0.5 ->
flatten -> L2, no FC.

``positional=True`` (not in the paper) describes each cloud in its own row frame (x along its
principal horizontal axis, y across it; :mod:`pr_model.models.row_frame`) and pools 64 fixed
features beside the c learned ones: Gaussian bumps on each voxel's x and y in that frame (over
+-``pos_max_range``), on its height (over ``pos_heights``, m in the sensor frame) and on its 2-D
range. The frame's sign is arbitrary and a revisit the other way turns it by 180 degrees, so
each cloud goes through the backbone twice, as it is and turned by 180 degrees, and both copies
are pooled into one F-bar: F-bar is then unchanged by any turn of the cloud about z, learned
block included, and the network need not learn that invariance from data. F-bar is
(c + 64) x (c + 64): its fixed block holds the cloud seen from above, from the side and along the
row, the layout that tells look-alike rows apart, and its cross block says where in that frame
each learned feature occurs. The learned features enter multiplied by a trainable per-channel
gain that starts at 0.1, so that an untrained network is not swamped by its random features and
training starts from the fixed features' descriptor. The backbone's cost doubles.
Why: docs/default_model.md ("Why the fixed features, the row frame and 0.1 m voxels").
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from pr_model.data.sampling import sample_indices
from pr_model.models import row_frame
from pr_model.models.base import PlaceRecognitionModel, as_cloud
from pr_model.models.second_order import (
    Head,
    LogEuclidean,
    MatrixPower,
    PowerNorm,
    SecondOrderAveragePooling,
    SecondOrderMaxPooling,
)
from pr_model.models.spvcnn import SPVCNN
from pr_model.sparse import SparseTensor, batch_sparse, sparse_quantize


MAX_COORDINATE_M = 10_000.0
"""Farther points are refused: a cloud is described in its own frame, and 0.1 m voxels of
coordinates far beyond any LiDAR's range would overflow the voxel hashing."""


def _check_ranges(model: str, rule: str, **checks: tuple[Any, bool]) -> None:
    """A ValueError naming every setting whose check (``name=(value, ok)``) failed, and ``rule``."""
    bad = [f"{name}={value}" for name, (value, ok) in checks.items() if not ok]
    if bad:
        raise ValueError(f"{model}: out of range: {', '.join(bad)} ({rule})")


class _VoxelModel(PlaceRecognitionModel):
    """Shared input pipeline of the SPVCNN-based models."""

    positional_width: int = 0
    """Width of the fixed row-frame features appended after the 4 network inputs (0: none); a
    model that sets it also sets ``pos_max_range``, ``pos_heights`` and ``feature_gain``, and
    describes each cloud in its row frame together with its half-turned copy."""

    def __init__(self, *, num_points: int, voxel_size: float, xyz_scale: float, crop_radius: float | None = None,
                 **config: Any) -> None:
        if crop_radius is not None and crop_radius <= 0:
            raise ValueError(f"crop_radius must be > 0 m (or None), got {crop_radius}")
        cr, c, dropout = config["cr"], config["c"], config["dropout"]
        _check_ranges(self.name, "num_points, c >= 1; voxel_size, xyz_scale, cr > 0; 0 <= dropout < 1",
                      num_points=(num_points, num_points >= 1), voxel_size=(voxel_size, voxel_size > 0),
                      xyz_scale=(xyz_scale, xyz_scale > 0), cr=(cr, cr > 0), c=(c, c >= 1),
                      dropout=(dropout, 0 <= dropout < 1))
        super().__init__(num_points=num_points, voxel_size=voxel_size, xyz_scale=xyz_scale, crop_radius=crop_radius,
                         **config)
        self.num_points, self.voxel_size, self.xyz_scale = num_points, voxel_size, xyz_scale
        self.crop_radius = crop_radius

    def preprocess(self, points: np.ndarray, *, train: bool = False, rng: np.random.Generator | None = None):
        pts = as_cloud(points)
        reach = float(np.abs(pts[:, :3]).max())
        if reach > MAX_COORDINATE_M:
            raise ValueError(f"a point lies {reach:.0f} m from the cloud's origin (more than {MAX_COORDINATE_M:g} m): "
                             "not a scan in its sensor frame (map or UTM coordinates? millimetres?)")
        if self.crop_radius is not None:
            pts = pts[np.hypot(pts[:, 0], pts[:, 1]) < self.crop_radius]
            if not len(pts):
                raise ValueError(f"no point within crop_radius {self.crop_radius} m of the cloud's origin: "
                                 "no descriptor can be computed")
        pts = pts[sample_indices(len(pts), self.num_points, rng if train else None)]
        if not self.positional_width:
            return self._voxels(pts)
        # The cloud in its row frame, and that turned by 180 degrees: one item, two clouds.
        rf = row_frame.to_row_frame(pts)
        return self._voxels(rf), self._voxels(rf * np.array([-1.0, -1.0, 1.0, 1.0], np.float32))

    def _voxels(self, pts: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        coords, _, first = sparse_quantize(pts[:, :3], self.voxel_size)
        coords = coords - coords.min(axis=0)
        rep = pts[first]
        scale = np.percentile(rep[:, 3], 99) if len(rep) else 0.0
        intensity = np.clip(rep[:, 3] / scale, 0.0, 1.5) if scale > 0 else np.zeros(len(rep), np.float32)
        feats = np.concatenate([rep[:, :3] / self.xyz_scale, intensity[:, None]], axis=1).astype(np.float32)
        if self.positional_width:
            feats = np.concatenate([feats, row_frame.row_frame_features(rep, self.pos_max_range, self.pos_heights)], axis=1)
        return torch.from_numpy(coords), torch.from_numpy(feats)

    def collate(self, items: Sequence[Any]) -> SparseTensor:
        if self.positional_width:  # each item is a pair of clouds: batch them as 2B clouds
            items = [cloud for pair in items for cloud in pair]
        return batch_sparse(list(items))

    def to_device(self, batch: SparseTensor, device: torch.device) -> SparseTensor:
        return batch if batch.feats.device == device else batch.to(device)

    @property
    def descriptor_dim(self) -> int:
        return self._dim

    def _pooled(self, batch: SparseTensor) -> torch.Tensor:
        """Backbone features F of each cloud (and the fixed features, if any), pooled by
        ``self.pool`` into (B, c + positional_width, c + positional_width). With fixed features,
        the batch holds each cloud and its half-turned copy (clouds 2i and 2i + 1), pooled as one."""
        if not self.positional_width:
            feats, index = self.backbone(batch)
            return self.pool(feats, index, int(index.max()) + 1)
        n = self.backbone.in_channels
        feats, index = self.backbone(batch.replace(batch.feats[:, :n]))
        feats = torch.cat([feats * self.feature_gain, batch.feats[:, n:]], dim=1)
        return self.pool(feats, index // 2, (int(index.max()) + 2) // 2)


class SPVSoAP3D(_VoxelModel):
    name = "spvsoap3d"

    def __init__(
        self,
        cr: float = 0.64,
        c: int = 16,
        d: int = 256,
        fc: bool = True,
        log: bool = True,
        pn: bool = True,
        pn_init: float = 0.75,
        log_eps: float = 1e-6,
        dropout: float = 0.3,
        num_points: int = 10_000,
        voxel_size: float = 0.1,
        xyz_scale: float = 30.0,
        crop_radius: float | None = None,
        positional: bool = False,
        pos_max_range: float = 40.0,
        pos_heights: Sequence[float] = (-1.5, 3.5),
    ) -> None:
        _check_ranges(self.name, "d >= 1, log_eps > 0, 0 <= pn_init <= 1", d=(d, d >= 1),
                      log_eps=(log_eps, log_eps > 0), pn_init=(pn_init, 0 <= pn_init <= 1))
        extra = {}
        if positional:
            if not (pos_max_range > 0 and len(pos_heights) == 2 and pos_heights[1] > pos_heights[0]):
                raise ValueError(f"positional features need pos_max_range > 0 m and pos_heights (low, high) with "
                                 f"low < high, got {pos_max_range} and {pos_heights}")
            extra = {"positional": True, "pos_max_range": float(pos_max_range), "pos_heights": list(pos_heights)}
        super().__init__(
            num_points=num_points, voxel_size=voxel_size, xyz_scale=xyz_scale, crop_radius=crop_radius, cr=cr, c=c,
            d=d, fc=fc, log=log, pn=pn, pn_init=pn_init, log_eps=log_eps, dropout=dropout, **extra,
        )
        if positional:
            self.positional_width = row_frame.WIDTH
            self.pos_max_range, self.pos_heights = float(pos_max_range), tuple(pos_heights)
            # The learned features enter with a trainable per-channel gain that starts small, so
            # training starts from the fixed features' descriptor (see the module docstring).
            self.feature_gain = nn.Parameter(torch.full((c,), 0.1))
        width = c + self.positional_width
        self.backbone = SPVCNN(cr=cr, in_channels=4, out_channels=c, dropout=dropout)  # F
        self.pool = SecondOrderAveragePooling()  # F-bar
        self.log = LogEuclidean(log_eps) if log else nn.Identity()  # F-bar^e
        self.pn = PowerNorm(pn_init) if pn else nn.Identity()  # F-bar^r
        self.head = Head(width, d if fc else None)  # D
        self._dim = d if fc else width * width

    def forward(self, batch: SparseTensor) -> torch.Tensor:
        return self.head(self.pn(self.log(self._pooled(batch))))


class LOGG3D(_VoxelModel):
    name = "logg3d"

    def __init__(
        self,
        cr: float = 0.64,
        c: int = 16,
        power: float = 0.5,
        dropout: float = 0.3,
        num_points: int = 10_000,
        voxel_size: float = 0.1,
        xyz_scale: float = 30.0,
        crop_radius: float | None = None,
    ) -> None:
        _check_ranges(self.name, "power > 0", power=(power, power > 0))
        super().__init__(
            num_points=num_points, voxel_size=voxel_size, xyz_scale=xyz_scale, crop_radius=crop_radius, cr=cr, c=c,
            power=power, dropout=dropout,
        )
        self.backbone = SPVCNN(cr=cr, in_channels=4, out_channels=c, dropout=dropout)
        self.pool = SecondOrderMaxPooling()
        self.power = MatrixPower(power)
        self.head = Head(c, None)
        self._dim = c * c

    def forward(self, batch: SparseTensor) -> torch.Tensor:
        # The max of outer products need not be positive semi-definite: the power acts on the
        # clamped eigenvalues, as a float64 symmetric function.
        return self.head(self.power(self._pooled(batch)))
