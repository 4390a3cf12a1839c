"""The ``hf`` adapter on the REAL transformers classes, built from tiny configs with random weights.

Offline (HF_HUB_OFFLINE=1, nothing is downloaded). The reference outputs are computed here from the
documented recipes (normalisation constants, DPT KITTI's inverse conversion, the image processors'
own post-processing), never through the adapter's code.
"""

from __future__ import annotations

import os

os.environ["HF_HUB_OFFLINE"] = "1"

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

pytest.importorskip("transformers", reason="transformers is not installed (pip install 'patchwrap[hf]'): "
                                           "the hf adapter cannot be exercised on the real classes")

from standins import make_dpt, reinit  # noqa: E402
from transformers import (  # noqa: E402
    BeitConfig,
    DepthAnythingConfig,
    DepthAnythingForDepthEstimation,
    DepthProConfig,
    DepthProForDepthEstimation,
    Dinov2Config,
    DPTConfig,
    DPTForDepthEstimation,
    ZoeDepthConfig,
    ZoeDepthForDepthEstimation,
)

from patchwrap import PatchWrapper  # noqa: E402
from patchwrap.adapters.hf import HFDepthAdapter  # noqa: E402
from patchwrap.model.model_input import plan_model_input  # noqa: E402
from patchwrap.model.registry import get_adapter  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# the documented recipes (ADAPTERS.md; transformers' image processors), written out independently
HALF = torch.tensor([0.5, 0.5, 0.5]).view(1, 3, 1, 1)
IMAGENET_MEAN = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
IMAGENET_STD = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
KITTI_SCALE, KITTI_SHIFT = 0.00006016, 0.00579


def make_dpt_dinov2(seed: int = 0) -> DPTForDepthEstimation:
    """DPT with a Dinov2 backbone (patch 14): its output is 16/14 of the input."""
    torch.manual_seed(seed)
    bb = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, mlp_ratio=2, image_size=56,
                      patch_size=14, out_indices=[1, 2, 3, 4], reshape_hidden_states=False)
    cfg = DPTConfig(backbone_config=bb, hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16)
    model = DPTForDepthEstimation(cfg).eval()
    reinit(model)
    with torch.no_grad():
        model.head.head[4].weight.mul_(4000.0)
        model.head.head[4].bias.fill_(150.0)
    return model


def make_depth_anything(seed: int = 0, max_depth: float = 80) -> DepthAnythingForDepthEstimation:
    """Depth Anything metric: Dinov2 backbone hidden 32, 4 layers, patch 14; head hidden 8."""
    torch.manual_seed(seed)
    bb = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, mlp_ratio=2, image_size=56,
                      patch_size=14, out_indices=[1, 2, 3, 4], reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=bb, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32],
                              fusion_hidden_size=16, head_hidden_size=8, depth_estimation_type="metric",
                              max_depth=max_depth)
    model = DepthAnythingForDepthEstimation(cfg).eval()
    reinit(model)
    with torch.no_grad():  # spread the sigmoid over (0, max_depth)
        model.head.conv3.weight.mul_(20.0)
    return model


def dpt_direct(model, x, scale=KITTI_SCALE, shift=KITTI_SHIFT, mean=HALF, std=HALF) -> torch.Tensor:
    with torch.no_grad():
        raw = model(pixel_values=(x - mean) / std).predicted_depth
    return 1.0 / torch.clamp(scale * raw + shift, min=1e-8)


def da_direct(model, x, mean=IMAGENET_MEAN, std=IMAGENET_STD) -> torch.Tensor:
    with torch.no_grad():
        return model(pixel_values=(x - mean) / std).predicted_depth


def K_of(f: float, size: tuple[int, int]) -> np.ndarray:
    h, w = size
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def dpt():
    return make_dpt()


@pytest.fixture(scope="module")
def da():
    return make_depth_anything()


def metric_depth(adapter: HFDepthAdapter, x: torch.Tensor, K=None) -> torch.Tensor:
    """What the core makes of the adapter's output for an unresized input: fitted, converted, rescaled."""
    K = torch.eye(3).expand(x.shape[0], 3, 3) if K is None else torch.as_tensor(K, dtype=torch.float32)
    tf = plan_model_input(tuple(x.shape[-2:]), adapter.constraints)
    return tf.output(adapter(x, K), K, is_depth=True)


