"""PatchWrapper: the model contract, input and output forms, batching, and bad input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from patchwrap import InputConstraints, Intrinsics, PatchWrapper
from patchwrap.synthetic import DistanceOracle, render_scene

SIZE = (120, 360)
K = np.array([[200.0, 0.0, 179.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]])


def constant_model(images, K_patch):
    return torch.full((images.shape[0], images.shape[2], images.shape[3]), 7.0)


@pytest.fixture(scope="module")
def scene():
    return render_scene(SIZE, K)


def test_numpy_in_numpy_out():
    img = (np.random.default_rng(0).random((*SIZE, 3)) * 255).astype(np.uint8)
    pred = PatchWrapper(constant_model, patch_size=(96, 144)).predict(img, K)
    assert isinstance(pred.depth, np.ndarray) and pred.depth.dtype == np.float32
    assert pred.depth.shape == SIZE and pred.valid.shape == SIZE
    assert np.allclose(pred.depth[pred.valid], 7.0 / 1.0, rtol=0.2)  # z = z'/r_z, r_z <= 1 off-centre
    assert np.all(pred.depth[~pred.valid] == 0)
    assert pred.coverage.max() >= 2


def test_torch_batch_with_per_image_K(scene):
    image, z_true = scene
    K2 = Intrinsics.from_matrix(K).scaled(1.0).numpy().copy()
    K2[0, 0] = K2[1, 1] = 230.0
    batch = torch.stack([image, image])
    wrapper = PatchWrapper(DistanceOracle(), patch_size=(96, 144))
    pred = wrapper.predict(batch, torch.as_tensor(np.stack([K, K2])))
    assert pred.depth.shape == (2, *SIZE) and isinstance(pred.depth, torch.Tensor)
    assert isinstance(pred.layout, list) and len(pred.layout) == 2
    single = wrapper.predict(image, K)
    assert torch.allclose(pred.depth[0], single.depth)
    v = single.valid
    rel = ((single.depth[v] - z_true.float()[v]).abs() / z_true.float()[v])
    assert rel.median() < 3e-3


def test_one_argument_callable_gets_images_only():
    seen = {}

    def images_only(x):
        seen["shape"] = tuple(x.shape)
        return torch.ones(x.shape[0], 1, x.shape[2], x.shape[3]) * 3.0

    pred = PatchWrapper(images_only, patch_size=(96, 144)).predict(torch.rand(3, *SIZE), K)
    assert seen["shape"][1:] == (3, 96, 144)
    assert float(pred.depth[pred.valid].min()) > 2.0


def test_model_receives_patch_K_and_float_images_in_unit_range():
    seen = {}

    def model(x, Kp):
        seen["x"], seen["K"] = x, Kp
        return torch.ones(x.shape[0], x.shape[2], x.shape[3])

    wrapper = PatchWrapper(model, patch_size=(96, 144))
    wrapper.predict(np.full((*SIZE, 3), 255, np.uint8), K)
    assert seen["x"].dtype == torch.float32 and float(seen["x"].max()) == 1.0
    layout = wrapper.plan(SIZE, K)
    assert torch.allclose(seen["K"], layout.K_patches(dtype=torch.float32)[: seen["K"].shape[0]])


def test_train_mode_is_restored_and_no_grad():
    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 1, 1)
            self.modes = []

        def forward(self, x, Kp):
            self.modes.append((self.training, torch.is_grad_enabled()))
            return torch.nn.functional.softplus(self.conv(x)) + 1

    net = Net().train()
    PatchWrapper(net, patch_size=(96, 144)).predict(torch.rand(3, *SIZE), K)
    assert net.training
    assert set(net.modes) == {(False, False)}


def test_batches_of_at_most_batch_size():
    sizes = []

    def model(x, Kp):
        sizes.append(x.shape[0])
        return torch.ones(x.shape[0], x.shape[2], x.shape[3])

    wrapper = PatchWrapper(model, patch_size=(64, 96), num_patches=7, batch_size=3)
    wrapper.predict(torch.rand(2, 3, *SIZE), K)
    assert sizes == [3, 3, 3, 3, 2]


def test_dict_output_with_confidence():
    def model(x, Kp):
        b, _, h, w = x.shape
        depth = torch.arange(1, b + 1, dtype=torch.float32).view(b, 1, 1).expand(b, h, w) * 5.0
        conf = torch.ones(b, 1, h, w)
        conf[0] = 0.0  # the first patch never counts
        return {"depth": depth, "confidence": conf}

    pred = PatchWrapper(model, patch_size=(96, 144), num_patches=3).predict(torch.rand(3, *SIZE), K)
    left = pred.layout.patches[0]
    x, y = int(left.footprint()[:, 0].min()) + 2, int(round(left.center[1]))
    assert not pred.valid[y, x]  # only the zero-confidence patch reaches there


def test_layout_cache():
    wrapper = PatchWrapper(constant_model, patch_size=(96, 144))
    assert wrapper.plan(SIZE, K) is wrapper.plan(SIZE, K.copy())
    K3 = K.copy()
    K3[0, 0] = 210.0
    assert wrapper.plan(SIZE, K3) is not wrapper.plan(SIZE, K)


def test_invalid_depth_raises_or_masks():
    def bad(x, Kp):
        d = torch.ones(x.shape[0], x.shape[2], x.shape[3])
        d[:, :10] = float("nan")
        d[:, 10:20] = -1.0
        return d

    with pytest.raises(ValueError, match="non-finite or non-positive"):
        PatchWrapper(bad, patch_size=(96, 144)).predict(torch.rand(3, *SIZE), K)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pred = PatchWrapper(bad, patch_size=(96, 144), invalid_depth="mask").predict(torch.rand(3, *SIZE), K)
    assert any("masking" in str(w.message) for w in caught)
    assert torch.isfinite(pred.depth).all() and (pred.depth[pred.valid] > 0).all()


def test_full_method_pads_to_stride_and_crops_back():
    seen = {}

    def model(x, Kp):
        seen["shape"] = tuple(x.shape[-2:])
        return torch.full((x.shape[0], x.shape[2], x.shape[3]), 4.0)

    pred = PatchWrapper(model, method="full", constraints=InputConstraints(stride=32)).predict(torch.rand(3, *SIZE), K)
    assert seen["shape"] == (128, 384)
    assert pred.valid.all() and torch.allclose(pred.depth, torch.full(SIZE, 4.0))


def _float64_merge(patch_depths: np.ndarray, layout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DESIGN.md "Merge" in float64 numpy, independent of patchwrap.merging.merge: depth, valid, spread (H, W)."""
    H_img, W_img = layout.image_size
    h, w = layout.patch_size
    xs, ys = np.meshgrid(np.arange(W_img, dtype=np.float64), np.arange(H_img, dtype=np.float64))
    pts = np.stack([xs, ys, np.ones_like(xs)], -1)
    lws, zs = [], []
    for d, p in zip(patch_depths, layout.patches):
        q = pts @ p.H.T
        r_z = q[..., 2]
        u, v = q[..., 0] / r_z, q[..., 1] / r_z
        ok = (r_z > 0) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
        zp = d[np.clip(np.floor(v + 0.5), 0, h - 1).astype(int), np.clip(np.floor(u + 0.5), 0, w - 1).astype(int)]
        ok &= zp > 0
        lws.append(np.where(ok, -((u - (w - 1) / 2) ** 2 + (v - (h - 1) / 2) ** 2) / (w + h), -np.inf))
        zs.append(np.where(ok, zp / r_z, 0.0))
    lw, z = np.stack(lws), np.stack(zs)
    valid = np.isfinite(lw).any(0)
    e = np.exp(lw - np.where(valid, lw.max(0), 0.0))
    s0 = np.where(valid, e.sum(0), 1.0)
    mean = (e * z).sum(0) / s0
    spread = np.sqrt(np.clip((e * (z - mean) ** 2).sum(0) / s0, 0, None))
    return np.where(valid, mean, 0.0), valid, spread


