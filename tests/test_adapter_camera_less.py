"""The camera-less adapters ``newcrfs``, ``dpt`` and ``depth_anything_v2`` against stand-ins of their families.

Each stand-in (tests/standins.py) is built from real layers (timm backbones with random weights) and reproduces the family's
documented API (ADAPTERS.md, and the upstream files named in each adapter's docstring): the call
``model(x)``, what it accepts, its output shape and range, its module names (encoder prefixes), and, for
DPT, the process-global activations dict. The families' own full-image recipes are computed here,
independently of the adapters, and compared with ``method="full"`` at a size the recipe does not resize.
"""

from __future__ import annotations

import functools
import json
import sys
import threading
import types
import warnings

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import require_data
from standins import DepthAnythingV2Like, make_model
from torch import nn

from patchwrap import InputConstraints, PatchWrapper
from patchwrap.adapters.depth_anything_v2 import DepthAnythingV2Adapter
from patchwrap.adapters.dpt import DPTAdapter
from patchwrap.adapters.newcrfs import NeWCRFsAdapter
from patchwrap.model.model_input import plan_model_input
from patchwrap.model.registry import get_adapter

FAMILIES = ("newcrfs", "dpt", "depth_anything_v2")
ADAPTER_CLASSES = {"newcrfs": NeWCRFsAdapter, "dpt": DPTAdapter, "depth_anything_v2": DepthAnythingV2Adapter}
KITTI_SIZE = (375, 1242)
KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
IMAGENET = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
HALF = ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5))
#: The families' encoder parameters (ADAPTERS.md; upstream's lr groups).
ENCODER_PREFIX = {"newcrfs": "backbone.", "dpt": "pretrained.", "depth_anything_v2": "pretrained."}

# ---------------------------------------------------------------------------------------------
# data and the families' own recipes (written from their documentation, not from the adapters)


@functools.cache
def _kitti_rgb() -> np.ndarray:
    folder = require_data("kitti_raw")
    entry = json.loads((folder / "manifest.json").read_text())[0]
    assert np.allclose(entry["K"], KITTI_K)
    bgr = cv2.imread(str(folder / entry["image"]), cv2.IMREAD_COLOR)
    assert bgr is not None and bgr.shape[:2] == KITTI_SIZE
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))


def kitti_rgb() -> np.ndarray:
    """A real KITTI frame, (375, 1242, 3) uint8 RGB."""
    return _kitti_rgb().copy()


def kb_crop(rgb: np.ndarray) -> tuple[np.ndarray, int, int]:
    """The KITTI benchmark crop 352 x 1216: top = H - 352, left = (W - 1216) // 2."""
    H, W = rgb.shape[:2]
    top, left = H - 352, (W - 1216) // 2
    return np.ascontiguousarray(rgb[top : top + 352, left : left + 1216]), top, left


def to_input(rgb: np.ndarray, mean, std) -> torch.Tensor:
    x = torch.from_numpy(rgb.astype(np.float32) / 255.0).permute(2, 0, 1)[None]
    return (x - torch.tensor(mean).view(1, 3, 1, 1)) / torch.tensor(std).view(1, 3, 1, 1)


def newcrfs_recipe(model, rgb_crop: np.ndarray, mean_std=IMAGENET) -> np.ndarray:
    """NeWCRFs test.py on a KB-cropped frame: RGB / 255, ImageNet normalisation, native size, (B,1,H,W)[0,0]."""
    with torch.no_grad():
        return model(to_input(rgb_crop, *mean_std))[0, 0].numpy()


def dpt_recipe(model, rgb_crop: np.ndarray, mean_std=HALF) -> np.ndarray:
    """run_monodepth.py dpt_hybrid_kitti: RGB / 255, mean/std 0.5, keep-aspect resize to multiples of 32 with
    net 1216 x 352 (the identity at 352 x 1216), z from the model built with scale/shift/invert."""
    h, w = rgb_crop.shape[:2]
    s = max(352 / h, 1216 / w)  # "minimal" keeps the scale closest to 1 that fits one side
    assert (round(h * s / 32) * 32, round(w * s / 32) * 32) == (h, w)
    with torch.no_grad():
        return model(to_input(rgb_crop, *mean_std))[0].numpy()


