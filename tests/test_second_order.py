"""SPVSoAP3D's aggregation stages against hand computations."""

from __future__ import annotations

import numpy as np
import torch

from pr_model.models.second_order import (
    Head,
    LogEuclidean,
    MatrixPower,
    PowerNorm,
    SecondOrderAveragePooling,
    SecondOrderMaxPooling,
)


def test_average_pooling_is_the_mean_outer_product_per_cloud():
    # Points of the two clouds interleaved, and a third cloud with no point (zeros).
    f = torch.tensor([[1.0, 2.0], [0.0, 1.0], [3.0, 0.0]], dtype=torch.float64)
    batch = torch.tensor([0, 1, 0])
    got = SecondOrderAveragePooling()(f, batch, 3)
    a = (np.outer([1, 2], [1, 2]) + np.outer([3, 0], [3, 0])) / 2
    b = np.outer([0, 1], [0, 1])
    np.testing.assert_allclose(got.numpy(), np.stack([a, b, np.zeros((2, 2))]))


def test_pooling_of_a_cloud_does_not_depend_on_the_batch():
    rng = torch.Generator().manual_seed(0)
    fa, fb = torch.randn(50, 16, generator=rng), torch.randn(500, 16, generator=rng)
    alone = SecondOrderAveragePooling()(fa, torch.zeros(50, dtype=torch.long), 1)
    both = SecondOrderAveragePooling()(torch.cat([fa, fb]), torch.cat([torch.zeros(50), torch.ones(500)]).long(), 2)
    torch.testing.assert_close(alone[0], both[0])


def test_max_pooling_is_elementwise_max_of_outer_products():
    f = torch.tensor([[1.0, -2.0], [-3.0, 1.0]])
    got = SecondOrderMaxPooling()(f, torch.tensor([0, 0]), 1)[0]
    want = np.maximum(np.outer([1, -2], [1, -2]), np.outer([-3, 1], [-3, 1]))
    np.testing.assert_allclose(got.numpy(), want)


def test_log_euclidean_matches_the_matrix_logarithm():
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(4, 4)))
    s = np.array([0.5, 1.0, 2.0, 4.0])
    mat = torch.tensor(q @ np.diag(s) @ q.T)[None]
    got = LogEuclidean(eps=1e-12)(mat)[0].numpy()
    np.testing.assert_allclose(got, q @ np.diag(np.log(s)) @ q.T, atol=1e-9)


def test_log_euclidean_is_finite_for_rank_deficient_input_and_backpropagates():
    f = torch.randn(3, 16, requires_grad=True)  # 3 points: F-bar has rank 3 of 16
    mat = SecondOrderAveragePooling()(f, torch.zeros(3, dtype=torch.long), 1)
    out = LogEuclidean()(mat)
    assert torch.isfinite(out).all()
    out.sum().backward()
    assert torch.isfinite(f.grad).all()


def test_matrix_power_half_squares_back():
    q, _ = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))
    mat = torch.tensor(q @ np.diag([1.0, 4.0, 9.0]) @ q.T)[None]
    root = MatrixPower(0.5)(mat)[0]
    torch.testing.assert_close(root @ root, mat[0])


def test_power_norm_is_signed_power_with_h_in_unit_interval():
    pn = PowerNorm(h0=0.75)
    assert abs(pn.h.item() - 0.75) < 1e-6
    v = torch.tensor([-16.0, 0.0, 16.0])
    np.testing.assert_allclose(pn(v).detach().numpy(), [-8.0, 0.0, 8.0], atol=1e-5)
    with torch.no_grad():
        pn.theta.fill_(50.0)
    assert 0.0 <= pn.h.item() <= 1.0


def test_head_l2_normalises_with_and_without_fc():
    mat = torch.randn(2, 16, 16)
    for d in (None, 256):
        out = Head(16, d)(mat)
        assert out.shape == (2, 256)
        torch.testing.assert_close(out.norm(dim=1), torch.ones(2))


def test_head_fc_on_the_upper_triangle_is_any_linear_map_of_the_full_matrix():
    rng = torch.Generator().manual_seed(3)
    a = torch.randn(2, 5, 5, generator=rng, dtype=torch.float64)
    mat = a + a.transpose(1, 2)
    full = torch.randn(3, 25, generator=rng, dtype=torch.float64)  # a Linear over all c^2 entries
    head = Head(5, 3).double()
    rows, cols = torch.triu_indices(5, 5)
    with torch.no_grad():  # the same map on the triangle: (i, j) and (j, i) summed, over the sqrt(2)
        w = full.reshape(3, 5, 5)
        head.fc.weight.copy_((w[:, rows, cols] + w[:, cols, rows]) * torch.where(rows == cols, 0.5, 2 ** -0.5))
        head.fc.bias.zero_()
    want = torch.nn.functional.normalize(mat.reshape(2, 25) @ full.T, dim=1)
    torch.testing.assert_close(head(mat), want)
    # Without FC the descriptor is the whole matrix, as the paper's ablation rows.
    torch.testing.assert_close(Head(5, None)(mat), torch.nn.functional.normalize(mat.reshape(2, 25), dim=1))


def test_matrix_functions_have_exact_finite_gradients_even_at_repeated_eigenvalues():
    # Rank 3 plus a ridge: the eigenvalue 0.2 comes twice; eigh's own backward is wrong here.
    a = torch.randn(2, 5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    spd = (a @ a.transpose(-1, -2) / 3 + 0.2 * torch.eye(5, dtype=torch.float64)).requires_grad_()
    for stage in (LogEuclidean(eps=1e-3), MatrixPower(0.5)):
        assert torch.autograd.gradcheck(lambda m: stage(0.5 * (m + m.transpose(-1, -2))), (spd,), eps=1e-6, atol=1e-5)
    # A cloud whose features leave directions empty: F-bar has a repeated eigenvalue (here 0,
    # three times), where eigh's own backward divides by zero gaps and returns NaN.
    f = torch.zeros(4, 5, dtype=torch.float64)
    f[:, 0], f[:, 1] = torch.tensor([1.0, 2.0, 0.5, 1.0]), torch.tensor([0.3, -0.2, 0.1, 0.4])
    f.requires_grad_()
    mat = SecondOrderAveragePooling()(f, torch.zeros(4, dtype=torch.long), 1)
    weights = torch.arange(25, dtype=torch.float64).reshape(1, 5, 5)
    (LogEuclidean(eps=1e-2)(mat) * weights).sum().backward()
    assert torch.isfinite(f.grad).all()