def test_bfloat16_autocast_merges_in_float32():
    """The model runs under bfloat16 autocast (its depths are bfloat16 values, 0.125 m apart near 30 m), but
    the merge accumulates in float32: it matches a float64 merge of the same patch depths to ~1e-6 m, where
    a bfloat16 merge (z'/r_z, weights and sums rounded to 8 bits) is off by several centimetres."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 1, 3, padding=1), torch.nn.Softplus())
    seen = []

    def model(x):
        d = net(x) + 30.07
        seen.append(d.detach())
        return d

    pred = PatchWrapper(model, patch_size=(96, 144), dtype=torch.bfloat16).predict(torch.rand(3, *SIZE), K)
    assert pred.depth.dtype == torch.float32 and pred.spread.dtype == torch.float32
    assert all(d.dtype == torch.bfloat16 for d in seen)  # autocast really ran the model in bfloat16
    patch_depths = torch.cat(seen)[:, 0].double().numpy()
    assert patch_depths.shape[0] == len(pred.layout) >= 3
    depth, valid, spread = _float64_merge(patch_depths, pred.layout)
    np.testing.assert_array_equal(pred.valid.numpy(), valid)
    assert valid.mean() > 0.8 and int(pred.coverage.max()) >= 2
    err = np.abs(pred.depth.double().numpy() - depth)[valid].max()
    assert err < 1e-4, f"merged depth is {err:.3g} m off a float64 merge: not a float32 accumulation"
    spread_err = np.abs(pred.spread.double().numpy() - spread)[valid].max()
    assert spread_err < 2e-3, f"spread is {spread_err:.3g} m off a float64 merge"


# ---- bad input: ValueError / TypeError naming the argument ------------------------------------

@pytest.mark.parametrize("image,match,exc", [
    (np.zeros((*SIZE,), np.uint8), "image", ValueError),
    (np.zeros((*SIZE, 4), np.uint8), r"\(H, W, 3\)", ValueError),
    (torch.zeros(4, *SIZE), r"\(3, H, W\)", ValueError),
    (torch.zeros(1, 1, 3, *SIZE), "image", ValueError),
    ([[0, 1]], "image must be", TypeError),
    (torch.zeros(3, *SIZE, dtype=torch.int32), "uint8 or floating", TypeError),
    (torch.full((3, *SIZE), float("nan")), "non-finite", ValueError),
    (torch.full((3, *SIZE), 255.0), r"\[0, 1\]", ValueError),
])
def test_bad_image(image, match, exc):
    with pytest.raises(exc, match=match):
        PatchWrapper(constant_model, patch_size=(96, 144)).predict(image, K)


@pytest.mark.parametrize("bad_K,match", [
    (np.eye(4), "3x3"),
    (np.array([[np.nan, 0, 1], [0, 1, 1], [0, 0, 1]]), "finite"),
    (np.array([[-100.0, 0, 1], [0, 100, 1], [0, 0, 1]]), "> 0"),
    (np.array([[100.0, 5, 1], [0, 100, 1], [0, 0, 1]]), "skew"),
    ("K", "K must be"),
    (np.stack([K, K, K]), "3 cameras but the image batch holds 2"),
])
def test_bad_K(bad_K, match):
    with pytest.raises((ValueError, TypeError), match=match):
        PatchWrapper(constant_model, patch_size=(96, 144)).predict(torch.rand(2, 3, *SIZE), bad_K)


def test_no_admissible_layout_for_the_image():
    with pytest.raises(ValueError, match="no admissible footprint"):
        PatchWrapper(constant_model, patch_size=(200, 300)).predict(torch.rand(3, *SIZE), K)


@pytest.mark.parametrize("kwargs,match", [
    (dict(method="tiles"), "method"),
    (dict(weight="triangle"), "weight"),
    (dict(rotation="roll"), "rotation"),
    (dict(batch_size=0), "batch_size"),
    (dict(patch_size=(100, 150), constraints=InputConstraints(stride=32)), "stride 32"),
    (dict(method="crop", focal=300.0), "focal"),
    (dict(invalid_depth="ignore"), "invalid_depth"),
])
def test_bad_settings_refused_when_built(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PatchWrapper(constant_model, **kwargs)


def test_model_not_callable():
    with pytest.raises(TypeError, match="model must be callable"):
        PatchWrapper(42)


@pytest.mark.parametrize("out,match", [
    (lambda b, h, w: torch.ones(b, h + 1, w), "model depth must be"),
    (lambda b, h, w: torch.ones(b, 2, h, w), "model depth must be"),
    (lambda b, h, w: np.ones((b, h, w)), "must return a tensor"),
    (lambda b, h, w: {"disparity": torch.ones(b, h, w)}, "without 'depth'"),
])
def test_bad_model_output(out, match):
    def model(x, Kp):
        return out(x.shape[0], x.shape[2], x.shape[3])

    with pytest.raises((ValueError, TypeError), match=match):
        PatchWrapper(model, patch_size=(96, 144)).predict(torch.rand(3, *SIZE), K)


def test_K_of_another_image_size_is_refused_for_every_method():
    img = np.zeros((10, 10, 3), np.uint8)
    for method in ("warp", "crop", "full"):
        with pytest.raises(ValueError, match=r"K does not match an image of 10 x 10 .*cx = 179\.5 lies outside"):
            PatchWrapper(constant_model, method=method).predict(img, K)


def test_batch_size_auto_keeps_calls_under_the_pixel_budget():
    from patchwrap.run import DEFAULT_BATCH_PIXELS, batch_patches

    assert PatchWrapper(constant_model).settings.batch_size == "auto"
    assert batch_patches("auto", (616, 1064)) == DEFAULT_BATCH_PIXELS // (616 * 1064) == 3
    assert batch_patches("auto", (4000, 4000)) == 1 and batch_patches(5, (4000, 4000)) == 5
    sizes = []

    def model(images, K_patch):
        sizes.append(images.shape[0])
        return constant_model(images, K_patch)

    img = np.zeros((*SIZE, 3), np.uint8)
    PatchWrapper(model, patch_size=(96, 144), num_patches=4).predict(img, K)
    assert sizes == [4]  # 4 x 96x144 is far under 2 Mpx: one call
    with pytest.raises(ValueError, match="batch_size"):
        PatchWrapper(constant_model, batch_size=0)


def test_warnings_come_once_and_point_at_the_callers_line():
    def holes(images, K_patch):
        d = constant_model(images, K_patch)
        d[:, 0, 0] = float("nan")
        return d

    img = np.zeros((*SIZE, 3), np.uint8)
    small = np.zeros((100, 300, 3), np.uint8)
    K_small = Intrinsics.from_matrix(K).scaled(300 / 360).numpy()
    c = InputConstraints(render_focal=400.0)
    wrapper = PatchWrapper(holes, constraints=c, method="crop", patch_size=(96, 144), invalid_depth="mask")
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        for image, cam in ((img, K), (small, K_small), (img, K)):
            wrapper.predict(image, cam)
    messages = [str(w.message) for w in record]
    assert sum("crop patches keep the image focal" in m for m in messages) == 1, messages
    assert sum(m.startswith("masking") for m in messages) == 1, messages
    assert len(record) == 2 and all(w.filename == __file__ for w in record)
    assert wrapper.masked_pixels >= 3


def test_default_pixel_bound_warns_once_at_the_caller():
    K_big = np.array([[1500.0, 0, 1499.5], [0, 1500.0, 1499.5], [0, 0, 1]])
    wrapper = PatchWrapper(constant_model)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        wrapper.plan((3000, 3000), K_big)
        wrapper.plan((3000, 2990), K_big)
    assert len(record) == 1 and "at most 500,000 pixels" in str(record[0].message)
    assert record[0].filename == __file__


def test_invalid_depth_advice_names_a_reachable_option():
    def nan_model(images, K_patch):
        return torch.full((images.shape[0], images.shape[2], images.shape[3]), float("nan"))

    with pytest.raises(ValueError, match="from Python, build the PatchWrapper with invalid_depth='mask'"):
        PatchWrapper(nan_model, patch_size=(96, 144)).predict(np.zeros((*SIZE, 3), np.uint8), K)


def test_a_list_of_images_of_any_sizes_goes_through_one_pipeline():
    """Images of different sizes, one camera each (a pinhole K and a fisheye), share model calls where their patch
    sizes agree, and each result equals the image predicted alone."""
    from patchwrap.cameras import Fisheye

    calls = []

    def model(images, K):
        calls.append(images.shape[0])
        column = torch.arange(images.shape[-1], dtype=images.dtype) / images.shape[-1]
        return 1.0 + 5.0 * images[:, 0] + 0.1 * column

    fisheye = Fisheye(fx=180.0, fy=180.0, cx=255.5, cy=191.5, width=512, height=384, max_angle=np.deg2rad(95))
    K_small = np.array([[300.0, 0.0, 319.5], [0.0, 300.0, 239.5], [0.0, 0.0, 1.0]])
    g = torch.Generator().manual_seed(0)
    images = [torch.rand((3, 375, 1242), generator=g), torch.rand((3, 480, 640), generator=g),
              (np.random.default_rng(1).random((384, 512, 3)) * 255).astype(np.uint8)]
    K_kitti = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
    cameras = [K_kitti, K_small, fisheye]
    wrapper = PatchWrapper(model, constraints=InputConstraints(), patch_size=(160, 224), batch_size=64)
    together = wrapper.predict(images, cameras)
    shared_calls = list(calls)
    assert isinstance(together, list) and len(together) == 3
    total = sum(len(p.layout) for p in together)
    assert shared_calls == [total] if total <= 64 else len(shared_calls) < 3
    calls.clear()
    for image, camera, joint in zip(images, cameras, together):
        alone = wrapper.predict(image, camera)
        assert type(alone.depth) is type(joint.depth) and alone.depth_kind == joint.depth_kind
        np.testing.assert_array_equal(np.asarray(alone.depth), np.asarray(joint.depth))
        np.testing.assert_array_equal(np.asarray(alone.coverage), np.asarray(joint.coverage))
    assert [p.depth_kind for p in together] == ["z", "z", "distance"]
    assert len(calls) == 3  # alone: one call per image
    with pytest.raises(ValueError, match="a list of 3 cameras"):
        wrapper.predict(images, cameras[:2])
    with pytest.raises(ValueError, match="empty list"):
        wrapper.predict([], cameras)