def _image(size, seed=0, batch=None):
    g = torch.Generator().manual_seed(seed)
    shape = (3, *size) if batch is None else (batch, 3, *size)
    # smooth-ish content so the maps vary
    return torch.rand(shape, generator=g)


# ---- import, registration, constraints ---------------------------------------------------------

def test_import_does_not_import_transformers_and_missing_transformers_gives_install_hint(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "dpt"}))
    code = (
        "import sys\n"
        "import patchwrap.adapters.hf\n"
        "assert 'transformers' not in sys.modules, 'importing patchwrap.adapters.hf imported transformers'\n"
        "sys.modules['transformers'] = None  # as if it were not installed\n"
        "try:\n"
        f"    patchwrap.adapters.hf.HFDepthAdapter.from_pretrained_local({str(tmp_path)!r})\n"
        "except ImportError as e:\n"
        "    assert \"pip install 'patchwrap[hf]'\" in str(e), str(e)\n"
        "else:\n"
        "    raise SystemExit('no ImportError without transformers')\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr + res.stdout


def test_registered():
    assert get_adapter("hf") is HFDepthAdapter


def test_constraints_per_model_type(dpt, da):
    c = HFDepthAdapter(dpt).constraints
    assert (c.stride, c.aspect_range, c.render_focal, c.camera_input) == (32, (1.0, 1.0), 721.5, False)
    assert c.pad_value == (0.5, 0.5, 0.5)
    c = HFDepthAdapter(da).constraints
    assert (c.stride, c.aspect_range, c.render_focal, c.camera_input) == (14, None, 1001.5, False)
    assert c.pad_value == pytest.approx((0.485, 0.456, 0.406))
    assert HFDepthAdapter(make_depth_anything(max_depth=20)).constraints.render_focal == 598.0
    assert HFDepthAdapter(da, render_focal=700.0).constraints.render_focal == 700.0
    assert HFDepthAdapter(da, render_focal=None).constraints.render_focal is None
    assert HFDepthAdapter(make_dpt_dinov2()).constraints.stride == 28
    with pytest.raises(ValueError, match="render_focal"):
        HFDepthAdapter(da, render_focal=-1.0)


def test_refuses_relative_depth_anything_and_other_objects():
    torch.manual_seed(0)
    bb = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, mlp_ratio=2, image_size=56,
                      patch_size=14, out_indices=[1, 2, 3, 4], reshape_hidden_states=False)
    rel = DepthAnythingForDepthEstimation(DepthAnythingConfig(
        backbone_config=bb, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16,
        head_hidden_size=8)).eval()
    with pytest.raises(ValueError, match="relative"):
        HFDepthAdapter(rel)
    with pytest.raises(TypeError, match="ForDepthEstimation"):
        HFDepthAdapter(torch.nn.Conv2d(3, 1, 1))
    with pytest.raises(ValueError, match="output"):
        HFDepthAdapter(make_dpt(), output="disparity")


def test_encoder_and_decoder_parameters(dpt, da):
    for model, encoder in ((dpt, dpt.dpt), (da, da.backbone)):
        ad = HFDepthAdapter(model)
        enc = {id(p) for p in ad.encoder_parameters()}
        dec = {id(p) for p in ad.decoder_parameters()}
        assert enc == {id(p) for p in encoder.parameters()}
        assert dec == {id(p) for p in model.neck.parameters()} | {id(p) for p in model.head.parameters()}
        assert not enc & dec


def test_normalisation_defaults_follow_transformers_processors():
    pytest.importorskip("torchvision", reason="transformers' image processors need torchvision")
    from transformers import DepthProImageProcessor, DPTImageProcessor, ZoeDepthImageProcessor

    assert tuple(DPTImageProcessor.image_mean) == tuple(DPTImageProcessor.image_std) == (0.5, 0.5, 0.5)
    assert HFDepthAdapter(make_dpt()).mean == tuple(DPTImageProcessor.image_mean)
    assert HFDepthAdapter(make_dpt()).std == tuple(DPTImageProcessor.image_std)
    assert tuple(ZoeDepthImageProcessor.image_mean) == tuple(DepthProImageProcessor.image_mean) == (0.5, 0.5, 0.5)


# ---- the full image equals the documented recipe -----------------------------------------------

