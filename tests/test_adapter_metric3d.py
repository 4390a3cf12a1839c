"""The ``metric3d`` adapter against a small stand-in of the Metric3D model (CPU, random weights).

The stand-in (tests/standins.py) is built from real layers and reproduces the family's documented API and quirks, as read in
YvanYin/Metric3D at commit eb5b6fac0dc155e4e52f576e304fbf11655ff339 (``hubconf.py``,
``mono/model/monodepth_model.py``, ``mono/model/decode_heads/*.py``):
- ``model.inference({'input': x})`` -> (pred (B,1,H,W), confidence (B,1,H,W), output dict), ``no_grad``;
  ``model(data)`` returns the same triple with gradients (the hub ``DepthModel.forward``);
- module names ``depth_model.encoder.*`` / ``depth_model.decoder.*``;
- the decoder builds ``depth_expectation_anchor`` on its first call on ``device="cuda"``, repeated to that
  call's batch and sliced ``[:B]`` afterwards (CPU fails; batch 2 then 3 fails);
- v2: sides multiples of 28, canonical depth clamped to [0.1, 200], GRU sequence ``predictions_list`` (with
  the initial prediction first in training mode); v1: sides multiples of 32, 512 bins over [0.3, 150], a
  pixel mesh grid built on "cuda" at every call.
The full-image recipe of ``hubconf.py`` is re-implemented here with OpenCV, independently of the adapter.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from standins import StandInMetric3D, TinyRAFTDecoder

from patchwrap import InputConstraints, PatchWrapper
from patchwrap.adapters.metric3d import Metric3DAdapter
from patchwrap.finetune import TrainForward
from patchwrap.model.model_input import plan_model_input
from patchwrap.model.registry import get_adapter

MEAN = (123.675, 116.28, 103.53)
STD = (58.395, 57.12, 57.375)
PAD01 = tuple(m / 255.0 for m in MEAN)
KITTI_SIZE = (375, 1242)
K_KITTI = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
ON_CUDA_MACHINE = torch.cuda.is_available()

torch.set_num_threads(min(2, torch.get_num_threads()))


def kitti_like_image(size=KITTI_SIZE, seed: int = 0) -> np.ndarray:
    """A textured uint8 RGB frame (smooth structure plus pixel noise, so resampling details show)."""
    rng = np.random.default_rng(seed)
    H, W = size
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    base = np.stack([127 + 70 * np.sin(xx / 37.0 + c) * np.cos(yy / 23.0 - c) for c in (0.0, 1.3, 2.6)], -1)
    img = base + 40 * (yy / H)[..., None] + rng.normal(0, 25, (H, W, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------------ the recipe


def register_cpu_bins(model) -> None:
    """What a user of the upstream code must do by hand before a CPU call (ADAPTERS.md), for the recipes."""
    dec = model.depth_model.decoder
    if "depth_expectation_anchor" not in dec._buffers:
        bins = torch.exp(torch.linspace(math.log(dec.min_val), math.log(dec.max_val), dec.num_depth_regressor_anchor))
        dec.register_buffer("depth_expectation_anchor", bins[None], persistent=False)


def official_recipe(model, image_u8: np.ndarray, K: np.ndarray, input_size=(616, 1064)) -> torch.Tensor:
    """hubconf.py's single-image recipe, written here: keep-aspect resize (cv2 INTER_LINEAR, sizes int()),
    intrinsics scaled by the same factor, centred padding with the mean colour, normalisation, inference,
    un-pad, bilinear resize back (align_corners=False), depth x fx * scale / 1000. Float image (upstream
    works on uint8 and rounds after the resize; the project's input is float)."""
    rgb = image_u8.astype(np.float32)
    h, w = rgb.shape[:2]
    scale = min(input_size[0] / h, input_size[1] / w)
    rgb = cv2.resize(rgb, (int(w * scale), int(h * scale)), interpolation=cv2.INTER_LINEAR)
    fx = K[0, 0] * scale
    rh, rw = rgb.shape[:2]
    pad_h, pad_w = input_size[0] - rh, input_size[1] - rw
    top, left = pad_h // 2, pad_w // 2
    rgb = cv2.copyMakeBorder(rgb, top, pad_h - top, left, pad_w - left, cv2.BORDER_CONSTANT, value=MEAN)
    x = torch.from_numpy(rgb.transpose(2, 0, 1)).float()
    x = (x - torch.tensor(MEAN).view(3, 1, 1)) / torch.tensor(STD).view(3, 1, 1)
    register_cpu_bins(model)
    pred, _, _ = model.inference({"input": x[None]})
    pred = pred[0, 0, top : top + rh, left : left + rw]
    pred = F.interpolate(pred[None, None], (h, w), mode="bilinear")[0, 0]
    return pred * (fx / 1000.0)


def recipe_constraints(input_size=(616, 1064)) -> InputConstraints:
    return InputConstraints(stride=28, canonical_focal=1000.0, input_size=input_size, pad_value=PAD01, camera_input=True)


def full_prediction(model, image, K, **options) -> torch.Tensor:
    wrapper = PatchWrapper.from_adapter("metric3d", model, method="full", constraints=recipe_constraints(), **options)
    pred = wrapper.predict(image, K)
    assert pred.valid.all()
    return torch.from_numpy(pred.depth)


# ------------------------------------------------------------------------------------------ tests


def test_registered_and_default_constraints():
    assert get_adapter("metric3d") is Metric3DAdapter
    v2 = Metric3DAdapter(StandInMetric3D()).constraints
    assert (v2.stride, v2.canonical_focal, v2.render_focal, v2.camera_input) == (28, 1000.0, None, True)
    assert v2.pad_value == pytest.approx((0.485, 0.456, 0.406), abs=1e-12)  # the mean colour in [0, 1]
    v1 = Metric3DAdapter(StandInMetric3D("v1"), version="v1").constraints
    assert (v1.stride, v1.canonical_focal) == (32, 1000.0)
    assert Metric3DAdapter.official_constraints("v2") == recipe_constraints()
    assert Metric3DAdapter.official_constraints("v1").input_size == (544, 1216)
    with pytest.raises(ValueError, match="canonical_focal"):
        Metric3DAdapter(StandInMetric3D(), constraints=InputConstraints(stride=28))
    with pytest.raises(ValueError, match="version"):
        Metric3DAdapter(StandInMetric3D(), version="v3")


@pytest.mark.skipif(ON_CUDA_MACHINE, reason="the stand-in's CUDA-only bins fail as upstream only without CUDA")
def test_stand_in_reproduces_the_upstream_quirks():
    model = StandInMetric3D()
    x = torch.randn(2, 3, 56, 84)
    with pytest.raises((RuntimeError, AssertionError)):  # bins built on "cuda"
        model.inference({"input": x})
    # what upstream leaves behind after a first call with batch 2 on a GPU, here on the CPU
    dec = model.depth_model.decoder
    bins = torch.exp(torch.linspace(math.log(0.1), math.log(200.0), 256))
    dec.register_buffer("depth_expectation_anchor", bins.repeat(2, 1), persistent=False)
    pred, conf, out = model.inference({"input": x})
    assert pred.shape == conf.shape == (2, 1, 56, 84)
    assert float(pred.min()) >= 0.1 and float(pred.max()) <= 200.0
    assert pred.std() / pred.mean() > 0.05  # not a constant map
    assert not torch.allclose(pred[0], pred[1])
    with pytest.raises(RuntimeError):  # batch 3 after batch 2: the sliced anchor does not broadcast
        model.inference({"input": torch.randn(3, 3, 56, 84)})
    with pytest.raises(AssertionError):
        model.inference({"input": torch.randn(1, 3, 56, 70)})
    v1 = StandInMetric3D("v1")
    v1.depth_model.decoder.register_buffer("depth_expectation_anchor", torch.ones(1, 512), persistent=False)
    with pytest.raises((RuntimeError, AssertionError)):  # the mesh grid is built on "cuda" too
        v1.inference({"input": torch.randn(1, 3, 64, 96)})


def test_full_equals_official_recipe_when_upscaling_and_padding():
    """300x532 -> x2 -> 600x1064, 8 rows of mean padding above and below: the core and the recipe agree on
    every step (bilinear upscaling has no antialias question), so this is exact up to float rounding."""
    model = StandInMetric3D()
    image = kitti_like_image((300, 532), seed=1)
    K = np.array([[600.0, 0.0, 265.5], [0.0, 600.0, 149.5], [0.0, 0.0, 1.0]])  # f_in = 1200
    ours = full_prediction(model, image, K)
    ref = official_recipe(model, image, K)
    assert ours.shape == ref.shape == (300, 532)
    torch.testing.assert_close(ours, ref, rtol=2e-5, atol=1e-5)
    # the figures that would betray a wrong convention are far outside that tolerance
    assert float(ref.std() / ref.mean()) > 0.05


def test_full_equals_official_recipe_at_the_training_size():
    model = StandInMetric3D()
    image = kitti_like_image((616, 1064), seed=2)
    K = np.array([[1200.0, 0.0, 531.5], [0.0, 1200.0, 307.5], [0.0, 0.0, 1.0]])
    torch.testing.assert_close(full_prediction(model, image, K), official_recipe(model, image, K), rtol=2e-5, atol=1e-5)


def test_full_kitti_frame_equals_the_upstream_recipe():
    """A KITTI frame is downscaled by 0.857 to 321x1064 and mean-padded to 616x1064, as upstream does
    (bilinear without antialiasing); float32 resampling leaves differences near 2e-5."""
    model = StandInMetric3D()
    image = kitti_like_image()
    ref = official_recipe(model, image, K_KITTI)
    ours = full_prediction(model, image, K_KITTI)
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-5)


