"""Point sampling shared by the models: without replacement, deterministic at test time."""

from __future__ import annotations

import numpy as np

TEST_SEED = 0
"""Seed of the sampling generator at test time: the same cloud always gives the same sample."""


def sample_indices(n: int, k: int, rng: np.random.Generator | None = None, *, fill: bool = False) -> np.ndarray:
    """Sorted indices of ``k`` of ``n`` points drawn without replacement.

    With ``rng`` None the draw is deterministic (seed ``TEST_SEED``). When n <= k every point is
    kept once; with ``fill`` (models that need exactly k points) duplicates drawn with
    replacement make up the rest -- only then are points repeated. (The reference code sampled
    with replacement always, which drops points for no reason.)
    """
    rng = np.random.default_rng(TEST_SEED) if rng is None else rng
    if n > k:
        return np.sort(rng.choice(n, k, replace=False))
    keep = np.arange(n)
    return np.concatenate([keep, np.sort(rng.integers(0, n, k - n))]) if fill and n < k else keep