def test_full_image_equals_direct_dpt(dpt):
    size = (64, 64)  # square, multiple of 32, f = 721.5: no resize, no pad
    img = _image(size)
    ref = dpt_direct(dpt, img[None])[0]
    assert float(ref.std()) > 2.0, "constant map: the comparison would prove nothing"
    wrong = dpt_direct(dpt, img[None], mean=IMAGENET_MEAN, std=IMAGENET_STD)[0]
    assert float((wrong - ref).abs().max()) > 1.0  # the normalisation matters at this tolerance
    pred = PatchWrapper.from_adapter("hf", dpt, method="full").predict(img, K_of(721.5, size))
    assert pred.valid.all()
    torch.testing.assert_close(pred.depth, ref, rtol=1e-5, atol=1e-4)
    assert float(pred.depth.max()) <= 1 / KITTI_SHIFT + 1e-3


def test_full_image_equals_direct_depth_anything(da):
    size = (56, 84)  # multiples of 14, f = 1001.5: no resize, no pad
    img = _image(size, seed=1)
    ref = da_direct(da, img[None])[0]
    assert float(ref.std()) > 2.0, "constant map: the comparison would prove nothing"
    wrong = da_direct(da, img[None], mean=HALF, std=HALF)[0]
    assert float((wrong - ref).abs().max()) > 0.5
    pred = PatchWrapper.from_adapter("hf", da, method="full").predict(img, K_of(1001.5, size))
    assert pred.valid.all()
    torch.testing.assert_close(pred.depth, ref, rtol=1e-5, atol=1e-4)
    assert float(pred.depth.min()) > 0 and float(pred.depth.max()) < 80


def test_numpy_uint8_full_image(da):
    size = (56, 84)
    img = (np.random.default_rng(3).random((*size, 3)) * 255).astype(np.uint8)
    x = torch.from_numpy(img).permute(2, 0, 1).float()[None] / 255
    pred = PatchWrapper.from_adapter("hf", da, method="full").predict(img, K_of(1001.5, size))
    assert isinstance(pred.depth, np.ndarray) and pred.depth.shape == size
    np.testing.assert_allclose(pred.depth, da_direct(da, x)[0].numpy(), rtol=1e-5, atol=1e-4)


# ---- patches ---------------------------------------------------------------------------------

CASES = {"dpt": (make_dpt, (64, 192), 721.5), "depth_anything": (make_depth_anything, (56, 168), 1001.5)}