def depth_anything_recipe(model, rgb: np.ndarray, mean_std=IMAGENET) -> np.ndarray:
    """Depth Anything V2 infer_image(bgr, 518): RGB / 255, short side >= 518 at multiples of 14 (the identity
    at 518 x 1708), ImageNet normalisation, model(x) (B, H, W), bilinear back to (h, w)."""
    h, w = rgb.shape[:2]
    s = max(518 / h, 518 / w)
    assert (int(np.ceil(h * s / 14) * 14), int(np.ceil(w * s / 14) * 14)) == (h, w)
    with torch.no_grad():
        d = model(to_input(rgb, *mean_std))
        return F.interpolate(d[:, None], (h, w), mode="bilinear", align_corners=True)[0, 0].numpy()


def cropped_K(focal: float, left: int, top: int) -> np.ndarray:
    return np.array([[focal, 0.0, KITTI_K[0, 2] - left], [0.0, focal, KITTI_K[1, 2] - top], [0.0, 0.0, 1.0]])


def recipe_case(family: str):
    """(model, image, K, recipe output, its normalisation, another family's) at a size the recipe keeps."""
    model = make_model(family)
    rgb = kitti_rgb()
    if family == "depth_anything_v2":
        big = cv2.resize(rgb, (1716, 518), interpolation=cv2.INTER_AREA)  # a KITTI frame at short side 518
        img = np.ascontiguousarray(big[:, 4:1712])
        K = np.array([[1001.5, 0.0, 853.5], [0.0, 1001.5, 258.5], [0.0, 0.0, 1.0]])
        return model, img, K, depth_anything_recipe(model, img), IMAGENET, HALF
    img, top, left = kb_crop(rgb)
    if family == "newcrfs":
        return model, img, cropped_K(715.0, left, top), newcrfs_recipe(model, img), IMAGENET, HALF
    return model, img, cropped_K(721.5, left, top), dpt_recipe(model, img), HALF, IMAGENET


# ---------------------------------------------------------------------------------------------
# the stand-ins themselves


@pytest.mark.parametrize("family", FAMILIES)
def test_stand_in_follows_the_family_api(family):
    model = make_model(family)
    x = to_input(kitti_rgb()[-224:, 300:748], *(HALF if family == "dpt" else IMAGENET))
    if family == "depth_anything_v2":
        x = x[..., :210, :434]
    with torch.no_grad():
        a = model(x)
        b = model(torch.flip(x, dims=[-1]))
    expected = (1, 1, *x.shape[-2:]) if family == "newcrfs" else (1, *x.shape[-2:])
    assert tuple(a.shape) == expected
    upper = {"newcrfs": 80.0, "dpt": 1 / 0.00579, "depth_anything_v2": 80.0}[family]
    assert torch.all(a > 0) and torch.all(a <= upper)
    assert float(a.std()) > 0.2, "a constant map would make every comparison meaningless"
    assert float((a - torch.flip(b, dims=[-1])).abs().max()) > 0.1, "the output must depend on the input"
    bad = x[..., :-1, :] if family != "depth_anything_v2" else x[..., :-2, :]
    with pytest.raises(AssertionError):
        model(bad)


# ---------------------------------------------------------------------------------------------
# constraints and options


