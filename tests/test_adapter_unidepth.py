"""The ``unidepth`` adapter against a stand-in that reproduces UniDepth's documented API and quirks.

The stand-in (tests/standins.py; real Conv2d/Linear layers, random weights) follows what lpiccinelli-eth/UniDepth at
8d8cfe4c7ee15297099983607febf0d4f32eb3d6 does, as read there and written anew here:
- V2 ``infer(rgb 0-255, camera=None | K | Camera)``: /255 and ImageNet normalisation inside; pads W/H into
  [0.5, 2.5] (padded side computed as ``int(H * (W / H))``, float truncation included), resizes into the
  pixel bounds and rounds sides up to x14, then undoes both on the outputs; a K tensor is wrapped in a
  camera that shares its storage and is cropped/resized in place (the caller's K is mutated); a camera
  holding a batched (B, 3, 3) K fails when its rays are built; a ``torch.cat`` of single cameras is a batch;
  returns ``depth`` (B, 1, H, W) = z of unit rays x radius, ``confidence`` (upstream: an error estimate),
  ``intrinsics`` (always the predicted ones), ``radius``, ``points``, ``rays``.
- ``encode_decode({"image": normalised, "camera": cam}, [])`` with gradients; V2 conditions on the given
  camera's rays, V1 on its predicted camera (the given one only yields target rays).
- V1 ``infer(rgbs, intrinsics)``: range guessed (/255 if max > 5), keep-aspect resize into 462x616 and pad
  with 0 in normalised space; batched K fine (cloned inside); no confidence.
The stand-in's metric scale follows the focal of the camera it conditions on (radius proportional to fx),
so a wrong K changes the depth and the tests see it.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from standins import FakeCamera, StandInUniDepth

import patchwrap.adapters.unidepth as ud
from patchwrap import PatchWrapper
from patchwrap.adapters.unidepth import IMAGENET_MEAN, IMAGENET_STD, UniDepthAdapter
from patchwrap.model.model_input import plan_model_input
from patchwrap.model.registry import get_adapter
from patchwrap.planning.plan import plan_layout
from patchwrap.synthetic import render_scene

K_KITTI = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
KITTI_SIZE = (375, 1242)
#: 0.2 Mpx, x14, W/H 2.33: a size V2 infer passes through unchanged (small, for speed)
SMALL = (294, 686)


# ------------------------------------------------------------------------------------------- helpers
def kitti_like(size, K, seed=0):
    """Image (3, H, W) float in [0, 1] quantised to uint8 levels, of the analytic scene seen by K."""
    img, _ = render_scene(size, K)
    noise = torch.rand(img.shape, generator=torch.Generator().manual_seed(seed)) * 0.3
    return (((img * 0.7 + noise).clamp(0, 1) * 255).round() / 255).float()


def infer_calls(model):
    return [c for c in model.calls if c[0] == "infer"]


@pytest.fixture(autouse=True)
def no_installed_unidepth(monkeypatch):
    """Tests choose the camera class themselves: the adapter must not pick up an installed UniDepth."""
    monkeypatch.setattr(ud, "_import_pinhole", lambda: None)


@pytest.fixture(scope="module")
def kitti_image():
    return kitti_like(KITTI_SIZE, K_KITTI)


@pytest.fixture(scope="module")
def kitti_layouts():
    """Default warp and crop layouts of the KITTI frame under the V2 constraints (planned once)."""
    c = UniDepthAdapter(StandInUniDepth()).constraints
    return {m: plan_layout(KITTI_SIZE, K_KITTI, constraints=c, method=m) for m in ("warp", "crop")}


# ----------------------------------------------------------------------------------- registry, options
def test_registered_and_default_constraints():
    assert get_adapter("unidepth") is UniDepthAdapter
    c = UniDepthAdapter(StandInUniDepth()).constraints
    assert (c.stride, c.pixel_range, c.aspect_range) == (14, (200000, 600000), (0.5, 2.5))
    assert c.camera_input and c.render_focal is None and c.canonical_focal is None and c.input_size is None
    assert c.pad_value == IMAGENET_MEAN
    assert UniDepthAdapter(StandInUniDepth(), use_camera=False).constraints.camera_input is False
    v1 = UniDepthAdapter(StandInUniDepth("v1"), version="v1").constraints
    assert v1.input_size == (462, 616) and v1.stride == 14 and v1.camera_input and v1.pad_value == IMAGENET_MEAN
    with pytest.raises(ValueError, match="version"):
        UniDepthAdapter(StandInUniDepth(), version="v3")
    with pytest.raises(TypeError, match="infer"):
        UniDepthAdapter(torch.nn.Conv2d(3, 1, 1))


def test_resolution_level_narrows_the_pixel_range():
    m = StandInUniDepth()
    m.resolution_level = 0
    c = UniDepthAdapter(m).constraints
    assert c.pixel_range == (200000, 240000)
    x = torch.rand(1, 3, 434, 1078)  # 0.47 Mpx: within the default bounds, outside level 0's
    assert UniDepthAdapter(m).infer_alters((434, 1078)) and not UniDepthAdapter(StandInUniDepth()).infer_alters((434, 1078))
    assert c.size_violations((434, 1078))
    assert UniDepthAdapter(m)(x, torch.as_tensor(K_KITTI, dtype=torch.float32)[None]).shape == (1, 434, 1078)


# ----------------------------------------------------------------------------- the official full recipe
def _recipe_image():
    """434x1078, multiples of 14, 0.47 Mpx, W/H 2.48: a KITTI frame scaled to 434 rows, centre columns."""
    s = 434 / 375
    K = K_KITTI.copy()
    K[:2, :2] *= s
    K[0, 2] = s * (K_KITTI[0, 2] + 0.5) - 0.5 - (round(1242 * s) - 1078) // 2
    K[1, 2] = s * (K_KITTI[1, 2] + 0.5) - 0.5
    return kitti_like((434, 1078), K, seed=1), K


def test_v2_full_equals_the_official_recipe():
    image, K = _recipe_image()
    model = StandInUniDepth()
    K_t = torch.as_tensor(K, dtype=torch.float32)[None]
    recipe = model.infer(image[None] * 255.0, K_t.clone())["depth"][0, 0]
    wrong = model.infer(image[None] * 255.0, K_t.clone() * torch.tensor([1.1, 1.1, 1.0]).view(1, 3, 1))["depth"][0, 0]
    assert ((wrong - recipe).abs() / recipe).mean() > 0.05  # the stand-in does see the camera
    model.calls.clear()
    wrapper = PatchWrapper.from_adapter("unidepth", model, method="full")
    assert plan_model_input((434, 1078), wrapper.constraints).is_identity
    pred = wrapper.predict(image, K)
    assert bool(pred.valid.all())
    torch.testing.assert_close(pred.depth, recipe, rtol=1e-5, atol=1e-5)
    (call,) = infer_calls(model)
    torch.testing.assert_close(call[1], K_t)  # the image's own K, as the recipe passes it
    assert call[2] == (434, 1078)


def test_v2_full_uint8_numpy_and_predicted_camera():
    image, K = _recipe_image()
    u8 = (image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    model = StandInUniDepth()
    recipe = model.infer(torch.from_numpy(u8).permute(2, 0, 1)[None], None)["depth"][0, 0].numpy()
    model.calls.clear()
    pred = PatchWrapper.from_adapter("unidepth", model, method="full", use_camera=False).predict(u8, K)
    np.testing.assert_allclose(pred.depth, recipe, rtol=1e-5)
    assert all(c[1] is None for c in model.calls) and len(infer_calls(model)) == 1  # the camera was not passed
    rgb = torch.from_numpy(u8).permute(2, 0, 1)[None]
    with_k = model.infer(rgb, torch.as_tensor(K, dtype=torch.float32)[None])["depth"][0, 0].numpy()
    assert np.abs(with_k - pred.depth).mean() > 0.01 * pred.depth.mean()  # so passing K would have shown


def test_v1_full_equals_the_official_recipe():
    s = 462 / 375
    K = K_KITTI.copy()
    K[:2, :2] *= s
    K[0, 2], K[1, 2] = 307.5, s * (K_KITTI[1, 2] + 0.5) - 0.5
    image = kitti_like((462, 616), K, seed=2)
    model = StandInUniDepth("v1")
    K_t = torch.as_tensor(K, dtype=torch.float32)[None]
    recipe = model.infer(image[None], K_t)["depth"][0, 0]
    model.calls.clear()
    wrapper = PatchWrapper.from_adapter("unidepth", model, version="v1", method="full")
    assert plan_model_input((462, 616), wrapper.constraints).is_identity
    pred = wrapper.predict(image, K)
    torch.testing.assert_close(pred.depth, recipe, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(infer_calls(model)[0][1], K_t)


def test_v1_dark_patches_are_still_normalised():
    """V1 infer guesses the range (/255 only if max > 5): the adapter's [0, 1] input is never misread."""
    model = StandInUniDepth("v1")
    dark = torch.rand(1, 3, 462, 616) * (4 / 255)  # max 4 in 0-255 levels
    K = torch.as_tensor([[500.0, 0, 307.5], [0, 500.0, 230.5], [0, 0, 1]])[None]
    out = UniDepthAdapter(model, version="v1")(dark, K)
    recipe = model.infer(dark, K)["depth"][:, 0]
    misread = model.infer(dark * 255, K)["depth"][:, 0]
    torch.testing.assert_close(out, recipe)
    assert (misread - recipe).abs().max() > 1e-3