@pytest.mark.parametrize("family", sorted(CASES))
@pytest.mark.parametrize("method", ["crop", "warp"])
def test_patch_predictions_with_varying_batches(family, method, dpt, da):
    model = {"dpt": dpt, "depth_anything": da}[family]
    _, size, f = CASES[family]
    wrapper = PatchWrapper.from_adapter("hf", model, method=method, batch_size=3)
    K = K_of(f, size)
    singles = []
    for n, seed in ((1, 10), (3, 11)):
        imgs = _image(size, seed=seed, batch=n)
        pred = wrapper.predict(imgs, K)
        assert pred.depth.shape == (n, *size) and pred.valid.shape == (n, *size)
        assert len(pred.layout) == n and len(pred.layout[0]) >= 2
        assert float(pred.valid.float().mean()) > 0.4
        d = pred.depth[pred.valid]
        assert torch.isfinite(d).all() and (d > 0).all()
        assert (pred.depth[~pred.valid] == 0).all()
        singles.append((imgs, pred))
    imgs, pred = singles[1]  # a batch of 3 (split 3 + 3 + ... patches) gives what each image gives alone
    alone = wrapper.predict(imgs[2], K)
    torch.testing.assert_close(pred.depth[2], alone.depth, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("family", sorted(CASES))
def test_crop_patches_equal_direct_calls_where_one_patch_covers(family, dpt, da):
    model = {"dpt": dpt, "depth_anything": da}[family]
    _, size, f = CASES[family]
    direct = dpt_direct if family == "dpt" else da_direct
    img = _image(size, seed=5)
    pred = PatchWrapper.from_adapter("hf", model, method="crop").predict(img, K_of(f, size))
    expected = torch.zeros(size)
    for p in pred.layout:
        x0, y0 = p.crop_offset
        h, w = p.size
        assert 0 <= x0 and 0 <= y0 and x0 + w <= size[1] and y0 + h <= size[0]
        expected[y0:y0 + h, x0:x0 + w] = direct(model, img[None, :, y0:y0 + h, x0:x0 + w])[0]
    single = pred.coverage == 1
    assert int(single.sum()) > 0.2 * single.numel()
    torch.testing.assert_close(pred.depth[single], expected[single], rtol=1e-5, atol=1e-4)


# ---- output conversion ------------------------------------------------------------------------

def test_inverse_and_metric_output(dpt, da):
    x = _image((64, 64), seed=2, batch=2)
    K = torch.tensor(K_of(721.5, (64, 64)), dtype=torch.float32).expand(2, 3, 3)
    with torch.no_grad():
        raw = dpt(pixel_values=(x - HALF) / HALF).predicted_depth
        assert torch.equal(HFDepthAdapter(dpt)(x, K), raw[:, 0] if raw.ndim == 4 else raw)  # converted by the core
        default = metric_depth(HFDepthAdapter(dpt), x, K)
        custom = metric_depth(HFDepthAdapter(dpt, output="inverse", scale=1e-3, shift=0.01), x, K)
        metric = metric_depth(HFDepthAdapter(dpt, output="metric"), x, K)
    torch.testing.assert_close(default, 1.0 / (KITTI_SCALE * raw + KITTI_SHIFT), rtol=1e-6, atol=1e-4)
    torch.testing.assert_close(custom, 1.0 / (1e-3 * raw + 0.01), rtol=1e-6, atol=1e-4)
    torch.testing.assert_close(metric, raw)
    assert float((custom - default).abs().max()) > 1.0
    y = _image((56, 56), seed=2, batch=2)
    with torch.no_grad():
        raw = da(pixel_values=(y - IMAGENET_MEAN) / IMAGENET_STD).predicted_depth
        inv = metric_depth(HFDepthAdapter(da, output="inverse", scale=0.5, shift=0.1), y, K)
    torch.testing.assert_close(inv, 1.0 / (0.5 * raw + 0.1), rtol=1e-6, atol=1e-6)
    for bad in ({"scale": 0.0}, {"scale": -1.0}, {"shift": -0.1}, {"scale": float("nan")}):
        with pytest.raises(ValueError, match="scale"):
            HFDepthAdapter(dpt, output="inverse", **bad)


def test_wrong_input_size_is_refused(da):
    ad = HFDepthAdapter(da)
    with pytest.raises(ValueError, match="multiples of 14"):
        ad(_image((60, 60), batch=1), None)


def test_dpt_backbone_output_is_interpolated_as_its_post_processing_does():
    pytest.importorskip("torchvision", reason="transformers' image processors need torchvision")
    from transformers import DPTImageProcessor

    model = make_dpt_dinov2()
    x = _image((56, 84), seed=4, batch=2)
    with torch.no_grad():
        out = model(pixel_values=(x - HALF) / HALF)
        assert tuple(out.predicted_depth.shape[-2:]) == (64, 96)  # 16/14 of the input
        post = DPTImageProcessor().post_process_depth_estimation(out, target_sizes=[(56, 84)] * 2)
        ref = torch.stack([r["predicted_depth"] for r in post])
        assert HFDepthAdapter(model)(x, None).shape == (2, 64, 96)  # the adapter leaves the output as it is
        got = metric_depth(HFDepthAdapter(model), x)
    assert got.shape == (2, 56, 84)
    torch.testing.assert_close(got, 1.0 / torch.clamp(KITTI_SCALE * ref + KITTI_SHIFT, min=1e-8), rtol=1e-5, atol=1e-4)


def test_forward_train_has_gradients(dpt):
    model = make_dpt(seed=3)
    ad = HFDepthAdapter(model).train()
    x = _image((64, 64), seed=6, batch=2)
    out = ad.forward_train(x, None)
    assert out.depth.shape == (2, 64, 64) and out.depth.requires_grad and out.confidence is None
    assert out.extras["raw"].shape == (2, 64, 64) and out.extras["output"] == "inverse"
    out.depth.mean().backward()
    assert any(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in ad.encoder_parameters())
    assert model.head.head[4].weight.grad is not None and float(model.head.head[4].weight.grad.abs().sum()) > 0


# ---- loading from local files -----------------------------------------------------------------

def test_from_pretrained_local_round_trip(tmp_path, dpt, da):
    x = _image((56, 56), seed=7, batch=2)
    x64 = _image((64, 64), seed=7, batch=2)
    for model, name, inp in ((dpt, "dpt", x64), (da, "da", x)):
        folder = tmp_path / name
        model.save_pretrained(folder)
        loaded = HFDepthAdapter.from_pretrained_local(folder)
        assert type(loaded.model) is type(model) and not loaded.model.training
        with torch.no_grad():
            torch.testing.assert_close(loaded(inp, None), HFDepthAdapter(model)(inp, None), rtol=1e-6, atol=1e-6)
        assert loaded.constraints == HFDepthAdapter(model).constraints
    # the image processor config in the folder sets the normalisation; options win over it
    mean, std = [0.3, 0.4, 0.5], [0.2, 0.25, 0.3]
    (tmp_path / "da" / "preprocessor_config.json").write_text(json.dumps(
        {"image_mean": mean, "image_std": std, "do_rescale": True, "rescale_factor": 1 / 255, "do_normalize": True}))
    loaded = HFDepthAdapter.from_pretrained_local(tmp_path / "da")
    with torch.no_grad():
        got = loaded(x, None)
    ref = da_direct(da, x, mean=torch.tensor(mean).view(1, 3, 1, 1), std=torch.tensor(std).view(1, 3, 1, 1))
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
    assert float((ref - da_direct(da, x)).abs().max()) > 0.5
    over = HFDepthAdapter.from_pretrained_local(tmp_path / "da", mean=[0.485, 0.456, 0.406], std=[0.229, 0.224, 0.225])
    with torch.no_grad():
        torch.testing.assert_close(over(x, None), da_direct(da, x), rtol=1e-5, atol=1e-5)


def test_from_pretrained_local_is_strict(tmp_path, da):
    from safetensors.torch import load_file, save_file

    da.save_pretrained(tmp_path)
    weights = load_file(str(tmp_path / "model.safetensors"))
    dropped = next(k for k in weights if k.startswith("head.conv3"))
    del weights[dropped]
    save_file(weights, str(tmp_path / "model.safetensors"), metadata={"format": "pt"})
    with pytest.raises(ValueError, match="missing keys.*head.conv3"):
        HFDepthAdapter.from_pretrained_local(tmp_path)
    with pytest.warns(RuntimeWarning, match="head.conv3"):
        HFDepthAdapter.from_pretrained_local(tmp_path, strict=False)


def test_hub_names_and_urls_are_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in ("Intel/dpt-large", "depth-anything/Depth-Anything-V2-Metric-Outdoor-Small-hf",
                 "https://huggingface.co/Intel/dpt-large"):
        with pytest.raises(ValueError, match="hub name or URL.*local folder"):
            HFDepthAdapter.from_pretrained_local(name)
    with pytest.raises(ValueError, match="does not exist"):
        HFDepthAdapter.from_pretrained_local(tmp_path / "missing" / "model")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="config.json"):
        HFDepthAdapter.from_pretrained_local(tmp_path / "empty")