@pytest.mark.parametrize("family,options,focal,stride,pad", [
    ("newcrfs", {}, 715.0, 32, IMAGENET[0]),
    ("newcrfs", {"domain": "nyu"}, 518.8579, 32, IMAGENET[0]),
    ("dpt", {}, 721.5, 32, HALF[0]),
    ("dpt", {"domain": "nyu"}, 518.8579, 32, HALF[0]),
    ("depth_anything_v2", {}, 1001.5, 14, IMAGENET[0]),
    ("depth_anything_v2", {"domain": "indoor"}, 598.0, 14, IMAGENET[0]),
])
def test_default_constraints_and_domain_presets(family, options, focal, stride, pad):
    kw = {"max_depth": {"nyu": 10.0, "indoor": 20.0}.get(options.get("domain"), 80.0)} if family != "dpt" else {}
    if family == "dpt" and options.get("domain") == "nyu":
        kw = {"scale": 0.000305, "shift": 0.1378}
    model = make_model(family, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a consistent model and domain warn about nothing
        c = ADAPTER_CLASSES[family](model, **options).constraints
        wrapper = PatchWrapper.from_adapter(family, model, **options)
    assert c.render_focal == focal and c.stride == stride and c.pad_value == pad
    assert c.canonical_focal is None and not c.camera_input
    assert wrapper.constraints == c and get_adapter(family) is ADAPTER_CLASSES[family]


@pytest.mark.parametrize("family", FAMILIES)
def test_focal_option_and_explicit_constraints(family):
    model = make_model(family)
    adapter = ADAPTER_CLASSES[family](model, focal=707.0493)
    assert adapter.constraints.render_focal == 707.0493
    assert adapter.constraints.stride == (14 if family == "depth_anything_v2" else 32)
    own = InputConstraints(stride=64, render_focal=800.0)
    assert ADAPTER_CLASSES[family](model, constraints=own).constraints is own
    with pytest.raises(ValueError, match="domain"):
        ADAPTER_CLASSES[family](model, domain="mars")
    with pytest.raises(ValueError, match="focal"):
        ADAPTER_CLASSES[family](model, focal=-1.0)


@pytest.mark.parametrize("family,model_kw,options,other", [
    ("newcrfs", {"max_depth": 10.0}, {}, "nyu"),
    ("newcrfs", {"max_depth": 80.0}, {"domain": "nyu"}, "kitti"),
    ("dpt", {"scale": 0.000305, "shift": 0.1378}, {}, "nyu"),
    ("depth_anything_v2", {"max_depth": 20.0}, {}, "indoor"),
    ("depth_anything_v2", {"max_depth": 80.0}, {"domain": "indoor"}, "outdoor"),
])
def test_a_model_of_the_other_domain_is_flagged(family, model_kw, options, other):
    with pytest.warns(UserWarning, match=f"domain='{other}'"):
        ADAPTER_CLASSES[family](make_model(family, **model_kw), **options)


# ---------------------------------------------------------------------------------------------
# method="full" equals the family's own recipe


@pytest.mark.parametrize("family", FAMILIES)
def test_full_image_equals_the_family_recipe(family):
    model, img, K, expected, norm, other_norm = recipe_case(family)
    wrapper = PatchWrapper.from_adapter(family, model, method="full")
    assert wrapper.constraints.render_focal == K[1, 1]  # so that the full path does not resize
    model.seen.clear()
    pred = wrapper.predict(img, K)
    assert [tuple(x.shape) for x in model.seen] == [(1, 3, *img.shape[:2])]
    assert pred.valid.all()
    np.testing.assert_allclose(pred.depth, expected, rtol=1e-5, atol=1e-5)
    # the network saw the recipe's input, which another family's normalisation would have changed
    torch.testing.assert_close(model.seen[0], to_input(img, *norm), rtol=1e-6, atol=1e-6)
    assert float((to_input(img, *other_norm) - model.seen[0]).abs().max()) > 0.1


@pytest.mark.parametrize("family", FAMILIES)
def test_full_path_resizes_to_the_render_focal_and_pads_with_the_mean(family):
    """On a part of a native frame (f = 721.5377) the core resizes by render_focal / f and pads to the
    stride with pad_value; the pad must reach the network as 0 (the normalisation mean)."""
    model = make_model(family)
    adapter = ADAPTER_CLASSES[family](model)
    c = adapter.constraints
    img = np.ascontiguousarray(kitti_rgb()[150:, 400:900])  # principal point inside the part
    K = KITTI_K.copy()
    K[0, 2] -= 400
    K[1, 2] -= 150
    pred = PatchWrapper(adapter, method="full").predict(img, K)
    (x,) = model.seen
    s = c.render_focal / KITTI_K[1, 1]
    hr, wr = round(img.shape[0] * s), round(img.shape[1] * s)
    H_in, W_in = -(-hr // c.stride) * c.stride, -(-wr // c.stride) * c.stride
    assert tuple(x.shape) == (1, 3, H_in, W_in)
    top, left = (H_in - hr) // 2, (W_in - wr) // 2
    assert top > 0 or left > 0
    border = torch.ones(H_in, W_in, dtype=torch.bool)
    border[top : top + hr, left : left + wr] = False
    assert torch.all(x[0][:, border] == 0)
    assert float(x[0][:, ~border].abs().mean()) > 0.1
    assert pred.valid.all() and np.isfinite(pred.depth).all() and (pred.depth > 0).all()


# ---------------------------------------------------------------------------------------------
# patches: crop and warp, varying batch sizes, render focal


@pytest.mark.parametrize("method", ["warp", "crop"])
@pytest.mark.parametrize("family", FAMILIES)
def test_patch_predictions_run_at_the_render_focal(family, method):
    model = make_model(family)
    wrapper = PatchWrapper.from_adapter(family, model, method=method)
    n = len(wrapper.plan(KITTI_SIZE, KITTI_K))
    assert n >= 2
    rgb = kitti_rgb()
    images = [rgb] if n >= 3 else [rgb, np.ascontiguousarray(rgb[:, ::-1])]  # at least 3 patches in all
    total = n * len(images)
    # the patches go through in batches of total - 1 and 1: varying batch sizes
    wrapper.settings = wrapper.settings.model_copy(update={"batch_size": total - 1})  # keeps the planned layout
    c = wrapper.constraints
    batch = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous()
    pred = wrapper.predict(batch, KITTI_K)
    layout = pred.layout[0]
    assert len(layout) == n
    assert [x.shape[0] for x in model.seen] == [total - 1, 1]
    assert all(tuple(x.shape[-2:]) == layout.patch_size for x in model.seen)  # no resize before the network
    assert plan_model_input(layout.patch_size, c).is_identity
    assert layout.patch_size[0] % c.stride == 0 and layout.patch_size[1] % c.stride == 0
    # warp patches are rendered at the render focal; crops keep the image focal (README: f' = f)
    expected_focal = c.render_focal if method == "warp" else KITTI_K[0, 0]
    assert all(p.focal == pytest.approx(expected_focal) for p in layout)
    depth, valid = pred.depth.numpy(), pred.valid.numpy()
    assert valid[0].mean() > 0.8
    assert np.isfinite(depth).all() and (depth[valid] > 0).all() and (depth[~valid] == 0).all()
    assert depth[0][valid[0]].std() > 0.2
    if method == "crop":  # r_z = 1: image depth = patch depth, inside the family's range
        upper = {"newcrfs": 80.0, "dpt": 1 / 0.00579, "depth_anything_v2": 80.0}[family]
        assert depth[valid].max() <= upper


@pytest.mark.parametrize("family", FAMILIES)
def test_kitti_default_layout_meets_constraints_and_covers_80_percent(family):
    adapter = ADAPTER_CLASSES[family](make_model(family))
    c = adapter.constraints
    layout = PatchWrapper(adapter).plan(KITTI_SIZE, KITTI_K)
    h, w = layout.patch_size
    identity = plan_model_input(layout.patch_size, c).is_identity
    assert layout.method == "warp"
    assert h % c.stride == 0 and w % c.stride == 0
    assert all(p.focal == c.render_focal for p in layout)
    assert identity
    assert layout.coverage >= 0.80


# ---------------------------------------------------------------------------------------------
# training path and parameter groups


@pytest.mark.parametrize("family", FAMILIES)
def test_forward_train_has_gradients_and_matches_inference(family):
    model = make_model(family)
    adapter = ADAPTER_CLASSES[family](model)
    stride = adapter.constraints.stride
    h, w = 3 * stride, 4 * stride
    images = torch.from_numpy(kitti_rgb()[-h:, 400 : 400 + w].astype(np.float32) / 255).permute(2, 0, 1)[None]
    images = torch.cat([images, images.flip(-1)])
    K = torch.eye(3).repeat(2, 1, 1)
    with torch.no_grad():
        ref = adapter(images, K)
    out = adapter.forward_train(images, K)
    assert tuple(out.depth.shape) == (2, h, w) and out.depth.dtype == torch.float32 and out.depth.requires_grad
    torch.testing.assert_close(out.depth, ref, rtol=1e-5, atol=1e-5)
    out.depth.log().mean().backward()
    enc, dec = adapter.encoder_parameters(), adapter.decoder_parameters()
    prefix = ENCODER_PREFIX[family]
    names = dict(model.named_parameters())
    assert {id(p) for p in enc} == {id(p) for n, p in names.items() if n.startswith(prefix)} and enc
    assert {id(p) for p in dec} == {id(p) for n, p in names.items() if not n.startswith(prefix)} and dec
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in enc)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in dec)


