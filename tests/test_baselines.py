"""The paper's baselines: PointNetVLAD, OverlapTransformer (on a BEV image) and Scan Context.

Learned models are built small here (few points, narrow layers) so the suite runs in seconds on
a CPU; the properties tested do not depend on the widths.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pr_model.models.netvlad import NetVLAD
from pr_model.models.overlap_transformer import OverlapTransformer, bev_image
from pr_model.models.pointnetvlad import PointNetVLAD
from pr_model.models.scancontext import ScanContext


def orchard_scene(seed: int, trees: int = 30, spread: float = 30.0) -> np.ndarray:
    """(N, 4) synthetic scan in the sensor frame: flat ground 1.5 m below the sensor and trees
    (blobs of points up to 1-4 m high) at random places."""
    rng = np.random.default_rng(seed)
    parts = [np.c_[rng.uniform(-40, 40, (3000, 2)), rng.normal(-1.5, 0.03, 3000)]]
    for xy in rng.uniform(-spread, spread, (trees, 2)):
        top = rng.uniform(1.0, 4.0)
        parts.append(np.c_[xy + rng.normal(0, 0.5, (120, 2)), rng.uniform(-1.5, top, 120)])
    xyz = np.concatenate(parts)
    return np.c_[xyz, rng.uniform(0, 100, len(xyz))].astype(np.float32)


def rotate_z(cloud: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    out = cloud.copy()
    out[:, :2] = cloud[:, :2] @ np.array([[c, -s], [s, c]], np.float32).T
    return out


def small_pointnetvlad() -> PointNetVLAD:
    return PointNetVLAD(num_points=128, clusters=8, feature_dim=128)


def small_overlap_transformer() -> OverlapTransformer:
    return OverlapTransformer(
        image_size=64, column_channels=(8, 16, 16, 32, 32, 32, 32), d_model=32, heads=4,
        feedforward_dim=64, local_dim=64, clusters=8,
    )


LEARNED = {"pointnetvlad": small_pointnetvlad, "overlap_transformer": small_overlap_transformer}
ALL = {**LEARNED, "scancontext": ScanContext}


@pytest.fixture(scope="module")
def scenes() -> list[np.ndarray]:
    return [orchard_scene(seed) for seed in range(4)]


def built(name: str):
    torch.manual_seed(0)
    return ALL[name]().eval()


# -- every model ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", ALL)
def test_descriptor_has_the_documented_shape(name, scenes):
    model = built(name)
    d = model.describe_batch(scenes[:3])
    assert d.shape == (3, model.descriptor_dim) and d.dtype == np.float32
    assert model.descriptor_dim == (1200 if name == "scancontext" else 256)
    if name in LEARNED:
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize("name", ALL)
def test_descriptor_does_not_depend_on_the_rest_of_the_batch(name, scenes):
    model = built(name)
    alone = model.describe(scenes[0])
    in_batch = model.describe_batch([scenes[1], scenes[0], scenes[2]])[1]
    np.testing.assert_allclose(in_batch, alone, atol=1e-5)


@pytest.mark.parametrize("name", ALL)
def test_descriptor_is_deterministic_at_test_time(name, scenes):
    model = built(name)
    first = model.describe(scenes[0])
    model.train()  # describe must switch to eval itself
    np.testing.assert_array_equal(model.describe(scenes[0]), first)
    assert model.training, "describe restores the training flag"


@pytest.mark.parametrize("name", ALL)
def test_a_cloud_smaller_than_the_sample_size_gets_a_defined_descriptor(name, scenes):
    model = built(name)
    tiny = scenes[0][:100]
    d = model.describe(tiny)
    assert np.isfinite(d).all()
    np.testing.assert_array_equal(model.describe(tiny), d)


@pytest.mark.parametrize("name", ALL)
@pytest.mark.parametrize("cloud", [np.zeros((0, 4)), np.full((5, 3), np.nan)], ids=["empty", "all-nan"])
def test_an_empty_cloud_is_a_clear_error(name, cloud):
    with pytest.raises(ValueError, match="empty cloud"):
        built(name).describe(cloud)


@pytest.mark.parametrize("name", ALL)
def test_nan_points_are_dropped(name, scenes):
    model = built(name)
    dirty = np.concatenate([scenes[0], np.full((7, 4), np.nan, np.float32)])
    dirty[3, 0] = np.inf
    np.testing.assert_allclose(model.describe(dirty), model.describe(np.delete(scenes[0], 3, axis=0)), atol=1e-6)


@pytest.mark.parametrize("name", LEARNED)
def test_one_training_step_lowers_a_triplet_loss(name, scenes):
    """A revisit (same scene, rotated 10 degrees, 2 cm noise) moves closer than another place
    after one gradient step: gradients reach the parameters and point downhill.

    The step has a fixed length (1e-3 in parameter space) rather than a fixed learning rate:
    in training mode PointNetVLAD's batch-normalised projection makes the loss very steep on a
    batch of six similar clouds, so any fixed rate is either too small for one model or too
    large for the other."""
    model = built(name).train()
    rng = np.random.default_rng(1)
    anchors = scenes[:2]
    positives = [rotate_z(c, np.deg2rad(10)) + rng.normal(0, 0.02, c.shape).astype(np.float32) for c in anchors]
    negatives = scenes[2:4]
    batch = model.collate([model.preprocess(c, train=True, rng=np.random.default_rng(i))
                           for i, c in enumerate(anchors + positives + negatives)])

    def loss() -> torch.Tensor:
        a, p, n = model(batch).split(2)
        return torch.relu((a - p).norm(dim=1) - (a - n).norm(dim=1) + 0.5).mean()

    before = loss()
    assert before.item() > 0
    before.backward()
    params = [p for p in model.parameters() if p.grad is not None]
    assert len(params) == len(list(model.parameters())), "every parameter gets a gradient"
    grad_norm = torch.sqrt(sum((p.grad**2).sum() for p in params))
    optimiser = torch.optim.SGD(params, lr=1e-3 / grad_norm.item())
    optimiser.step()
    assert loss().item() < before.item()


# -- PointNetVLAD --------------------------------------------------------------------------
@pytest.mark.parametrize("train", [False, True])
def test_pointnetvlad_samples_without_replacement_unless_the_cloud_is_too_small(train):
    model = PointNetVLAD(num_points=512)
    rng = np.random.default_rng(0)
    cloud = np.c_[np.arange(2000.0), np.zeros((2000, 2))]  # x tells the points apart
    big = model.preprocess(cloud, train=train, rng=rng)[:, 0].numpy() * model.scale
    assert len(big) == 512 and len(np.unique(big)) == 512
    small = model.preprocess(cloud[:100], train=train, rng=rng)[:, 0].numpy() * model.scale
    assert len(small) == 512 and set(np.rint(small).astype(int)) == set(range(100)), "every point kept"


def test_pointnetvlad_training_draws_vary_and_test_draws_do_not(scenes):
    model = PointNetVLAD(num_points=512)
    a = model.preprocess(scenes[0], train=True, rng=np.random.default_rng(1))
    b = model.preprocess(scenes[0], train=True, rng=np.random.default_rng(2))
    assert not torch.equal(a, b)
    assert torch.equal(model.preprocess(scenes[0]), model.preprocess(scenes[0]))
    scale = model.config["scale"]
    assert a.shape == (512, 3) and a.abs().max() <= np.abs(scenes[0][:, :3]).max() / scale + 1e-6


def test_pointnetvlad_defaults_are_the_papers():
    model = PointNetVLAD()
    assert model.config["num_points"] == 10_000 and model.descriptor_dim == 256
    assert model.aggregator.clusters == 64 and model.aggregator.feature_dim == 1024
    pts = torch.randn(1, 64, 3)
    transform = model.eval().backbone.input_transform(pts)
    torch.testing.assert_close(transform, torch.eye(3)[None], msg="T-Nets start as the identity")


# -- OverlapTransformer --------------------------------------------------------------------
def test_bev_image_puts_a_point_where_documented():
    cloud = np.array([[10.0, -5.0, 1.0, 50.0], [100.0, 0.0, 0.0, 10.0]], np.float32)  # second is outside
    image = bev_image(cloud, image_size=256, bev_range=40.0, height_range=(-3.0, 5.0), density_norm=64.0,
                      intensity_scale=100.0)
    cell = 80.0 / 256
    row, col = int((-5.0 + 40) / cell), int((10.0 + 40) / cell)
    assert image.shape == (3, 256, 256)
    assert np.count_nonzero(image.sum(0)) == 1
    np.testing.assert_allclose(image[:, row, col], [0.5, np.log(2) / np.log(65), 0.5], rtol=1e-6)


def test_bev_channels_stay_in_unit_range(scenes):
    image = bev_image(scenes[0] * np.float32([1, 1, 10, 1000]))
    assert image.min() >= 0.0 and image.max() <= 1.0


def test_overlap_transformer_gives_one_feature_per_bev_column():
    model = OverlapTransformer().eval()
    with torch.no_grad():
        features = model.column_features(torch.rand(1, 3, 256, 256))
    assert features.shape == (1, 256, 1024)
    assert model.aggregator.clusters == 64 and model.descriptor_dim == 256


# -- Scan Context --------------------------------------------------------------------------
def test_scancontext_is_hand_crafted():
    model = ScanContext()
    assert not model.trainable and not list(model.parameters())
    assert model.descriptor_dim == 20 * 60


def test_scancontext_is_yaw_invariant_to_a_sector_and_not_translation_invariant(scenes):
    model = ScanContext()
    yaw = 10 * model.sector_width  # 60 degrees
    d = model.describe_batch([scenes[0], rotate_z(scenes[0], yaw), scenes[0] + np.float32([20, 0, 0, 0]), scenes[1]])
    dist = model.distance(d[:1], d)[0]
    assert dist[1] < 0.02
    assert dist[2] > 0.15 and dist[3] > 0.15
    distance, estimated_yaw = model.align(d[1], d[0])
    assert distance < 0.02 and estimated_yaw == pytest.approx(yaw, abs=1e-9)


def test_scancontext_shift_search_equals_the_explicit_loop():
    """The FFT shift search gives the original's loop: for every shift, the mean cosine of the
    columns non-empty in both, and 1 - the best of them."""
    model = ScanContext(rings=4, sectors=9)
    rng = np.random.default_rng(3)
    mats = rng.uniform(0, 3, (5, 4, 9)) * (rng.uniform(size=(5, 1, 9)) > 0.3)
    mats[4] = 0.0  # a matrix with no returns at all

    def loop(a, b):
        best = 0.0
        for s in range(9):
            sims = [ac @ bc / np.linalg.norm(ac) / np.linalg.norm(bc)
                    for ac, bc in zip(np.roll(a, s, axis=1).T, b.T) if ac.any() and bc.any()]
            best = max(best, np.mean(sims) if sims else 0.0)
        return 1.0 - best

    flat = mats.reshape(5, -1)
    expected = np.array([[loop(a, b) for b in mats] for a in mats])
    np.testing.assert_allclose(model.distance(flat, flat), expected, atol=1e-5)


def test_scancontext_rank_finds_the_revisit_first():
    model = ScanContext(num_candidates=3)
    database_clouds = [orchard_scene(seed) for seed in range(10, 20)]
    rng = np.random.default_rng(0)
    revisit = rotate_z(database_clouds[6], np.pi / 2)
    revisit = revisit[rng.uniform(size=len(revisit)) > 0.1]
    revisit[:, :3] += rng.normal(0, 0.02, (len(revisit), 3)).astype(np.float32)
    database = model.describe_batch(database_clouds)
    query = model.describe_batch([revisit])
    assert 6 in model.ring_key_candidates(query, database)[0], "the ring-key pre-filter keeps the true match"
    idx, dist = model.rank(query, database, k=2)
    assert idx.shape == (1, 2) and idx[0, 0] == 6
    assert dist[0, 0] < dist[0, 1]
    np.testing.assert_allclose(dist[0], model.distance(query, database)[0, idx[0]])


def test_scancontext_rank_with_k_beyond_the_candidates_ranks_them_all(scenes):
    model = ScanContext(num_candidates=2)
    database = model.describe_batch(scenes)
    idx, dist = model.rank(database[:1], database, k=10)
    assert idx.shape == (1, 4) and sorted(idx[0]) == [0, 1, 2, 3]
    assert idx[0, 0] == 0 and np.all(np.diff(dist[0]) >= 0)


# -- NetVLAD -------------------------------------------------------------------------------
@pytest.mark.parametrize("gating", [True, False])
def test_netvlad_assignment_sums_to_one_and_descriptor_has_unit_norm(gating):
    torch.manual_seed(0)
    vlad = NetVLAD(feature_dim=16, clusters=8, output_dim=32, gating=gating).eval()
    x = torch.randn(3, 50, 16)
    with torch.no_grad():
        a = vlad.soft_assignment(x)
        d = vlad(x)
    assert a.shape == (3, 50, 8) and (a >= 0).all()
    torch.testing.assert_close(a.sum(-1), torch.ones(3, 50))
    assert d.shape == (3, 32)
    torch.testing.assert_close(d.norm(dim=1), torch.ones(3))
    with torch.no_grad():
        torch.testing.assert_close(vlad(x[1:2]), d[1:2], msg="independent of the batch in eval mode")
