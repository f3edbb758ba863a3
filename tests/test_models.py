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
    with pytest.raises(DatasetError, match="refused: it holds print"):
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


def _turn(points: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return (points[:, :3] @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])).astype(np.float32)


def _symmetric_fixed_block(points: np.ndarray, in_row_frame: bool = False) -> np.ndarray:
    """The fixed block of F-bar as the model pools it: the cloud in its row frame with its
    half-turned copy."""
    from pr_model.models.row_frame import row_frame_features, to_row_frame

    rf = np.asarray(points, np.float32) if in_row_frame else to_row_frame(points)
    both = np.concatenate([row_frame_features(rf * np.array([sign, sign, 1.0], np.float32), 40.0, (-1.5, 3.5))
                           for sign in (1.0, -1.0)]).astype(np.float64)
    return both.T @ both / len(both)


def test_row_frame_features_follow_the_row_and_pool_the_same_for_any_turn_about_z():
    from pr_model.models.row_frame import AXIS_BINS, WIDTH, row_frame_features, to_row_frame

    # Two rows of trunks, 6 m either side of the sensor, 60 m long: the row frame's x runs along them.
    x = np.arange(-30.0, 30.0, 0.5)
    rows = np.concatenate([np.stack([x, np.full_like(x, side), np.zeros_like(x)], 1) for side in (-6.0, 6.0)])
    f = row_frame_features(to_row_frame(_turn(rows, 0.7)), 40.0, (-1.5, 3.5))
    assert f.shape == (len(rows), WIDTH)
    # No float32 subnormals (the far tails of the bumps): pooling those is tens of times slower.
    assert np.all((f == 0) | (np.abs(f) >= np.finfo(np.float32).tiny))
    # Every point's y bump peaks at the centre nearest +-6 m, whatever the cloud's heading.
    centres = np.linspace(-40, 40, AXIS_BINS)
    nearest = {int(np.argmin(np.abs(centres - 6.0))), int(np.argmin(np.abs(centres + 6.0)))}
    assert set(np.argmax(f[:, AXIS_BINS : 2 * AXIS_BINS], axis=1).tolist()) == nearest
    # A cloud that is not symmetric (a shed at one end, on one side): pooled with its half-turned
    # copy, the fixed block is the same at any heading, a revisit the other way included.
    shed = np.stack(np.meshgrid(np.linspace(20, 24, 9), np.linspace(3, 8, 9), np.linspace(0, 2.5, 6)), -1).reshape(-1, 3)
    scene = np.concatenate([rows, shed]).astype(np.float32)
    block = _symmetric_fixed_block(scene)
    for yaw in (0.3, np.pi / 2, np.pi, 4.0):
        np.testing.assert_allclose(_symmetric_fixed_block(_turn(scene, yaw)), block, atol=1e-7)
    # The mirror image (the shed on the other side: the row on the far side of the site) is not a
    # turn, and stays apart.
    mirror = scene * np.array([1.0, -1.0, 1.0], np.float32)
    assert np.abs(_symmetric_fixed_block(mirror) - block).max() > 0.01


def test_positional_descriptor_is_the_same_for_any_turn_about_z_learned_features_included():
    # In the row frame with its half-turned copy, the backbone sees the same clouds at any
    # heading: a revisit the other way needs no learned rotation invariance.
    torch.manual_seed(0)
    model = build_model("spvsoap3d", **TINY, positional=True).eval()
    plain = build_model("spvsoap3d", **TINY).eval()
    scene = cloud(3)
    for net, invariant in ((model, True), (plain, False)):
        ref = net.describe(scene)
        gaps = [np.abs(net.describe(np.concatenate([_turn(scene, yaw), scene[:, 3:]], 1)) - ref).max()
                for yaw in (np.pi, 0.3, 2.0)]
        assert (max(gaps) < 1e-3) == invariant, gaps


def test_positional_features_are_pooled_beside_the_learned_ones(tmp_path):
    torch.manual_seed(0)
    model = build_model("spvsoap3d", **TINY, positional=True, fc=False, log=False, pn=False).eval()
    assert model.descriptor_dim == (16 + 64) ** 2
    item = model.preprocess(cloud(0))
    with torch.no_grad():
        pooled = model._pooled(model.collate([item]))[0].numpy()
    # One item is two clouds, the cloud in its row frame and that turned by 180 degrees.
    first, turned = (np.sort(part[1][:, :2].numpy(), axis=0) for part in item)
    np.testing.assert_array_equal(first, np.sort(-turned, axis=0))
    rep = item[0][1][:, :3].numpy().astype(np.float64) * model.xyz_scale
    # The lower-right block is the fixed features' own mean outer product, the cloud pooled with
    # its half-turned copy, whatever the network has learned.
    np.testing.assert_allclose(pooled[16:, 16:], _symmetric_fixed_block(rep, in_row_frame=True), rtol=1e-4, atol=1e-6)
    path = tmp_path / "positional.pt"
    save_checkpoint(path, model, epoch=1)
    again = load_model(path)
    assert again.positional_width == 64 and again.config["pos_heights"] == [-1.5, 3.5]
    np.testing.assert_allclose(again.describe(cloud(1)), model.describe(cloud(1)), atol=1e-6)
    with pytest.raises((PRModelError, ValueError), match="pos_heights"):
        build_model("spvsoap3d", **TINY, positional=True, pos_heights=(2.0, 1.0))