@pytest.mark.parametrize("family", FAMILIES)
def test_input_goes_to_the_model_dtype_and_bad_sizes_are_refused(family):
    model = make_model(family).double()
    adapter = ADAPTER_CLASSES[family](model)
    stride = adapter.constraints.stride
    images = torch.rand(1, 3, 2 * stride, 3 * stride)
    out = adapter(images, torch.eye(3)[None])
    assert model.seen[-1].dtype == torch.float64 and out.dtype == torch.float32
    mean, std = IMAGENET if family != "dpt" else HALF
    expected = (images.double() - torch.tensor(mean, dtype=torch.float64).view(1, 3, 1, 1)) / torch.tensor(
        std, dtype=torch.float64).view(1, 3, 1, 1)
    torch.testing.assert_close(model.seen[-1], expected, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match=f"multiples of {stride}"):
        adapter(torch.rand(1, 3, 2 * stride + 1, 3 * stride), torch.eye(3)[None])


def test_inputs_follow_the_model_to_its_device_and_dtype():
    """The adapters feed the model on the device and in the dtype of its parameters (whatever the images')."""
    from patchwrap.adapters._common import normalised

    model = nn.Conv2d(3, 1, 1).to(device="meta", dtype=torch.float16)
    x = normalised(torch.rand(1, 3, 14, 28), model, *IMAGENET, 14, "test")
    assert x.device.type == "meta" and x.dtype == torch.float16


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("family", FAMILIES)
def test_cpu_images_with_a_cuda_model(family):
    model = make_model(family)
    adapter = ADAPTER_CLASSES[family](model)
    stride = adapter.constraints.stride
    images, K = torch.rand(2, 3, 4 * stride, 6 * stride), torch.eye(3).repeat(2, 1, 1)
    with torch.no_grad():
        ref = adapter(images, K)
        adapter.cuda()
        out = adapter(images, K)
    assert model.seen[-1].device.type == "cuda" and out.device.type == "cpu"
    torch.testing.assert_close(out, ref, rtol=1e-3, atol=1e-3)


