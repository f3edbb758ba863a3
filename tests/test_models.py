"""The model registry, SPVSoAP3D's ablation switches, and checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pr_model.checkpoint import load_checkpoint, load_model, save_checkpoint
from pr_model.errors import DatasetError, PRModelError
from pr_model.models import REGISTRY, build_model

TINY = dict(cr=0.16, num_points=1500)


def cloud(seed: int, n: int = 3000) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xyz = rng.normal(0, 1, (n, 3)) * [8.0, 4.0, 1.0]
    return np.concatenate([xyz, rng.uniform(0, 255, (n, 1))], 1).astype(np.float32)


def test_registry_builds_every_model_and_rejects_unknown_settings():
    assert {"spvsoap3d", "logg3d", "pointnetvlad", "overlap_transformer", "scancontext"} <= set(REGISTRY)
    with pytest.raises(PRModelError, match="no setting"):
        build_model("spvsoap3d", cr=0.32, chanel_ratio=1.0)
    with pytest.raises(PRModelError, match="unknown model"):
        build_model("minkloc")


@pytest.mark.parametrize(("flags", "dim"), [({}, 256), ({"fc": False}, 256), ({"fc": False, "log": False, "pn": False}, 256)])
def test_ablation_flags_switch_stages(flags, dim):
    model = build_model("spvsoap3d", **TINY, **flags)
    assert model.describe(cloud(0)).shape == (dim,)
    assert hasattr(model.pn, "theta") == flags.get("pn", True)


@pytest.mark.parametrize("name", ["spvsoap3d", "logg3d"])
def test_descriptor_is_unit_norm_deterministic_and_batch_independent(name):
    torch.manual_seed(0)
    model = build_model(name, **TINY)
    a, b = cloud(1), cloud(2, 5000)
    alone = model.describe(a)
    together = model.describe_batch([b, a])
    np.testing.assert_allclose(np.linalg.norm(alone), 1.0, rtol=1e-5)
    np.testing.assert_allclose(together[1], alone, atol=1e-5)
    np.testing.assert_array_equal(model.describe(a), alone)


def test_bad_clouds_give_defined_behaviour():
    model = build_model("spvsoap3d", **TINY)
    with pytest.raises(ValueError, match="empty"):
        model.describe(np.zeros((0, 4), np.float32))
    small = cloud(3, 200)  # fewer points than the sample size: all points are used
    with_nan = np.concatenate([small, np.full((5, 4), np.nan, np.float32)])
    np.testing.assert_allclose(model.describe(with_nan), model.describe(small), atol=1e-6)


def test_checkpoint_round_trip_with_weights_only(tmp_path):
    torch.manual_seed(0)
    model = build_model("spvsoap3d", **TINY, d=64)
    path = tmp_path / "m.pt"
    save_checkpoint(path, model, epoch=3, meta={"note": "test"})
    again = load_model(path)
    assert again.config == model.config and again.meta == {"note": "test"}
    np.testing.assert_allclose(again.describe(cloud(4)), model.eval().describe(cloud(4)), atol=1e-6)


def test_foreign_or_unsafe_checkpoint_is_refused(tmp_path):
    bad = tmp_path / "evil.pt"

    class Payload:
        def __reduce__(self):
            return (print, ("unpickled!",))

    torch.save({"format": 1, "model": "spvsoap3d", "state_dict": {}, "x": Payload()}, bad)
    with pytest.raises(DatasetError, match="not a loadable checkpoint"):
        load_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(DatasetError, match="not a pr_model checkpoint"):
        load_checkpoint(other)


@pytest.mark.parametrize("name", ["spvsoap3d", "logg3d"])
def test_crop_radius_ignores_what_lies_beyond_it(name):
    torch.manual_seed(0)
    model = build_model(name, **TINY, crop_radius=12.0)
    model.eval()
    near = cloud(0)
    near = near[np.hypot(near[:, 0], near[:, 1]) < 12.0]
    far = cloud(1, 2000)
    far[:, :2] += 40.0  # a shed across the headland, beyond the crop
    assert np.array_equal(model.describe(near), model.describe(np.concatenate([near, far])))
    uncropped = build_model(name, **TINY)
    uncropped.load_state_dict(model.state_dict())
    uncropped.eval()
    assert not np.allclose(uncropped.describe(near), uncropped.describe(np.concatenate([near, far])))
    with pytest.raises(ValueError, match="no point within crop_radius"):
        model.describe(far)  # nothing near the sensor: an error, not a descriptor of a stray point
    with pytest.raises((PRModelError, ValueError), match="crop_radius"):
        build_model(name, **TINY, crop_radius=0.0)


def test_range_height_features_peak_at_their_centres_and_ignore_a_turn_about_z():
    from pr_model.models.spvsoap3d import range_height_features

    # Centres: ranges 0, 40/7, ..., 40 m; heights -1.5, -1.5 + 5/7, ..., 3.5 m.
    pts = np.array([[0.0, 0.0, -1.5], [3 * 40 / 7, 0.0, 3.5], [0.0, -40.0, -1.5 + 2 * 5 / 7]], np.float32)
    f = range_height_features(pts, 40.0, (-1.5, 3.5))
    assert f.shape == (3, 16)
    assert [int(np.argmax(row[:8])) for row in f] == [0, 3, 7] and [int(np.argmax(row[8:])) for row in f] == [0, 7, 2]
    np.testing.assert_allclose(f[[0, 1, 2], [0, 3, 7]], 1.0, atol=1e-6)
    turned = pts @ np.array([[np.cos(1.0), np.sin(1.0), 0], [-np.sin(1.0), np.cos(1.0), 0], [0, 0, 1]], np.float32)
    np.testing.assert_allclose(range_height_features(turned, 40.0, (-1.5, 3.5)), f, atol=1e-5)


def test_positional_features_are_pooled_beside_the_learned_ones(tmp_path):
    torch.manual_seed(0)
    model = build_model("spvsoap3d", **TINY, positional=True, fc=False, log=False, pn=False).eval()
    assert model.descriptor_dim == (16 + 16) ** 2
    item = model.preprocess(cloud(0))
    with torch.no_grad():
        pooled = model._pooled(model.collate([item]))[0].numpy()
    phi = item[1][:, 4:].numpy().astype(np.float64)
    assert phi.shape[1] == 16
    # The lower-right block is the fixed features' own mean outer product: a radial profile of
    # heights, as Scan Context's ring key measures it, whatever the network has learned.
    np.testing.assert_allclose(pooled[16:, 16:], phi.T @ phi / len(phi), rtol=1e-4, atol=1e-7)
    path = tmp_path / "positional.pt"
    save_checkpoint(path, model, epoch=1)
    again = load_model(path)
    assert again.positional_width == 16 and again.config["pos_heights"] == [-1.5, 3.5]
    np.testing.assert_allclose(again.describe(cloud(1)), model.describe(cloud(1)), atol=1e-6)
    with pytest.raises((PRModelError, ValueError), match="pos_heights"):
        build_model("spvsoap3d", **TINY, positional=True, pos_heights=(2.0, 1.0))