def test_v2_confidence_is_not_fed_to_the_merge():
    """V2's "confidence" regresses the depth error (higher = worse) and is relative within one input:
    multiplying merge weights by it would favour the patches the model trusts least."""
    model = StandInUniDepth()
    out = UniDepthAdapter(model)(torch.rand(1, 3, *SMALL), torch.as_tensor(K_KITTI, dtype=torch.float32)[None])
    assert isinstance(out, torch.Tensor) and out.shape == (1, *SMALL)


# ------------------------------------------------------------------------------------ cameras and K
def test_batched_K_fails_upstream_style_and_the_adapter_avoids_it():
    model = StandInUniDepth()
    rgb = torch.rand(2, 3, *SMALL) * 255
    K = torch.as_tensor(K_KITTI, dtype=torch.float32).repeat(2, 1, 1)
    with pytest.raises(RuntimeError):
        model.infer(rgb, K.clone())
    K[1, 0, 0] = K[1, 1, 1] = 800.0
    images = rgb / 255
    ref = torch.cat([model.infer(rgb[i : i + 1], K[i : i + 1].clone())["depth"][:, 0] for i in range(2)])
    # with the camera class: one infer call with a batch of cameras; without: one call per sample
    for pinhole, shapes in ((None, [(1, 3, 3), (1, 3, 3)]), (FakeCamera, [(2, 3, 3)])):
        model.calls.clear()
        out = UniDepthAdapter(model, pinhole=pinhole)(images, K)
        torch.testing.assert_close(out, ref)
        assert [c[1].shape for c in infer_calls(model)] == shapes
        torch.testing.assert_close(torch.cat([c[1] for c in infer_calls(model)]), K)