# ---------------------------------------------------------------------------------------------
# family quirks


def test_dpt_inverse_depth_output_option():
    raw = make_model("dpt", invert=False)
    metric = make_model("dpt")
    assert all(torch.equal(a, b) for a, b in zip(raw.state_dict().values(), metric.state_dict().values()))
    images = torch.rand(2, 3, 64, 96)
    K = torch.eye(3).repeat(2, 1, 1)
    with torch.no_grad():
        z_adapter = DPTAdapter(raw, output="inverse_depth")(images, K)
        z_model = DPTAdapter(metric)(images, K)
        nyu = DPTAdapter(raw, output="inverse_depth", domain="nyu")(images, K)
    torch.testing.assert_close(z_adapter, z_model, rtol=1e-5, atol=1e-4)
    assert float(z_model.std()) > 0.1
    assert float((nyu - z_adapter).abs().max()) > 1.0  # NYU's scale and shift are other numbers
    with pytest.raises(ValueError, match="invert=False"):
        DPTAdapter(raw)
    with pytest.raises(ValueError, match="invert=True"):
        DPTAdapter(metric, output="inverse_depth")


def test_dpt_lock_keeps_concurrent_calls_apart():
    """Two DPT models, two adapters, two threads: upstream's shared activations dict would mix their
    features; the adapters' class-wide lock makes the results those of sequential calls."""
    models = [make_model("dpt", seed=s, delay=0.05) for s in (1, 2)]
    adapters = [DPTAdapter(m) for m in models]
    gen = torch.Generator().manual_seed(0)
    images = [torch.rand(1, 3, 64, 96, generator=gen) for _ in range(2)]
    K = torch.eye(3)[None]

    def concurrently(fns):
        out: list = [None, None]
        barrier = threading.Barrier(2)

        def run(i):
            barrier.wait()
            with torch.no_grad():
                out[i] = fns[i]()

        threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return out

    with torch.no_grad():
        sequential = [adapters[i](images[i], K) for i in range(2)]
    together = concurrently([lambda i=i: adapters[i](images[i], K) for i in range(2)])
    for a, b in zip(sequential, together):
        assert torch.equal(a, b)
    assert DPTAdapter._forward_lock is DPTAdapter(models[0])._forward_lock
    # without the lock the stand-in's shared dict does mix them: the check above can fail
    mean, std = HALF
    raw = [(x - mean[0]) / std[0] for x in images]
    unguarded = concurrently([lambda i=i: models[i](raw[i]) for i in range(2)])
    assert any(not torch.allclose(a, b) for a, b in zip(sequential, unguarded))


