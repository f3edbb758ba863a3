"""Metric-learning losses on L2-normalised descriptors (distances are NOT squared).

- :func:`lazy_triplet`: the paper's LazyTriplet. For each tuple, d(a, p) = ||D_a - D_p||_2 and
  the loss is max(d(a, p) - min_n d(a, n) + m, 0): only the hardest of its negatives counts.
- :func:`batch_hard_triplet`: the in-batch variant for a CPU budget. A batch holds B
  (anchor, positive) pairs; every other pair's clouds that are valid negatives for an anchor
  (another segment and farther than the negative radius, given by ``negative_mask``) serve as
  its negatives, and the hardest one is used. Each cloud is described once and reused as a
  negative for the others, so a batch costs 2B forwards instead of B (2 + 20). Unlike the paper,
  the negatives are whatever else is in the batch, not 20 chosen per tuple.
"""

from __future__ import annotations

import torch


def lazy_triplet(anchor: torch.Tensor, positive: torch.Tensor, negatives: torch.Tensor, margin: float = 0.5) -> torch.Tensor:
    """anchor (B, d), positive (B, d), negatives (B, K, d) -> mean loss over the B tuples."""
    d_ap = (anchor - positive).norm(dim=1)
    d_an = (anchor[:, None, :] - negatives).norm(dim=2).min(dim=1).values
    return torch.relu(d_ap - d_an + margin).mean()


def batch_hard_triplet(anchor: torch.Tensor, positive: torch.Tensor, negative_mask: torch.Tensor, margin: float = 0.5) -> torch.Tensor:
    """anchor, positive (B, d); negative_mask (B, 2B) True where cloud j of [anchors; positives]
    is a valid negative of anchor i. Anchors without any valid negative are left out."""
    pool = torch.cat([anchor, positive])
    d_ap = (anchor - positive).norm(dim=1)
    d_all = torch.cdist(anchor, pool)
    d_an = d_all.masked_fill(~negative_mask, float("inf")).min(dim=1).values
    ok = torch.isfinite(d_an)
    if not ok.any():
        return anchor.sum() * 0.0
    return torch.relu(d_ap[ok] - d_an[ok] + margin).mean()