def test_depth_is_rescaled_once_and_follows_the_focal():
    """Default constraints (no resize: 168x336 is stride-valid): depth = canonical x f / 1000, exactly once."""
    model = StandInMetric3D()
    image = kitti_like_image((168, 336), seed=3)
    x = torch.from_numpy(image).permute(2, 0, 1).float()[None]
    register_cpu_bins(model)
    canonical = model.inference({"input": (x - torch.tensor(MEAN).view(1, 3, 1, 1)) / torch.tensor(STD).view(1, 3, 1, 1)})[0]
    wrapper = PatchWrapper.from_adapter("metric3d", model, method="full")
    for f in (1000.0, 1500.0, 600.0):
        K = np.array([[f, 0.0, 167.5], [0.0, f, 83.5], [0.0, 0.0, 1.0]])
        pred = wrapper.predict(image, K)
        assert pred.valid.all()
        torch.testing.assert_close(torch.from_numpy(pred.depth), canonical[0, 0] * (f / 1000.0), rtol=2e-5, atol=1e-5)


def test_confidence_is_handed_to_the_merge_floored():
    model = StandInMetric3D()
    adapter = Metric3DAdapter(model)
    x = torch.rand(2, 3, 56, 112)
    out = adapter(x, torch.eye(3).repeat(2, 1, 1))
    raw = model.inference({"input": adapter.normalise(x)})[1][:, 0]
    assert set(out) == {"depth", "confidence"} and out["confidence"].shape == (2, 56, 112)
    torch.testing.assert_close(out["confidence"], raw.clamp(1e-3, 1.0))
    plain = Metric3DAdapter(model, use_confidence=False)(x, torch.eye(3).repeat(2, 1, 1))
    assert isinstance(plain, torch.Tensor) and torch.equal(plain, out["depth"])
    with pytest.raises(ValueError, match="multiples of 28"):
        adapter(torch.rand(1, 3, 56, 100), torch.eye(3)[None])