def test_depth_anything_avoids_the_cuda_choice_of_image2tensor(monkeypatch):
    """image2tensor would move the input to CUDA whenever CUDA exists: the adapter never uses it and feeds
    the model on its own device, so a CPU model works on a CUDA machine."""
    model = make_model("depth_anything_v2")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    try:
        helper_device = model.image2tensor(kitti_rgb()[:, :, ::-1].copy())[0].device.type
    except (AssertionError, RuntimeError):  # torch without CUDA, or no driver: the move to CUDA failed
        helper_device = "cuda"
    assert helper_device == "cuda"  # the quirk the adapter must avoid
    calls = model.numpy_helper_calls
    img = np.ascontiguousarray(kitti_rgb()[-140:, 400:820])
    K = np.array([[1001.5, 0.0, 209.5], [0.0, 1001.5, 69.5], [0.0, 0.0, 1.0]])  # no resize in the full path
    pred = PatchWrapper.from_adapter("depth_anything_v2", model, method="full").predict(img, K)
    assert model.numpy_helper_calls == calls
    assert [x.device.type for x in model.seen] == ["cpu"]
    with torch.no_grad():
        expected = model(to_input(img, *IMAGENET))[0].numpy()
    np.testing.assert_allclose(pred.depth, expected, rtol=1e-5, atol=1e-5)


def test_depth_anything_xformers_failure_on_cpu_says_what_to_do(monkeypatch):
    fake = types.ModuleType("fake_dinov2_attention")
    fake.XFORMERS_AVAILABLE = True
    monkeypatch.setitem(sys.modules, "fake_dinov2_attention", fake)

    class MemEffAttention(nn.Module):
        def forward(self, x):
            raise NotImplementedError("No operator found for `memory_efficient_attention_forward` with inputs on cpu")

    MemEffAttention.__module__ = "fake_dinov2_attention"

    class WithXformers(DepthAnythingV2Like):
        def __init__(self):
            super().__init__()
            self.pretrained.attn_like = MemEffAttention()

        def forward(self, x):
            return self.pretrained.attn_like(x)

    adapter = DepthAnythingV2Adapter(WithXformers())
    images, K = torch.rand(1, 3, 28, 42), torch.eye(3)[None]
    with pytest.raises(RuntimeError, match="xformers") as info:
        adapter(images, K)
    assert isinstance(info.value.__cause__, NotImplementedError)
    fake.XFORMERS_AVAILABLE = False
    with pytest.raises(NotImplementedError):  # other failures pass through unchanged
        adapter(images, K)


# ---------------------------------------------------------------------------------------------
# checkpoints


def _optimizer_state(model):
    opt = torch.optim.Adam(model.parameters(), lr=1e-5)
    size = (28, 56) if isinstance(model, DepthAnythingV2Like) else (32, 64)
    model(torch.zeros(1, 3, *size)).mean().backward()
    opt.step()
    model.zero_grad()
    return opt.state_dict()


