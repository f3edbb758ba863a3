"""Second-order aggregation of per-point features into one descriptor per cloud.

SPVSoAP3D (paper Fig. 2), with the paper's symbols:

- stage 2, :class:`SecondOrderAveragePooling`: F-bar = (1/M) sum_i f_i f_i^T, per cloud (not
  centred), one F^T F per cloud over its own points, so a descriptor never depends on the
  other clouds in the batch (the reference code averaged over the zero-padded batch).
- stage 3, :class:`LogEuclidean`: F-bar^e = U log(S) U^T from ``eigh`` of F-bar + eps I, with the
  eigenvalues clamped at eps, for a stable forward (the reference used an SVD without epsilon).
  The backward is the Daleckii-Krein formula (:class:`_SymmetricFunction`), exact and finite at
  repeated eigenvalues, where ``eigh``'s own backward is wrong or NaN; a cloud whose features
  leave several directions empty has several eigenvalues equal to eps.
- stage 4, :class:`PowerNorm`: F-bar^r = sign(v) |v|^h element-wise, h trainable and kept in
  [0, 1] by a sigmoid parametrisation, initialised at 0.75 (the reference's clamp was a no-op).
- stage 5, :class:`Head`: FC to d -> L2 = D. The FC reads the upper triangle of the symmetric
  F-bar, off-diagonal entries times sqrt(2): the same linear maps as the paper's Linear(c^2, d)
  over all entries, with c(c+1)/2 inputs instead of c^2. Without FC the descriptor is all c^2
  entries, as in the paper's ablation rows.

LOGG3D-Net's aggregation is here too: :class:`SecondOrderMaxPooling` (element-wise max of
f f^T) and :class:`MatrixPower` (U S^p U^T, p = 0.5, in float64).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def _outer(feats: torch.Tensor) -> torch.Tensor:
    """(M, c) -> (M, c*c) flattened outer products f f^T."""
    return (feats[:, :, None] * feats[:, None, :]).reshape(len(feats), -1)


class SecondOrderAveragePooling(nn.Module):
    """Stage 2: (M, c) features with (M,) cloud indices -> (B, c, c) mean outer products."""

    def forward(self, feats: torch.Tensor, batch: torch.Tensor, num_clouds: int) -> torch.Tensor:
        # One (c, M_b) @ (M_b, c) product per cloud: memory O(M c), not the O(M c^2) of stacking
        # every point's outer product (1.7 GB for a batch of 16 clouds at c = 80).
        order = torch.argsort(batch, stable=True)
        counts = torch.bincount(batch, minlength=num_clouds)
        clouds = torch.split(feats[order], counts.tolist())
        return torch.stack([f.T @ f / max(len(f), 1) for f in clouds])


class SecondOrderMaxPooling(nn.Module):
    """LOGG3D-Net's aggregation: element-wise max of f f^T over each cloud's points."""

    def forward(self, feats: torch.Tensor, batch: torch.Tensor, num_clouds: int) -> torch.Tensor:
        c = feats.shape[1]
        outer = _outer(feats)
        init = outer.new_full((num_clouds, c * c), float("-inf"))
        pooled = init.scatter_reduce(0, batch[:, None].expand_as(outer), outer, reduce="amax", include_self=True)
        return pooled.reshape(num_clouds, c, c)


class _SymmetricFunction(torch.autograd.Function):
    """U f(S) U^T of a symmetric matrix with a backward that stays finite at repeated eigenvalues.

    ``torch.linalg.eigh``'s own backward divides by the gaps between eigenvalues, so it returns
    inf or NaN when two coincide (a cloud whose features leave several directions empty has
    several eigenvalues equal to eps). Here the gradient is the Daleckii-Krein formula
    U (K o U^T G U) U^T with K_ij = (f(s_i) - f(s_j)) / (s_i - s_j), and K_ij = f'(s_i) where
    s_i and s_j coincide to within 1e-9 relative: the limit of the same divided difference.
    """

    @staticmethod
    def forward(ctx, work: torch.Tensor, fn, dfn, eps: float) -> torch.Tensor:
        s, u = torch.linalg.eigh(work)
        s = s.clamp(min=eps)
        fs = fn(s)
        ctx.save_for_backward(s, u, fs)
        ctx.dfn = dfn
        return (u * fs[..., None, :]) @ u.transpose(-1, -2)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        s, u, fs = ctx.saved_tensors
        ds = s[..., :, None] - s[..., None, :]
        close = ds.abs() <= 1e-9 * torch.maximum(s[..., :, None].abs(), s[..., None, :].abs()).clamp(min=1e-30)
        mean = 0.5 * (s[..., :, None] + s[..., None, :])
        k = torch.where(close, ctx.dfn(mean), (fs[..., :, None] - fs[..., None, :]) / torch.where(close, 1.0, ds))
        g = u.transpose(-1, -2) @ (0.5 * (grad + grad.transpose(-1, -2))) @ u
        return u @ (k * g) @ u.transpose(-1, -2), None, None, None


def _symmetric_function(mat: torch.Tensor, fn, dfn, eps: float, dtype: torch.dtype) -> torch.Tensor:
    """U fn(max(S, eps)) U^T of ``mat`` + eps I for symmetric (B, c, c) ``mat``, computed in
    ``dtype``; ``dfn`` is the derivative of ``fn``. A matrix that is not finite gives NaN (eigh
    would fail on it), so that a caller can tell which cloud went wrong."""
    work = mat.to(dtype)
    work = 0.5 * (work + work.transpose(-1, -2))
    eye = torch.eye(work.shape[-1], dtype=dtype, device=work.device)
    finite = torch.isfinite(work).all(dim=-1).all(dim=-1)[..., None, None]
    out = _SymmetricFunction.apply(torch.where(finite, work, eye) + eps * eye, fn, dfn, eps)
    return torch.where(finite, out, torch.nan).to(mat.dtype)


class LogEuclidean(nn.Module):
    """Stage 3: matrix logarithm of the (symmetric, positive semi-definite) F-bar."""

    def __init__(self, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps

    def forward(self, mat: torch.Tensor) -> torch.Tensor:
        return _symmetric_function(mat, torch.log, torch.reciprocal, self.eps, torch.float64)


class MatrixPower(nn.Module):
    """U S^p U^T (LOGG3D-Net uses p = 0.5, in float64)."""

    def __init__(self, power: float = 0.5, eps: float = 1e-10) -> None:
        super().__init__()
        self.power, self.eps = power, eps

    def forward(self, mat: torch.Tensor) -> torch.Tensor:
        p = self.power
        return _symmetric_function(mat, lambda s: s.pow(p), lambda s: p * s.pow(p - 1), self.eps, torch.float64)


class PowerNorm(nn.Module):
    """Stage 4: sign(v) |v|^h with h = sigmoid(theta) in (0, 1), initialised at ``h0``."""

    def __init__(self, h0: float = 0.75, eps: float = 1e-8) -> None:
        super().__init__()
        self.theta = nn.Parameter(torch.tensor(math.log(h0 / (1.0 - h0))))
        self.eps = eps

    @property
    def h(self) -> torch.Tensor:
        return torch.sigmoid(self.theta)

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        # eps keeps the gradient finite at v = 0, where |v|^h has an infinite slope for h < 1.
        return torch.sign(v) * ((v.abs() + self.eps).pow(self.h) - self.eps**self.h)


class Head(nn.Module):
    """Stage 5: symmetric (B, c, c) -> Linear on its upper triangle (optional) -> L2 normalise =
    descriptor D; without the Linear, all c^2 entries."""

    def __init__(self, c: int, d: int | None) -> None:
        super().__init__()
        self.fc = nn.Linear(c * (c + 1) // 2, d) if d is not None else None
        if self.fc is not None:
            # The triangle's indices, and sqrt(2) off the diagonal: the vector's norm is the matrix's.
            rows, cols = torch.triu_indices(c, c)
            self.register_buffer("rows", rows, persistent=False)
            self.register_buffer("cols", cols, persistent=False)
            self.register_buffer("scale", torch.where(rows == cols, 1.0, math.sqrt(2.0)), persistent=False)

    def forward(self, mat: torch.Tensor) -> torch.Tensor:
        if self.fc is None:
            return F.normalize(mat.reshape(len(mat), -1), dim=1)
        return F.normalize(self.fc(mat[:, self.rows, self.cols] * self.scale), dim=1)