@pytest.mark.parametrize("method", ["crop", "warp"])
def test_patches_on_cpu_with_batches_of_varying_size(method):
    model = StandInMetric3D()
    image = kitti_like_image(seed=4)
    # what a first GPU call with batch 2 would have left behind: re-registered by the adapter
    model.depth_model.decoder.register_buffer("depth_expectation_anchor", torch.ones(2, 256), persistent=False)
    for bs in (2, 3):
        wrapper = PatchWrapper.from_adapter("metric3d", model, method=method, batch_size=bs, patch_size=(280, 420),
                                            num_patches=3)  # batches of 2 + 1, then one of 3
        pred = wrapper.predict(image, K_KITTI)
        assert len(pred.layout) == 3 and pred.depth.shape == KITTI_SIZE
        v = pred.valid
        assert v.mean() >= 0.5
        assert np.isfinite(pred.depth).all() and (pred.depth[v] > 0).all() and (pred.depth[~v] == 0).all()
    anchor = model.depth_model.decoder.depth_expectation_anchor
    assert anchor.shape == (1, 256) and anchor.device.type == "cpu"
    assert "depth_model.decoder.depth_expectation_anchor" not in model.state_dict()  # non-persistent, as upstream


def test_fresh_model_bins_are_the_upstream_bins():
    model = StandInMetric3D()
    Metric3DAdapter(model).prepare_model()
    anchor = model.depth_model.decoder.depth_expectation_anchor
    expected = torch.exp(torch.linspace(math.log(0.1), math.log(200.0), 256))[None]
    assert anchor.shape == (1, 256) and anchor.dtype == torch.float32
    torch.testing.assert_close(anchor, expected)


