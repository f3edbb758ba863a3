"""SPVCNN backbone: the paper's widths, one feature per voxel, batch-independent, trainable on CPU."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pr_model.models.spvcnn import SPVCNN, spvcnn_channels, voxelise_clouds
from pr_model.sparse import SparseTensor


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def small_orchard(seed: int, n: int = 2500) -> np.ndarray:
    """(n, 4) x, y, z, intensity: ground plus a row of canopies over about 12 x 6 x 3 m."""
    rng = np.random.default_rng(seed)
    n_ground = n // 2
    ground = np.column_stack([rng.uniform(0, 12, n_ground), rng.uniform(0, 6, n_ground), rng.normal(0, 0.02, n_ground)])
    centres = np.column_stack([np.arange(1, 12, 2.0), np.full(6, 3.0), np.full(6, 2.0)])
    v = rng.normal(size=(n - n_ground, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    canopy = centres[rng.integers(0, len(centres), n - n_ground)] + 0.8 * v
    xyz = np.concatenate([ground, canopy])
    return np.column_stack([xyz, rng.uniform(0, 1, n)]).astype(np.float32)


@pytest.fixture(scope="module")
def clouds():
    return [small_orchard(0), small_orchard(1, n=1800)]


def test_channel_widths_at_cr_064_are_the_papers():
    assert spvcnn_channels(0.64) == [20, 20, 40, 81, 163, 163, 81, 61, 61]
    net = SPVCNN()
    assert net.stem[0].conv.weight.shape == (27, 4, 20)
    assert net.stem[1].conv.weight.shape == (27, 20, 20)
    assert net.stage1[0].conv.weight.shape == (8, 20, 20)  # k2/s2
    assert net.stage4[0].conv.weight.shape == (8, 81, 81)
    assert net.stage4[1].conv1.weight.shape == (27, 81, 163)
    assert net.up1.up.conv.weight.shape == (8, 163, 163) and net.up1.up.conv.transposed
    assert net.up1.blocks[0].conv1.weight.shape == (27, 163 + 81, 163)  # concat with the stride-8 skip
    assert net.up4.blocks[0].conv1.weight.shape == (27, 61 + 20, 61)
    assert [tuple(m[0].weight.shape) for m in net.point_transforms] == [(163, 20), (81, 163), (61, 81)]
    assert net.head.weight.shape == (16, 61) and net.head.bias is not None
    assert net.dropout.p == 0.3


def test_output_is_one_feature_row_per_input_voxel_with_its_cloud_index(clouds):
    x = voxelise_clouds(clouds)
    net = SPVCNN().eval()
    with torch.no_grad():
        feats, batch = net(x)
    assert feats.shape == (len(x), 16) and feats.dtype == torch.float32
    assert torch.equal(batch, x.batch)
    assert torch.isfinite(feats).all()
    assert sorted(x.cache.coords) == [1, 2, 4, 8, 16]  # the encoder reached tensor stride 16


def test_a_clouds_features_do_not_depend_on_the_rest_of_the_batch(clouds):
    torch.manual_seed(0)
    net = SPVCNN().eval()
    with torch.no_grad():
        alone, _ = net(voxelise_clouds([clouds[0]]))
        feats, batch = net(voxelise_clouds([clouds[1], clouds[0]]))
    torch.testing.assert_close(feats[batch == 1], alone, atol=1e-5, rtol=1e-4)


def test_eval_forward_is_deterministic(clouds):
    net = SPVCNN().eval()
    with torch.no_grad():
        a, _ = net(voxelise_clouds(clouds))
        b, _ = net(voxelise_clouds(clouds))
    assert torch.equal(a, b)


def test_shifting_a_cloud_by_a_multiple_of_the_coarsest_stride_changes_nothing(clouds):
    x = voxelise_clouds([clouds[0]])
    shifted = SparseTensor(x.coords + torch.tensor([0, 32, -16, 48]), x.feats)
    net = SPVCNN().eval()
    with torch.no_grad():
        torch.testing.assert_close(net(x)[0], net(shifted)[0])


def test_a_training_step_on_cpu_updates_every_layer(clouds):
    torch.manual_seed(0)
    net = SPVCNN().train()
    before = {n: p.detach().clone() for n, p in net.named_parameters()}
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    feats, batch = net(voxelise_clouds(clouds))
    # a per-cloud second-order pooling, as SPVSoAP3D's stage 2, and a loss pulling the clouds apart
    pooled = torch.stack([(f.T @ f) / len(f) for f in (feats[batch == b] for b in range(2))])
    loss = -(pooled[0] - pooled[1]).pow(2).mean()
    loss.backward()
    for n, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), n
    opt.step()
    unchanged = [n for n, p in net.named_parameters() if torch.equal(p, before[n])]
    assert not unchanged


def test_bfloat16_autocast_on_cpu_stays_close_to_float32(clouds):
    x = voxelise_clouds([clouds[1]])
    net = SPVCNN().eval()
    with torch.no_grad():
        ref, _ = net(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low, _ = net(voxelise_clouds([clouds[1]]))
    assert (low.float() - ref).norm() / ref.norm() < 0.03


def test_other_channel_ratios_build_and_run(clouds):
    x = voxelise_clouds([clouds[1]])
    for cr, widths in ((1.0, [32, 32, 64, 128, 256, 256, 128, 96, 96]), (0.32, [10, 10, 20, 40, 81, 81, 40, 30, 30])):
        net = SPVCNN(cr=cr, out_channels=8).eval()
        assert net.channels == widths
        with torch.no_grad():
            assert net(x)[0].shape == (len(x), 8)


def test_input_must_be_at_stride_one(clouds):
    x = voxelise_clouds([clouds[1]])
    with pytest.raises(ValueError, match="stride 1"):
        SPVCNN()(SparseTensor(x.coords * 2, x.feats, stride=2))