def _layouts(family: str, model: nn.Module):
    """The family's checkpoint layouts: (file name, writer)."""
    state = model.state_dict()
    module = {f"module.{k}": v for k, v in state.items()}
    if family == "newcrfs":  # train.py: {'global_step', 'model' (DataParallel keys), 'optimizer', ...}
        full = {"global_step": 5000, "model": module, "optimizer": _optimizer_state(make_model(family, seed=9))}
        return [("model_kittieigen.ckpt", lambda p: torch.save(full, p)), ("newcrfs.pth", lambda p: torch.save(full, p))]
    if family == "dpt":  # base_model.load: plain, or ['model'] when 'optimizer' is there
        train = {"model": state, "optimizer": _optimizer_state(make_model(family, seed=9))}
        return [("dpt_hybrid_kitti.pt", lambda p: torch.save(state, p)), ("dpt_train.pth", lambda p: torch.save(train, p))]
    from safetensors.torch import save_file

    train = {"model": module, "optimizer": _optimizer_state(make_model(family, seed=9)), "epoch": 3}
    return [("depth_anything_v2_metric_vkitti_vits.pth", lambda p: torch.save(state, p)),
            ("depth_anything_v2_metric_vkitti_vits.safetensors",
             lambda p: save_file({k: v.contiguous() for k, v in state.items()}, str(p))),
            ("latest.pth", lambda p: torch.save(train, p))]


@pytest.mark.parametrize("family", FAMILIES)
def test_checkpoint_round_trips(family, tmp_path):
    source = make_model(family, seed=1)
    size = (56, 84) if family == "depth_anything_v2" else (64, 96)
    images, K = torch.rand(1, 3, *size, generator=torch.Generator().manual_seed(0)), torch.eye(3)[None]
    with torch.no_grad():
        expected = ADAPTER_CLASSES[family](source)(images, K)
    for name, write in _layouts(family, source):
        path = tmp_path / name
        write(path)
        target = make_model(family, seed=2)
        adapter = ADAPTER_CLASSES[family](target)
        with torch.no_grad():
            assert not torch.allclose(adapter(images, K), expected)
        report = adapter.load_checkpoint(path)
        assert report.ok and report.loaded == len(target.state_dict()), f"{name}: {report}"
        for k, v in source.state_dict().items():
            assert torch.equal(target.state_dict()[k], v), f"{name}: {k}"
        with torch.no_grad():
            torch.testing.assert_close(adapter(images, K), expected, rtol=0, atol=0)


@pytest.mark.parametrize("family", FAMILIES)
def test_checkpoint_mismatch_report(family, tmp_path):
    model = make_model(family)
    state = dict(model.state_dict())
    enc = next(k for k in state if k.startswith(ENCODER_PREFIX[family]) and k.endswith("weight"))
    dec = next(k for k in state if not k.startswith(ENCODER_PREFIX[family]) and k.endswith("weight"))
    state[enc] = torch.zeros(3, 5)
    del state[dec]
    state["head.extra.weight"] = torch.zeros(2)
    wrapped = {"model": {f"module.{k}": v for k, v in state.items()}, "optimizer": {}} if family != "dpt" else \
        {"model": state, "optimizer": {}}
    path = tmp_path / "bad.pth"
    torch.save(wrapped, path)
    adapter = ADAPTER_CLASSES[family](model)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(ValueError, match="strict=True") as info:
        adapter.load_checkpoint(path)
    text = str(info.value)
    assert f"1 missing from the checkpoint: {dec}" in text
    assert "1 unexpected in the checkpoint: head.extra.weight" in text
    assert f"{enc} (3, 5) vs model {tuple(before[enc].shape)}" in text
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in before.items())  # strict loads nothing
    report = adapter.load_checkpoint(path, strict=False)
    assert report.missing == [dec] and report.unexpected == ["head.extra.weight"]
    assert report.mismatched == [(enc, (3, 5), tuple(before[enc].shape))]
    assert report.loaded == len(before) - 2


@pytest.mark.parametrize("family, budget", [("newcrfs", 352 * 1216), ("dpt", 352 * 1216),
                                            ("depth_anything_v2", 518 * 1036)])
def test_adapters_declare_their_training_pixel_count(family, budget):
    adapter = ADAPTER_CLASSES[family](make_model(family))
    assert adapter.constraints.pixel_budget == budget
    big = np.array([[721.5377, 0.0, 1199.5], [0.0, 721.5377, 599.5], [0.0, 0.0, 1.0]])
    h, w = PatchWrapper(adapter).plan((1200, 2400), big).patch_size
    assert h * w <= budget