def test_v1_runs_on_cpu_with_varying_batches():
    model = StandInMetric3D("v1")
    image = kitti_like_image(seed=5)
    for bs in (2, 3):
        wrapper = PatchWrapper.from_adapter("metric3d", model, version="v1", method="crop", batch_size=bs,
                                            patch_size=(256, 416), num_patches=3)
        assert wrapper.constraints.stride == 32
        pred = wrapper.predict(image, K_KITTI)
        assert all(s % 32 == 0 for s in pred.layout.patch_size)
        v = pred.valid
        assert np.isfinite(pred.depth).all() and (pred.depth[v] > 0).all()
    assert model.depth_model.decoder.depth_expectation_anchor.shape == (1, 512)


@pytest.mark.parametrize("version", ["v2", "v1"])
def test_kitti_default_layout_fits_the_constraints(version):
    stride = {"v2": 28, "v1": 32}[version]
    wrapper = PatchWrapper.from_adapter("metric3d", StandInMetric3D(version), version=version)
    layout = wrapper.plan(KITTI_SIZE, K_KITTI)
    h, w = layout.patch_size
    assert h % stride == 0 and w % stride == 0
    assert wrapper.constraints.size_violations((h, w)) == []
    assert plan_model_input((h, w), wrapper.constraints).is_identity
    assert layout.coverage >= 0.80


def test_forward_train_is_metric_with_gradients_and_gives_the_gru_sequence():
    """The adapter returns canonical depth; the trainer's forward (the core's input transform) rescales it once."""
    model = StandInMetric3D().train()
    adapter = Metric3DAdapter(model)
    x = torch.rand(2, 3, 56, 84)
    K = torch.tensor([[[700.0, 0, 41.5], [0, 700.0, 27.5], [0, 0, 1]], [[1200.0, 0, 41.5], [0, 1200.0, 27.5], [0, 0, 1]]])
    raw = adapter.forward_train(x, K)
    assert "scale" not in raw.extras and "canonical_depth" not in raw.extras
    ex = TrainForward(adapter, plan_model_input((56, 84), adapter.constraints))(x, K)
    torch.testing.assert_close(ex["scale"], torch.tensor([0.7, 1.2]))
    torch.testing.assert_close(ex["canonical_depth"], raw.depth)
    torch.testing.assert_close(ex["depth"], raw.depth * torch.tensor([0.7, 1.2]).view(2, 1, 1))
    assert len(ex["predictions_list"]) == TinyRAFTDecoder.iters + 1  # the initial prediction first, as upstream
    assert torch.equal(ex["predictions_list"][-1], ex["canonical_depth"])
    assert all(p.shape == (2, 56, 84) for p in ex["predictions_list"])
    assert ex["confidence"].shape == (2, 56, 84) and ex["normal"].shape == (2, 4, 56, 84)
    # the same forward without grad gives the canonical map the inference path gives
    with torch.no_grad():
        torch.testing.assert_close(adapter.forward_train(x, K).depth,
                                   model.eval().inference({"input": adapter.normalise(x)})[0][:, 0])
    model.train()
    out = adapter.forward_train(x, K)
    (out.depth.mean() + sum(p.mean() for p in out.extras["predictions_list"])).backward()
    enc = adapter.encoder_parameters()
    assert all(p.grad is not None for p in enc) and any(float(p.grad.abs().sum()) > 0 for p in enc)
    assert any(float(p.grad.abs().sum()) > 0 for p in adapter.decoder_parameters())


