"""NetVLAD aggregation (Arandjelovic et al. 2016) with context gating, as PointNetVLAD uses it.

Local features x_i (N per cloud, D each) are softly assigned to K learned clusters,

    a_ik = softmax_k( BN(w_k . x_i) ),
    V_k  = sum_i a_ik (x_i - c_k),

each V_k is L2-normalised (intra-normalisation), the K x D matrix is flattened and L2-normalised,
projected by a linear layer to ``output_dim``, re-weighted by context gating (Miech et al. 2017:
y = z * sigmoid(BN(W z))) and L2-normalised. The result is the global descriptor D.

Both baselines feed a fixed number of local features per cloud (PointNetVLAD: the sampled points;
OverlapTransformer: the BEV columns), so there is no padding and no mask: every row of the
(B, N, D) input counts. In eval mode every BatchNorm uses its running statistics, so a cloud's
descriptor does not depend on the rest of the batch.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ContextGating(nn.Module):
    """y = z * sigmoid(BN(W z)): learned, input-dependent re-weighting of descriptor dimensions."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.fc = nn.Linear(dim, dim, bias=False)
        self.bn = nn.BatchNorm1d(dim)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return z * torch.sigmoid(self.bn(self.fc(z)))


class NetVLAD(nn.Module):
    """(B, N, D) local features -> (B, output_dim) L2-normalised global descriptors.

    Args:
        feature_dim: D, the width of each local feature.
        clusters: K, the number of visual words (64 in PointNetVLAD and OverlapTransformer).
        output_dim: width of the descriptor after the projection (256 in both baselines).
        gating: apply context gating after the projection (both baselines do).
        assignment_bn: batch-normalise the assignment logits instead of a bias, as PointNetVLAD
            does; without it the logits get a bias per cluster.
    """

    def __init__(
        self,
        feature_dim: int,
        clusters: int = 64,
        output_dim: int = 256,
        gating: bool = True,
        assignment_bn: bool = True,
    ) -> None:
        super().__init__()
        self.feature_dim, self.clusters, self.output_dim = feature_dim, clusters, output_dim
        scale = feature_dim**-0.5
        self.assignment = nn.Linear(feature_dim, clusters, bias=not assignment_bn)
        nn.init.normal_(self.assignment.weight, std=scale)
        self.assignment_bn = nn.BatchNorm1d(clusters) if assignment_bn else nn.Identity()
        # c_k: kept apart from the assignment weights, as in NetVLAD's decoupled form.
        self.centroids = nn.Parameter(torch.randn(clusters, feature_dim) * scale)
        self.projection = nn.Linear(clusters * feature_dim, output_dim, bias=False)
        nn.init.normal_(self.projection.weight, std=(clusters * feature_dim) ** -0.5)
        self.projection_bn = nn.BatchNorm1d(output_dim)
        self.gating = ContextGating(output_dim) if gating else nn.Identity()

    def soft_assignment(self, x: torch.Tensor) -> torch.Tensor:
        """a: (B, N, K) soft assignment of each local feature to the clusters; rows sum to 1."""
        b, n, d = x.shape
        logits = self.assignment_bn(self.assignment(x.reshape(b * n, d)))
        return torch.softmax(logits, dim=-1).reshape(b, n, self.clusters)

    def vlad(self, x: torch.Tensor) -> torch.Tensor:
        """V: (B, K, D) intra-normalised residual sums, before flattening and projection."""
        a = self.soft_assignment(x)
        v = torch.einsum("bnk,bnd->bkd", a, x) - a.sum(dim=1).unsqueeze(-1) * self.centroids
        return F.normalize(v, dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 3 or x.shape[-1] != self.feature_dim:
            raise ValueError(f"NetVLAD expects (B, N, {self.feature_dim}) features, got {tuple(x.shape)}")
        v = F.normalize(self.vlad(x).flatten(1), dim=-1)
        z = self.gating(self.projection_bn(self.projection(v)))
        return F.normalize(z, dim=-1)