def test_load_checkpoint_safetensors_and_bin(tmp_path, dpt):
    dpt.save_pretrained(tmp_path / "saved")
    torch.save(dpt.state_dict(), tmp_path / "weights.bin")
    x = _image((64, 64), seed=8, batch=1)
    with torch.no_grad():
        ref = HFDepthAdapter(dpt)(x, None)
    for path in (tmp_path / "saved" / "model.safetensors", tmp_path / "weights.bin"):
        fresh = HFDepthAdapter(make_dpt(seed=123))
        with torch.no_grad():
            assert float((fresh(x, None) - ref).abs().max()) > 1.0
        report = fresh.load_checkpoint(path)
        assert report.ok, str(report)
        with torch.no_grad():
            torch.testing.assert_close(fresh(x, None), ref, rtol=1e-6, atol=1e-6)


# ---- ZoeDepth and Depth Pro: the other two classes --------------------------------------------

def test_zoedepth_runs():
    torch.manual_seed(0)
    bb = BeitConfig(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64, image_size=64,
                    patch_size=16, use_relative_position_bias=True, reshape_hidden_states=False,
                    out_features=["stage1", "stage2", "stage3", "stage4"])
    cfg = ZoeDepthConfig(backbone_config=bb, neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16,
                         bottleneck_features=16, num_relative_features=8, bin_embedding_dim=8, num_attractors=[4, 2, 2, 1],
                         bin_configurations=[{"n_bins": 8, "min_depth": 0.001, "max_depth": 80.0}])
    model = ZoeDepthForDepthEstimation(cfg).eval()
    with pytest.warns(UserWarning, match="render_focal"):
        HFDepthAdapter(model)
    ad = HFDepthAdapter(model, render_focal=500.0)
    c = ad.constraints
    assert (c.stride, c.render_focal, c.aspect_range) == (32, 500.0, None)
    x = _image((64, 96), seed=9, batch=2)
    with torch.no_grad():
        torch.testing.assert_close(ad(x, None), model(pixel_values=(x - HALF) / HALF).predicted_depth)
    pred = PatchWrapper.from_adapter("hf", model, render_focal=500.0, method="full").predict(x[0], K_of(500.0, (64, 96)))
    assert pred.valid.all() and torch.isfinite(pred.depth).all() and (pred.depth > 0).all()