def test_forward_train_accepts_the_dict_form_and_v1():
    x = torch.rand(1, 3, 56, 112)
    K = torch.tensor([[[800.0, 0, 55.5], [0, 800.0, 27.5], [0, 0, 1]]])
    a = Metric3DAdapter(StandInMetric3D(seed=3)).forward_train(x, K)
    b = Metric3DAdapter(StandInMetric3D(seed=3, return_dict=True)).forward_train(x, K)
    torch.testing.assert_close(a.depth, b.depth)
    v1 = Metric3DAdapter(StandInMetric3D("v1"), version="v1").forward_train(torch.rand(2, 3, 64, 96), K.repeat(2, 1, 1))
    assert v1.depth.shape == (2, 64, 96) and v1.depth.requires_grad and "predictions_list" not in v1.extras


@pytest.mark.parametrize("prefix", ["", "module."])
def test_checkpoint_round_trip(tmp_path, prefix):
    src, dst = StandInMetric3D(seed=0), StandInMetric3D(seed=7)
    Metric3DAdapter(src).prepare_model()  # the bins buffer must not enter the checkpoint
    state = {f"{prefix}{k}": v for k, v in src.state_dict().items()}
    assert all(k.startswith(f"{prefix}depth_model.") for k in state)
    path = tmp_path / "metric_depth_vit_small.pth"
    torch.save({"model_state_dict": state, "optimizer": {"lr": 1e-5}}, path)
    x = torch.rand(2, 3, 56, 84)
    K = torch.eye(3).repeat(2, 1, 1)
    a_src, a_dst = Metric3DAdapter(src), Metric3DAdapter(dst)
    assert not torch.allclose(a_src(x, K)["depth"], a_dst(x, K)["depth"])
    report = a_dst.load_checkpoint(path)
    assert report.ok and report.loaded == len(state)
    assert torch.equal(a_src(x, K)["depth"], a_dst(x, K)["depth"])


def test_checkpoint_mismatch_is_reported(tmp_path):
    state = StandInMetric3D().state_dict()
    del state["depth_model.decoder.conf_head.bias"]
    state["depth_model.decoder.aux_head.weight"] = torch.zeros(3)
    state["depth_model.encoder.stem.weight"] = torch.zeros(4, 3, 3, 3)
    path = tmp_path / "bad.pth"
    torch.save({"model_state_dict": state}, path)
    adapter = Metric3DAdapter(StandInMetric3D(seed=5))
    with pytest.raises(ValueError) as err:
        adapter.load_checkpoint(path)
    text = str(err.value)
    assert "missing from the checkpoint: depth_model.decoder.conf_head.bias" in text
    assert "unexpected in the checkpoint: depth_model.decoder.aux_head.weight" in text
    assert "depth_model.encoder.stem.weight (4, 3, 3, 3) vs model (1, 3, 3, 3)" in text
    report = adapter.load_checkpoint(path, strict=False)
    assert report.missing == ["depth_model.decoder.conf_head.bias"]
    assert report.unexpected == ["depth_model.decoder.aux_head.weight"]
    assert [m[0] for m in report.mismatched] == ["depth_model.encoder.stem.weight"]
    assert report.loaded == len(StandInMetric3D().state_dict()) - 2


def test_encoder_decoder_parameters_partition_the_model():
    model = StandInMetric3D()
    adapter = Metric3DAdapter(model)
    enc, dec = adapter.encoder_parameters(), adapter.decoder_parameters()
    ids_enc, ids_dec, ids_all = {id(p) for p in enc}, {id(p) for p in dec}, {id(p) for p in model.parameters()}
    assert enc and dec and not (ids_enc & ids_dec) and ids_enc | ids_dec == ids_all
    assert ids_enc == {id(p) for p in model.depth_model.encoder.parameters()}


@pytest.mark.parametrize("version, budget", [("v2", 616 * 1064), ("v1", 544 * 1216)])
def test_default_layout_stays_within_the_training_pixel_count(version, budget):
    """On a DDAD frame (1936x1216, f about 2181) the default used to be 2 patches of about 1200x1800 (3x the
    training pixels); the training size's pixel count now bounds each patch and f' is lowered to cover."""
    adapter = Metric3DAdapter(StandInMetric3D(version), version=version)
    assert adapter.constraints.pixel_budget == budget
    K_ddad = np.array([[2181.0, 0.0, 967.5], [0.0, 2181.0, 607.5], [0.0, 0.0, 1.0]])
    layout = PatchWrapper(adapter).plan((1216, 1936), K_ddad)
    h, w = layout.patch_size
    assert h * w <= budget and h * w >= 0.8 * budget
    assert layout.focal < 2181.0 and layout.coverage > 0.95