@pytest.mark.parametrize("b, pinhole", [(1, None), (3, None), (3, FakeCamera)])
def test_caller_K_is_not_mutated(b, pinhole):
    model = StandInUniDepth()
    K = torch.as_tensor(K_KITTI, dtype=torch.float32).repeat(b, 1, 1) * torch.tensor([0.2, 0.2, 1.0]).view(1, 3, 1)
    images = torch.rand(b, 3, 140, 140)  # 0.02 Mpx: infer resizes it, so its camera is rescaled in place
    probe = K[:1].clone()
    model.infer(images[:1] * 255, probe)
    assert not torch.equal(probe, K[:1])  # the stand-in does mutate what it is given
    before = K.clone()
    out = UniDepthAdapter(model, pinhole=pinhole)(images, K)
    assert torch.equal(K, before)
    assert out.shape == (b, 140, 140)


def test_sizes_infer_would_mangle_go_through_encode_decode():
    ad = UniDepthAdapter(StandInUniDepth(), pinhole=FakeCamera)
    valid = [(h, w) for h in range(14, 1500, 14) for w in range(14, 3000, 14) if not ad.constraints.size_violations((h, w))]
    mangled = [s for s in valid if ad.infer_alters(s)]
    assert len(mangled) == 69 and (434, 952) in mangled and (434, 1078) not in mangled and SMALL not in mangled
    model = ad.model
    K = torch.as_tensor(K_KITTI, dtype=torch.float32)[None]
    images = torch.rand(1, 3, 434, 952)
    assert model.infer(images * 255, K.clone())["depth"].shape == (1, 1, 434, 1)  # upstream's one-column map
    model.calls.clear()
    out = ad(images, K)
    assert out.shape == (1, 434, 952) and not infer_calls(model)
    x = (images - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    _, ref = model.encode_decode({"image": x, "camera": FakeCamera(K=K.clone())}, [])
    torch.testing.assert_close(out, ref["depth"][:, 0])
    torch.testing.assert_close(model.calls[0][1], K)
    with pytest.raises(RuntimeError, match="pinhole"):
        UniDepthAdapter(model)(images, K)


# ------------------------------------------------------------------------------------- patch methods
def test_kitti_default_layout_fits_without_resize(kitti_layouts, capsys):
    c = UniDepthAdapter(StandInUniDepth()).constraints
    for method, lay in kitti_layouts.items():
        h, w = lay.patch_size
        assert h % 14 == 0 and w % 14 == 0
        assert 200000 <= h * w <= 600000 and 0.5 <= w / h <= 2.5 and not c.size_violations((h, w))
        assert plan_model_input(lay.patch_size, c).is_identity
        assert not UniDepthAdapter(StandInUniDepth()).infer_alters(lay.patch_size)  # infer passes it through too
        assert lay.coverage >= 0.80


def test_v2_warp_batches_of_varying_size_get_the_patch_cameras(kitti_image, kitti_layouts):
    lay = kitti_layouts["warp"]
    both = torch.stack([kitti_image, kitti_image.flip(-1)])
    for pinhole, batch in ((FakeCamera, both), (None, both[:1])):  # a batch of cameras; one infer per patch
        model = StandInUniDepth()
        wrapper = PatchWrapper.from_adapter("unidepth", model, method="warp", batch_size=3, pinhole=pinhole)
        K_before = K_KITTI.copy()
        pred = wrapper.predict(batch, np.stack([K_KITTI] * len(batch)))
        assert np.array_equal(K_KITTI, K_before)
        assert pred.layout[0].patch_size == lay.patch_size and len(pred.layout[0]) == len(lay)
        v = pred.valid
        assert v.float().mean() >= 0.8
        assert torch.isfinite(pred.depth[v]).all() and (pred.depth[v] > 0).all()
        seen = torch.cat([c[1] for c in infer_calls(model)])
        expected = torch.cat([la.K_patches(dtype=torch.float32) for la in pred.layout])
        torch.testing.assert_close(seen, expected)
        sizes = [c[1].shape[0] for c in infer_calls(model)]
        assert sizes == ([3, 1] if pinhole is not None else [1, 1])
        assert all(c[2] == lay.patch_size for c in model.calls)  # no resize before the network


def test_v2_crop_runs_and_uses_the_cropped_K(kitti_image, kitti_layouts):
    model = StandInUniDepth()
    pred = PatchWrapper.from_adapter("unidepth", model, method="crop", batch_size=1).predict(kitti_image, K_KITTI)
    v = pred.valid
    assert v.float().mean() >= 0.8 and torch.isfinite(pred.depth[v]).all() and (pred.depth[v] > 0).all()
    seen = torch.cat([c[1] for c in infer_calls(model)])
    torch.testing.assert_close(seen, pred.layout.K_patches(dtype=torch.float32))
    assert float(seen[0, 0, 0]) == pytest.approx(721.5377) and len(seen) == len(kitti_layouts["crop"])


def test_v2_full_on_a_kitti_frame_pads_in_the_core(kitti_image):
    model = StandInUniDepth()
    pred = PatchWrapper.from_adapter("unidepth", model, method="full").predict(kitti_image, K_KITTI)
    assert bool(pred.valid.all()) and (pred.depth > 0).all()
    (call,) = infer_calls(model)
    tf = plan_model_input(KITTI_SIZE, UniDepthAdapter(model).constraints)
    assert call[2] == tf.input_size and not tf.is_identity  # padded to W/H 2.5 and x14 by the core
    torch.testing.assert_close(call[1], tf.intrinsics(torch.as_tensor(K_KITTI, dtype=torch.float32)[None]))


def test_v1_warp_runs_on_the_canvas(kitti_image, capsys):
    model = StandInUniDepth("v1")
    wrapper = PatchWrapper.from_adapter("unidepth", model, version="v1", method="warp", batch_size=3)
    pred = wrapper.predict(kitti_image, K_KITTI)
    v = pred.valid
    assert torch.isfinite(pred.depth[v]).all() and (pred.depth[v] > 0).all()
    tf = plan_model_input(pred.layout.patch_size, wrapper.constraints)
    assert all(c[2] == (462, 616) for c in infer_calls(model))
    torch.testing.assert_close(torch.cat([c[1] for c in infer_calls(model)]),
                               tf.intrinsics(pred.layout.K_patches(dtype=torch.float32)))


# ------------------------------------------------------------------------------------------ training
def test_forward_train_v2_has_gradients_and_conditions_on_K():
    model = StandInUniDepth()
    ad = UniDepthAdapter(model, pinhole=FakeCamera)
    images = torch.rand(2, 3, *SMALL)
    K = torch.as_tensor(K_KITTI, dtype=torch.float32).repeat(2, 1, 1)
    K[1, 0, 0] = K[1, 1, 1] = 900.0
    out = ad.forward_train(images, K)
    assert out.depth.shape == (2, *SMALL) and out.confidence.shape == (2, *SMALL)
    assert out.extras["radius"].shape == (2, *SMALL) and out.extras["intrinsics"].shape == (2, 3, 3)
    out.depth.mean().backward()
    assert model.pixel_encoder.patch_embed.weight.grad.abs().sum() > 0
    _, call_K, size = model.calls[-1]
    torch.testing.assert_close(call_K, K)
    with torch.no_grad():
        inferred = ad(images, K)
    torch.testing.assert_close(out.depth.detach(), inferred, rtol=1e-5, atol=1e-5)
    cams = torch.cat([FakeCamera(K=K[i : i + 1].clone()) for i in range(2)])
    _, raw = model.encode_decode({"image": UniDepthAdapter._normalise(images), "camera": cams}, [])
    torch.testing.assert_close(out.confidence.detach(), raw["confidence"][:, 0])  # raw, for the family's loss
    # the camera is used: the 900 px sample differs from the same image at 721.5 px
    same = ad.forward_train(images[1:].repeat(2, 1, 1, 1), K).depth.detach()
    assert ((same[1] - same[0]).abs() / same[0]).mean() > 0.1
    model.calls.clear()
    free = UniDepthAdapter(model, use_camera=False).forward_train(images, K)
    assert model.calls[-1][1] is None and free.depth.shape == (2, *SMALL)
    with pytest.raises(RuntimeError, match="pinhole"):
        UniDepthAdapter(model).forward_train(images, K)


def test_forward_train_v1():
    model = StandInUniDepth("v1")
    images = torch.rand(1, 3, 462, 616)
    K = torch.as_tensor([[500.0, 0, 307.5], [0, 500.0, 230.5], [0, 0, 1]])[None]
    out = UniDepthAdapter(model, version="v1", pinhole=FakeCamera).forward_train(images, K)
    assert out.depth.shape == (1, 462, 616) and out.confidence is None and out.depth.requires_grad
    assert out.extras["camera_rays"].shape == (1, 3, 462, 616)
    torch.testing.assert_close(model.calls[-1][1], K)
    no_cam = UniDepthAdapter(model, version="v1").forward_train(images, K)
    assert "camera_rays" not in no_cam.extras and model.calls[-1][1] is None
    torch.testing.assert_close(no_cam.depth, out.depth)  # V1's encode_decode conditions on its own camera


def test_parameter_groups():
    model = StandInUniDepth()
    ad = UniDepthAdapter(model)
    enc = {id(p) for p in ad.encoder_parameters()}
    assert enc == {id(p) for p in model.pixel_encoder.parameters()}
    assert {id(p) for p in ad.decoder_parameters()} == {id(p) for p in model.pixel_decoder.parameters()}


# ----------------------------------------------------------------------------------------- checkpoints
@pytest.mark.parametrize("layout", ["plain", "training"])
def test_checkpoint_round_trip(tmp_path, layout):
    source, target = StandInUniDepth(seed=1), StandInUniDepth(seed=2)
    state = source.state_dict()
    assert all(k.startswith(("pixel_encoder.", "pixel_decoder.")) for k in state)
    if layout == "training":
        blob = {"model": {f"module.{k}": v for k, v in state.items()}, "optimizer": {"state": {}}, "step": 10}
    else:
        blob = state
    path = tmp_path / "unidepth.pth"
    torch.save(blob, path)
    ad = UniDepthAdapter(target)
    assert not torch.equal(target.pixel_decoder.depth_head.weight, source.pixel_decoder.depth_head.weight)
    report = ad.load_checkpoint(path)
    assert report.ok and report.loaded == len(state)
    for k, v in target.state_dict().items():
        assert torch.equal(v, state[k]), k


def test_checkpoint_mismatch_report(tmp_path):
    state = StandInUniDepth(seed=1).state_dict()
    del state["pixel_encoder.block.bias"]
    state["pixel_decoder.extra_head.weight"] = torch.zeros(2)
    state["pixel_decoder.depth_head.weight"] = torch.zeros(1, 16, 1, 1)
    path = tmp_path / "bad.pth"
    torch.save({"model": {f"module.{k}": v for k, v in state.items()}}, path)
    ad = UniDepthAdapter(StandInUniDepth(seed=2))
    with pytest.raises(ValueError) as err:
        ad.load_checkpoint(path)
    for name in ("pixel_encoder.block.bias", "pixel_decoder.extra_head.weight", "pixel_decoder.depth_head.weight"):
        assert name in str(err.value)
    report = ad.load_checkpoint(path, strict=False)
    assert report.missing == ["pixel_encoder.block.bias"]
    assert report.unexpected == ["pixel_decoder.extra_head.weight"]
    assert report.mismatched == [("pixel_decoder.depth_head.weight", (1, 16, 1, 1), (1, 16, 3, 3))]
    assert report.loaded == len(StandInUniDepth().state_dict()) - 2
    with pytest.raises(ValueError, match="local file"):
        ad.load_checkpoint("https://example.invalid/unidepth-v2-vits14.pth")

