"""The one interface every place-recognition model offers, learned or hand-crafted.

A cloud is an (N, 3) or (N, 4) float array (x, y, z[, intensity]) in metres in the sensor frame
(or a sub-map frame centred on its keypose). A model turns it into a descriptor, a (d,) float32
vector; ``rank`` finds the database descriptors nearest to queries under the model's own
distance (Euclidean for learned models, yaw-shift cosine for Scan Context).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from pr_model.eval.metrics import exact_topk


class PlaceRecognitionModel(nn.Module):
    """Base class. Subclasses set ``name`` and ``descriptor_dim`` and implement ``preprocess``,
    ``collate`` and ``forward`` (or override ``describe_batch`` when not a network).

    ``config`` holds the keyword arguments the model was built with, so that a checkpoint can
    rebuild it (``pr_model.models.build_model(name, **config)``).
    """

    name: ClassVar[str]
    trainable: ClassVar[bool] = True

    def __init__(self, **config: Any) -> None:
        super().__init__()
        self.config = dict(config)

    @property
    def descriptor_dim(self) -> int:
        raise NotImplementedError

    # -- input pipeline -------------------------------------------------------------------
    def preprocess(self, points: np.ndarray, *, train: bool = False, rng: np.random.Generator | None = None) -> Any:
        """One cloud -> one model input item (CPU tensors). Deterministic when ``train`` is False."""
        raise NotImplementedError

    def collate(self, items: Sequence[Any]) -> Any:
        """Items -> one batch for ``forward``. Clouds of different sizes batch without padding."""
        raise NotImplementedError

    def to_device(self, batch: Any, device: torch.device) -> Any:
        """Move a collated batch to ``device`` (tensors, and tuples/dicts of them)."""
        if isinstance(batch, torch.Tensor):
            return batch.to(device, non_blocking=True)
        if isinstance(batch, dict):
            return {k: self.to_device(v, device) for k, v in batch.items()}
        if isinstance(batch, (list, tuple)):
            return type(batch)(self.to_device(v, device) for v in batch)
        return batch

    # -- descriptors ----------------------------------------------------------------------
    @torch.no_grad()
    def describe_batch(self, clouds: Sequence[np.ndarray], batch_size: int = 16) -> np.ndarray:
        """(B, d) float32 descriptors of ``clouds``; each independent of the others in the batch."""
        was_training = self.training
        self.eval()
        device = next(self.parameters()).device if any(True for _ in self.parameters()) else torch.device("cpu")
        out = []
        for i in range(0, len(clouds), batch_size):
            items = [self.preprocess(as_cloud(c)) for c in clouds[i : i + batch_size]]
            out.append(self(self.to_device(self.collate(items), device)).float().cpu().numpy())
        self.train(was_training)
        return np.concatenate(out) if out else np.zeros((0, self.descriptor_dim), np.float32)

    def describe(self, points: np.ndarray) -> np.ndarray:
        """(d,) float32 descriptor of one cloud."""
        return self.describe_batch([points])[0]

    # -- retrieval ------------------------------------------------------------------------
    def distance(self, queries: np.ndarray, database: np.ndarray) -> np.ndarray:
        """(Q, N) descriptor distances (Euclidean by default)."""
        q = np.atleast_2d(queries).astype(np.float64)
        d = np.atleast_2d(database).astype(np.float64)
        sq = (q * q).sum(1)[:, None] + (d * d).sum(1)[None, :] - 2 * q @ d.T
        return np.sqrt(np.maximum(sq, 0.0))

    def rank(self, queries: np.ndarray, database: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices (Q, k') and distances of the ``k`` nearest database entries per query,
        nearest first, equal distances by index (k' = min(k, N)). Euclidean descriptors are
        ranked by their exact distances (:func:`exact_topk`)."""
        dist = self.distance(queries, database)
        k = min(k, dist.shape[1])
        if type(self).distance is PlaceRecognitionModel.distance:
            q = np.atleast_2d(queries).astype(np.float64)
            d = np.atleast_2d(database).astype(np.float64)
            largest = float((d * d).sum(1).max()) if len(d) else 0.0
            idx = np.array([exact_topk(q[i], d, dist[i] ** 2, k, largest) for i in range(len(q))],
                           np.int64).reshape(-1, k)
        else:
            idx = np.argsort(dist, axis=1, kind="stable")[:, :k]
        return idx, np.take_along_axis(dist, idx, axis=1)


def as_cloud(points: np.ndarray) -> np.ndarray:
    """Validate a cloud and return it as (N, 4) float32 (intensity 0 where absent).

    Non-finite points are dropped; an empty cloud is a ValueError (a descriptor of nothing is
    not defined)."""
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"a cloud must be (N, 3) or (N, 4), got {pts.shape}")
    if pts.shape[1] == 3:
        pts = np.concatenate([pts, np.zeros((len(pts), 1), np.float32)], axis=1)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        raise ValueError("empty cloud (no finite points): no descriptor can be computed")
    return pts