def _depth_pro(encoder_patch: int) -> DepthProForDepthEstimation:
    torch.manual_seed(0)
    sub = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, mlp_ratio=2, patch_size=encoder_patch,
               image_size=32, model_type="dinov2")
    cfg = DepthProConfig(patch_size=32, fusion_hidden_size=16, intermediate_hook_ids=[1, 0], intermediate_feature_dims=[8, 8],
                         scaled_images_ratios=[0.25, 0.5, 1], scaled_images_overlap_ratios=[0.0, 0.5, 0.25],
                         scaled_images_feature_dims=[16, 16, 8], merge_padding_value=1, use_fov_model=True,
                         num_fov_head_layers=2, image_model_config=dict(sub), patch_model_config=dict(sub),
                         fov_model_config=dict(sub))
    model = DepthProForDepthEstimation(cfg).eval()
    reinit(model)
    with torch.no_grad():
        model.head.layers[4].bias.fill_(0.05)
        model.fov_model.head.layers[4].weight.mul_(0.01)
        model.fov_model.head.layers[4].bias.fill_(60.0)  # about 60 degrees
    return model


def test_depth_pro_conversion_matches_its_post_processing():
    pytest.importorskip("torchvision", reason="transformers' image processors need torchvision")
    from transformers import DepthProImageProcessor

    model = _depth_pro(encoder_patch=8)  # this tiny config outputs at twice the input size
    ad = HFDepthAdapter(model, use_predicted_fov=True)
    c = ad.constraints
    assert (c.input_size, c.camera_input, c.render_focal) == ((128, 128), True, None)
    x = _image((128, 128), seed=11, batch=2)
    with torch.no_grad():
        out = model(pixel_values=(x - HALF) / HALF)
        assert tuple(out.predicted_depth.shape[-2:]) == (256, 256)
        post = DepthProImageProcessor().post_process_depth_estimation(out, target_sizes=[(128, 128)] * 2)
        ref = torch.stack([r["predicted_depth"] for r in post])
        got = metric_depth(ad, x)
    assert float(ref.std()) > 0.01 * float(ref.mean())
    torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-5)
    # with the patch camera's focal instead of the predicted one: depth = f / (W x)
    K = torch.tensor(K_of(300.0, (128, 128)), dtype=torch.float32).expand(2, 3, 3).clone()
    K[1, 0, 0] = 150.0
    with torch.no_grad():
        raw = F.interpolate(out.predicted_depth[:, None], size=(128, 128), mode="bilinear", align_corners=False)[:, 0]
        with_K = metric_depth(HFDepthAdapter(model), x, K)
    expected = 1.0 / torch.clamp(raw * 128 / K[:, 0, 0].view(-1, 1, 1), 1e-4, 1e4)
    torch.testing.assert_close(with_K, expected, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="inverse"):
        HFDepthAdapter(model, output="inverse")


def test_depth_pro_through_the_wrapper():
    model = _depth_pro(encoder_patch=16)  # output 1:1
    size = (64, 96)
    pred = PatchWrapper.from_adapter("hf", model, method="full").predict(_image(size, seed=12), K_of(120.0, size))
    assert pred.depth.shape == size and pred.valid.all()
    assert torch.isfinite(pred.depth).all() and (pred.depth > 0).all()
