"""Stand-ins of third-party depth models, shared by the adapter tests and the fine-tuning tests.

Test modules import them from here (``from standins import FakeCamera``), never from one another: pytest
puts tests/ on ``sys.path`` (rootdir import mode ``prepend``, as for ``conftest``), and conftest.py registers
this module for assertion rewriting, as the test modules it came from were. Each stand-in reproduces its
family's documented API and quirks; what it follows, and at which upstream commit, is in the docstring of
the adapter test that exercises it:
- ``FakeCamera``, ``StandInUniDepth``: UniDepth V1/V2 (tests/test_adapter_unidepth.py);
- ``StandInMetric3D``: Metric3D v1/v2 (tests/test_adapter_metric3d.py);
- ``make_model`` (``NewCRFsLike``, ``DPTLike``, ``DepthAnythingV2Like``): NeWCRFs, DPT, Depth Anything V2
  (tests/test_adapter_camera_less.py);
- ``make_dpt``: the real ``transformers`` DPT class from a tiny config (tests/test_adapter_hf.py; imports
  transformers only when called).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import cv2
import numpy as np
import timm
import torch
import torch.nn.functional as F
from torch import nn

from patchwrap.adapters.unidepth import IMAGENET_MEAN, IMAGENET_STD

if TYPE_CHECKING:
    from transformers import DPTForDepthEstimation

#: ImageNet mean and std (0-1 RGB), as Depth Anything V2's ``image2tensor`` normalises.
IMAGENET = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))


# --------------------------------------------------------------------------------------------------
# UniDepth


class FakeCamera:
    """What the adapter relies on from ``unidepth.utils.camera``: ``Pinhole(K=...)`` shares K's storage;
    ``crop`` / ``resize`` edit it in place; ``torch.cat`` of cameras is a batch whose members keep their
    own K; rays of one camera are computed for a batch of 1, so a (B, 3, 3) K fails for B > 1."""

    def __init__(self, K=None, members=None):
        self.members = members
        self.K = K if members is None else torch.cat([m.K for m in members])

    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):
        if func is torch.cat:
            flat = []
            for c in args[0]:
                flat.extend(c.members if c.members is not None else [c])
            return FakeCamera(members=flat)
        return NotImplemented

    def _each(self):
        return self.members if self.members is not None else [self]

    def crop(self, left, top):
        for c in self._each():
            c.K[..., 0, 2] -= left
            c.K[..., 1, 2] -= top
        return FakeCamera(members=self.members) if self.members is not None else self

    def resize(self, factor):
        for c in self._each():
            c.K[..., :2, :] *= factor
        return FakeCamera(members=self.members) if self.members is not None else self

    def get_rays(self, shapes):
        b, h, w = shapes
        if self.members is not None:
            return torch.cat([m.get_rays((1, h, w)) for m in self.members])
        ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
        uv = torch.stack([xs, ys, torch.ones_like(xs)]).reshape(1, 3, -1)
        rays = (torch.inverse(self.K.float()) @ uv).reshape(1, 3, h, w)  # fails for a batched K
        return rays / rays.square().sum(1, keepdim=True).sqrt()


def _rays_from(K, h, w):
    ys, xs = torch.meshgrid(torch.arange(h, dtype=K.dtype) + 0.5, torch.arange(w, dtype=K.dtype) + 0.5, indexing="ij")
    uv = torch.stack([xs, ys, torch.ones_like(xs)]).reshape(1, 3, -1)
    rays = (torch.inverse(K) @ uv).reshape(K.shape[0], 3, h, w)
    return rays / rays.square().sum(1, keepdim=True).sqrt()


class PixelEncoder(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.patch_embed = torch.nn.Conv2d(3, 16, 14, stride=14)
        self.block = torch.nn.Conv2d(16, 16, 3, padding=1)

    def forward(self, x):
        if x.shape[-2] % 14 or x.shape[-1] % 14:
            raise ValueError(f"input {tuple(x.shape[-2:])} is not a multiple of the patch size 14")
        f = F.gelu(self.patch_embed(x))
        return f + F.gelu(self.block(f))


class PixelDecoder(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.depth_head = torch.nn.Conv2d(16, 1, 3, padding=1)
        self.confidence_head = torch.nn.Conv2d(16, 1, 1)
        self.camera_head = torch.nn.Linear(16, 4)

    def forward(self, f, size):
        h, w = size
        up = lambda t: F.interpolate(t, size=size, mode="bilinear", align_corners=False)  # noqa: E731
        logr = up(0.7 * torch.tanh(self.depth_head(f))) + math.log(20.0)
        logc = up(torch.tanh(self.confidence_head(f)))
        p = torch.tanh(self.camera_head(f.mean((2, 3))))
        K = torch.zeros(f.shape[0], 3, 3, dtype=f.dtype)
        K[:, 0, 0] = w * (0.9 + 0.2 * p[:, 0])
        K[:, 1, 1] = K[:, 0, 0] * (1 + 0.05 * p[:, 1])
        K[:, 0, 2] = w / 2 + 0.05 * w * p[:, 2]
        K[:, 1, 2] = h / 2 + 0.05 * h * p[:, 3]
        K[:, 2, 2] = 1.0
        return logr, logc, K


class StandInUniDepth(torch.nn.Module):
    """UniDepth V2 (``version="v2"``) or V1 as documented above, with ``calls`` recording each call."""

    def __init__(self, version="v2", seed=0):
        super().__init__()
        torch.manual_seed(seed)
        self.version = version
        self.pixel_encoder = PixelEncoder()
        self.pixel_decoder = PixelDecoder()
        if version == "v2":
            self.shape_constraints = {"ratio_bounds": [0.5, 2.5], "pixels_min": 200000, "pixels_max": 600000,
                                      "shape_mult": 14}
        else:
            self.image_shape = [462, 616]
        self.calls = []

    @property
    def device(self):
        return next(self.parameters()).device

    def encode_decode(self, inputs, image_metas=()):
        x = inputs["image"]
        B, _, H, W = x.shape
        cam = inputs["camera"] if self.version == "v1" else inputs.get("camera")
        self.calls.append(("encode_decode", None if cam is None else cam.K.detach().clone(), (H, W)))
        if cam is not None:
            inputs["rays"] = cam.get_rays((B, H, W))
        logr, logc, K_pred = self.pixel_decoder(self.pixel_encoder(x), (H, W))
        if self.version == "v2" and cam is not None:
            rays, f_used = inputs["rays"], cam.K[:, 0, 0].float()
        else:
            rays, f_used = _rays_from(K_pred, H, W), K_pred[:, 0, 0]
        radius = torch.exp(logr) * (f_used / 500.0).view(-1, 1, 1, 1)
        points = rays * radius
        out = {"depth": points[:, 2:3], "points": points, "rays": rays, "intrinsics": K_pred}
        if self.version == "v2":
            out.update(radius=radius, confidence=torch.exp(logc))
        return inputs, out

    @torch.no_grad()
    def infer(self, rgb, camera=None, normalize=True):
        return self._infer_v2(rgb, camera) if self.version == "v2" else self._infer_v1(rgb, camera)

    def _infer_v2(self, rgb, camera):
        if rgb.ndim == 3:
            rgb = rgb[None]
        if isinstance(camera, torch.Tensor):
            camera = FakeCamera(K=camera)  # shares the caller's storage, as upstream's Pinhole(K=camera)
        self.calls.append(("infer", None if camera is None else camera.K.clone(), tuple(rgb.shape[-2:])))
        B, _, H, W = rgb.shape
        lo_r, hi_r = self.shape_constraints["ratio_bounds"]
        p_lo, p_hi = self.shape_constraints["pixels_min"], self.shape_constraints["pixels_max"]
        if getattr(self, "resolution_level", None) is not None:
            step = (p_hi - p_lo) / 10
            p_lo, p_hi = p_lo + self.resolution_level * step, p_lo + (self.resolution_level + 1) * step
        t = min(hi_r, max(lo_r, W / H))
        if W / H > t:
            Hp, Wp = int(W / t), W
            pt, pl = (Hp - H) // 2, 0
        else:
            Hp, Wp = H, int(H * t)
            pt, pl = 0, (Wp - W) // 2
        pb, pr = Hp - H - pt, Wp - W - pl
        s = (min(p_hi, max(p_lo, Hp * Wp)) / (Hp * Wp)) ** 0.5
        nh, nw = math.ceil(int(Hp * s) / 14) * 14, math.ceil(int(Wp * s) / 14) * 14
        mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
        x = (rgb.float() / 255.0 - mean) / std
        x = F.interpolate(F.pad(x, (pl, pr, pt, pb), value=0.0), size=(nh, nw), mode="bilinear", align_corners=False)
        if camera is not None:
            camera = camera.crop(left=-pl, top=-pt).resize(s)
        _, o = self.encode_decode({"image": x, "camera": camera}, [])

        def post(t):
            t = F.interpolate(t, size=(Hp, Wp), mode="bilinear", align_corners=False)
            return t[..., pt : Hp - pb, pl : Wp - pr]

        points = post(o["points"])
        K_pred = o["intrinsics"].clone()
        K_pred[:, :2, :] /= s
        K_pred[:, 0, 2] -= pl
        K_pred[:, 1, 2] -= pt
        return {"depth": points[:, 2:3], "points": points, "radius": points.square().sum(1, keepdim=True).sqrt(),
                "confidence": post(o["confidence"]), "rays": post(o["rays"]), "intrinsics": K_pred}

    def _infer_v1(self, rgbs, intrinsics=None):
        if rgbs.ndim == 3:
            rgbs = rgbs[None]
        if intrinsics is not None and intrinsics.ndim == 2:
            intrinsics = intrinsics[None]
        self.calls.append(("infer", None if intrinsics is None else intrinsics.clone(), tuple(rgbs.shape[-2:])))
        B, _, H, W = rgbs.shape
        if rgbs.max() > 5 or rgbs.dtype == torch.uint8:
            rgbs = rgbs.float() / 255
        if rgbs.min() >= 0 and rgbs.max() <= 1:
            rgbs = (rgbs - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
        Hc, Wc = self.image_shape
        ratio = Hc / H if Wc / Hc > W / H else Wc / W
        h, w = math.ceil(H * ratio - 0.5), math.ceil(W * ratio - 0.5)
        pt, pl = (Hc - h) // 2, (Wc - w) // 2
        x = F.interpolate(rgbs, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
        x = F.pad(x, (pl, Wc - w - pl, pt, Hc - h - pt), value=0.0)
        f = self.pixel_encoder(x)
        logr, _, K_pred = self.pixel_decoder(f, (Hc, Wc))
        if intrinsics is not None:
            K_in = intrinsics.clone()
            K_in[:, :2, :2] *= ratio
            K_in[:, 0, 2] = K_in[:, 0, 2] * ratio + pl
            K_in[:, 1, 2] = K_in[:, 1, 2] * ratio + pt
        else:
            K_in = K_pred
        rays = _rays_from(K_in.float(), Hc, Wc)
        z = (torch.exp(logr) * (K_in[:, 0, 0].float() / 500.0).view(-1, 1, 1, 1) * rays)[:, 2:3]
        z = F.interpolate(z[..., pt : pt + h, pl : pl + w], size=(H, W), mode="bilinear", align_corners=False)
        return {"depth": z, "intrinsics": K_pred, "points": z * rays.new_ones(1, 3, 1, 1)}

# --------------------------------------------------------------------------------------------------
# Metric3D


class _UpstreamBins:
    """The upstream decoders' depth bins, quirks included (device "cuda" hard-coded, sized by the batch)."""

    num_depth_regressor_anchor: int
    min_val: float
    max_val: float

    def get_bins(self, bins_num):
        v = torch.linspace(math.log(self.min_val), math.log(self.max_val), bins_num, device="cuda")
        return torch.exp(v)

    def register_depth_expectation_anchor(self, bins_num, B):
        bins = self.get_bins(bins_num).unsqueeze(0).repeat(B, 1)
        self.register_buffer("depth_expectation_anchor", bins, persistent=False)

    def expectation(self, prob):
        B = prob.shape[0]
        if "depth_expectation_anchor" not in self._buffers:
            self.register_depth_expectation_anchor(self.num_depth_regressor_anchor, B)
        anchor = self.depth_expectation_anchor[:B, ...]
        return torch.sum(prob * anchor.view(*anchor.shape, 1, 1), 1).unsqueeze(1)


class TinyViTEncoder(nn.Module):
    """Patch embedding at 1/14 (a ViT's), a 1/28 level and a full-resolution stem."""

    def __init__(self, c: int = 24) -> None:
        super().__init__()
        self.patch_embed = nn.Conv2d(3, c, 14, stride=14)
        self.block = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.GELU())
        self.down = nn.Conv2d(c, c, 2, stride=2)
        self.stem = nn.Conv2d(3, 1, 3, padding=1)

    def forward(self, x):
        f14 = self.block(self.patch_embed(x))
        return [self.stem(x), f14, self.down(f14)]


class TinyRAFTDecoder(_UpstreamBins, nn.Module):
    """v2-like: 256 log bins in [0.1, 200], a few refinement steps, clamp like upstream."""

    num_depth_regressor_anchor = 256
    min_val, max_val = 0.1, 200.0
    iters = 2

    def __init__(self, c: int = 24) -> None:
        super().__init__()
        self.fuse = nn.Conv2d(c, c, 3, padding=1)
        self.depth_regressor = nn.Conv2d(c, self.num_depth_regressor_anchor, 1)
        self.update = nn.Conv2d(c + 1, 1, 3, padding=1)
        self.conf_head = nn.Conv2d(c, 1, 1)
        self.normal_head = nn.Conv2d(c, 4, 1)
        self.relu = nn.ReLU()
        with torch.no_grad():  # random bins otherwise average to a near-constant depth
            self.depth_regressor.weight.mul_(8.0)

    def clamp(self, x):
        y = self.relu(x - self.min_val) + self.min_val
        return self.max_val - self.relu(self.max_val - y)

    def forward(self, features, **kwargs):
        f1, f14, f28 = features
        size = f1.shape[-2:]
        x = torch.relu(self.fuse(f14 + F.interpolate(f28, size=f14.shape[-2:], mode="nearest")))
        d = self.expectation(self.depth_regressor(x).softmax(dim=1))
        detail = torch.exp(0.3 * torch.tanh(f1))  # full-resolution texture, so resampling details show

        def up(t):
            return F.interpolate(t, size=size, mode="bilinear", align_corners=False)

        conf = self.conf_head(x)
        preds, confs = [], []
        if self.training:
            preds.append(self.clamp(up(d) * detail))
            confs.append(up(conf))
        for _ in range(self.iters):
            d = d * torch.exp(0.1 * torch.tanh(self.update(torch.cat([x, torch.log(d)], 1))))
            conf = conf + 0.05
            preds.append(self.clamp(up(d) * detail))
            confs.append(up(conf))
        n = self.normal_head(x)
        normal = F.interpolate(torch.cat([F.normalize(n[:, :3], dim=1), F.elu(n[:, 3:]) + 1.01], 1), size=size)
        return dict(prediction=preds[-1], predictions_list=preds, confidence=confs[-1], confidence_list=confs,
                    prediction_normal=normal)


class TinyConvNeXtEncoder(nn.Module):
    def __init__(self, c: int = 24) -> None:
        super().__init__()
        self.stem4 = nn.Conv2d(3, c, 4, stride=4)
        self.down8 = nn.Conv2d(c, c, 2, stride=2)
        self.down32 = nn.Conv2d(c, c, 4, stride=4)
        self.stem = nn.Conv2d(3, 1, 3, padding=1)

    def forward(self, x):
        f8 = torch.relu(self.down8(self.stem4(x)))
        return [self.stem(x), f8, self.down32(f8)]


class TinyHourglassDecoder(_UpstreamBins, nn.Module):
    """v1-like: 512 bins over [0.3, 150], a residual on (depth, mesh grid, features), no clamp."""

    num_depth_regressor_anchor = 512
    min_val, max_val = 0.3, 150.0

    def __init__(self, c: int = 24) -> None:
        super().__init__()
        self.fuse = nn.Conv2d(c, c, 3, padding=1)
        self.depth_regressor_2 = nn.Conv2d(c, self.num_depth_regressor_anchor, 1)
        self.conv_up_2 = nn.Conv2d(1 + 2 + c, 1, 3, padding=1)
        self.conf_head = nn.Conv2d(c, 1, 1)
        with torch.no_grad():
            self.depth_regressor_2.weight.mul_(8.0)

    def create_mesh_grid(self, height, width, batch, device="cuda", set_buffer=True):
        y, x = torch.meshgrid([torch.arange(0, height, dtype=torch.float32, device=device),
                               torch.arange(0, width, dtype=torch.float32, device=device)], indexing="ij")
        return torch.stack((x, y)).unsqueeze(0).repeat(batch, 1, 1, 1)

    def forward(self, features, **kwargs):
        f1, f8, f32 = features
        size = f1.shape[-2:]
        x = torch.relu(self.fuse(f8 + F.interpolate(f32, size=f8.shape[-2:], mode="nearest")))
        d = self.expectation(self.depth_regressor_2(x).softmax(dim=1))
        B, _, H, W = d.shape
        grid = self.create_mesh_grid(H, W, B) / max(H, W)
        res = torch.tanh(self.conv_up_2(torch.cat([d, grid[:B, ...], x], 1)))
        depth = F.interpolate(d, size=size, mode="bilinear", align_corners=False) + 0.1 * F.interpolate(
            res, size=size, mode="bilinear", align_corners=False)
        conf = F.interpolate(self.conf_head(x), size=size, mode="nearest")
        return dict(prediction=depth, confidence=conf, pred_logit=None)


class TinyDensePred(nn.Module):
    def __init__(self, version: str) -> None:
        super().__init__()
        self.stride = 28 if version == "v2" else 32
        self.encoder = TinyViTEncoder() if version == "v2" else TinyConvNeXtEncoder()
        self.decoder = TinyRAFTDecoder() if version == "v2" else TinyHourglassDecoder()

    def forward(self, input, **kwargs):
        H, W = input.shape[-2:]
        # upstream gives an output of another size otherwise; the stand-in refuses outright
        assert H % self.stride == 0 and W % self.stride == 0, f"sides must be multiples of {self.stride}"
        return self.decoder(self.encoder(input), **kwargs)


class StandInMetric3D(nn.Module):
    """hubconf-style ``DepthModel``: ``forward(data)`` -> (pred, conf, dict); ``inference`` = no_grad forward.

    ``return_dict=True`` makes ``forward`` return the dict alone (the form ADAPTERS.md describes).
    """

    def __init__(self, version: str = "v2", seed: int = 0, return_dict: bool = False) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.depth_model = TinyDensePred(version)
        self.return_dict = return_dict

    def forward(self, data):
        out = self.depth_model(**data)
        if self.return_dict:
            return out
        return out["prediction"], out["confidence"], out

    def inference(self, data):
        with torch.no_grad():
            out = self.depth_model(**data)
        return out["prediction"], out["confidence"], out

# --------------------------------------------------------------------------------------------------
# camera-less families: NeWCRFs, DPT, Depth Anything V2

#: a real timm ResNet (deep stem, four stages, strides 4-32), narrowed to run fast on a CPU; random weights.
BACKBONE = "test_resnet"
BACKBONE_ARGS = {"channels": (16, 24, 32, 48), "stem_width": 8}


class NewCRFsLike(nn.Module):
    """NeWCRFs' API: ``model(imgs)`` -> (B, 1, H, W) = sigmoid(...) * max_depth; encoder ``backbone.*``."""

    def __init__(self, max_depth: float = 80.0):
        super().__init__()
        self.max_depth = max_depth
        self.backbone = timm.create_model(BACKBONE, pretrained=False, features_only=True, out_indices=(1, 2, 3, 4),
                                          **BACKBONE_ARGS)
        ch = self.backbone.feature_info.channels()
        self.decoder = nn.Conv2d(ch[-1], 16, 1)
        self.disp_head1 = nn.Conv2d(ch[0] + 16, 1, 3, padding=1)
        self.seen: list[torch.Tensor] = []

    def forward(self, imgs):
        assert imgs.shape[-2] % 32 == 0 and imgs.shape[-1] % 32 == 0, "NeWCRFs' stand-in takes multiples of 32"
        self.seen.append(imgs.detach().clone())
        f = self.backbone(imgs)
        top = F.interpolate(self.decoder(f[-1]), size=f[0].shape[-2:], mode="bilinear", align_corners=False)
        d = torch.sigmoid(self.disp_head1(torch.cat([f[0], top], 1)))
        return F.interpolate(d, scale_factor=4, mode="bilinear", align_corners=False) * self.max_depth


#: DPT keeps the backbone activations in one dict of its vit module, shared by every DPT model.
dpt_activations: dict[str, torch.Tensor] = {}


def _keep(name):
    def hook(module, inputs, output):
        dpt_activations[name] = output

    return hook


class DPTLike(nn.Module):
    """DPT's API: ``model(x)`` -> (B, H, W); with ``invert`` z = 1 / max(scale y + shift, 1e-8) for the
    head's non-negative y; the backbone's features travel through the module-level ``dpt_activations``
    (``delay`` widens the window between writing and reading them, to expose the race)."""

    def __init__(self, scale=0.00006016, shift=0.00579, invert=True, delay: float = 0.0):
        super().__init__()
        self.scale, self.shift, self.invert, self.delay = scale, shift, invert, delay
        self.pretrained = timm.create_model(BACKBONE, pretrained=False, num_classes=0, global_pool="", **BACKBONE_ARGS)
        for i, name in enumerate(("layer1", "layer2", "layer3", "layer4"), start=1):
            getattr(self.pretrained, name).register_forward_hook(_keep(str(i)))
        self.pretrained.activations = dpt_activations
        self.scratch = nn.Module()
        ch = [next(d["num_chs"] for d in self.pretrained.feature_info if d["module"] == f"layer{i}") for i in (1, 4)]
        self.scratch.layer1_rn = nn.Conv2d(ch[0], 16, 3, padding=1)
        self.scratch.layer4_rn = nn.Conv2d(ch[1], 16, 3, padding=1)
        self.scratch.output_conv = nn.Sequential(nn.Conv2d(16, 1, 3, padding=1), nn.ReLU(True))
        with torch.no_grad():  # so that y spans hundreds and z varies (random weights give 172.7 m otherwise)
            self.scratch.output_conv[0].weight.mul_(400.0)
            self.scratch.output_conv[0].bias.fill_(300.0)
        self.seen: list[torch.Tensor] = []

    def forward(self, x):
        assert x.shape[-2] % 32 == 0 and x.shape[-1] % 32 == 0, "DPT's stand-in takes multiples of 32"
        self.seen.append(x.detach().clone())
        self.pretrained.forward_features(x)
        if self.delay:
            time.sleep(self.delay)
        l1, l4 = self.pretrained.activations["1"], self.pretrained.activations["4"]
        fused = self.scratch.layer1_rn(l1) + F.interpolate(self.scratch.layer4_rn(l4), size=l1.shape[-2:],
                                                           mode="bilinear", align_corners=True)
        y = F.interpolate(self.scratch.output_conv(fused), scale_factor=4, mode="bilinear", align_corners=True)
        y = F.relu(y).squeeze(dim=1)
        if not self.invert:
            return y
        z = self.scale * y + self.shift
        z[z < 1e-8] = 1e-8
        return 1.0 / z


class DepthAnythingV2Like(nn.Module):
    """Depth Anything V2 metric's API: ``model(x)`` -> (B, H, W) = sigmoid(...) * max_depth; H, W multiples
    of 14 (asserted by the patch embedding); ``pretrained.*`` (a ViT with 14-pixel patches), ``depth_head.*``;
    ``image2tensor`` picks CUDA whenever it exists, like upstream's."""

    def __init__(self, max_depth: float = 80.0):
        super().__init__()
        self.max_depth = max_depth
        self.pretrained = timm.models.vision_transformer.VisionTransformer(
            img_size=518, patch_size=14, embed_dim=48, depth=2, num_heads=2, num_classes=0, global_pool="",
            dynamic_img_size=True)
        self.depth_head = nn.Sequential(nn.Conv2d(48, 16, 3, padding=1), nn.ReLU(), nn.Conv2d(16, 1, 1))
        self.seen: list[torch.Tensor] = []
        self.numpy_helper_calls = 0

    def forward(self, x):
        self.seen.append(x.detach().clone())
        ph, pw = x.shape[-2] // 14, x.shape[-1] // 14
        tokens = self.pretrained.forward_features(x)[:, self.pretrained.num_prefix_tokens:]
        feat = tokens.transpose(1, 2).reshape(x.shape[0], -1, ph, pw)
        d = torch.sigmoid(self.depth_head(feat))
        d = F.interpolate(d, size=(ph * 14, pw * 14), mode="bilinear", align_corners=True)
        return (d * self.max_depth).squeeze(1)

    def image2tensor(self, raw_bgr, input_size=518):
        self.numpy_helper_calls += 1
        device = "cuda" if torch.cuda.is_available() else "cpu"
        rgb = cv2.cvtColor(raw_bgr, cv2.COLOR_BGR2RGB) / 255.0
        t = torch.from_numpy(((rgb - IMAGENET[0]) / IMAGENET[1]).astype(np.float32)).permute(2, 0, 1)[None]
        return t.to(device), raw_bgr.shape[:2]


def make_model(family: str, seed: int = 0, **kw) -> nn.Module:
    torch.manual_seed(seed)
    cls = {"newcrfs": NewCRFsLike, "dpt": DPTLike, "depth_anything_v2": DepthAnythingV2Like}[family]
    return cls(**kw).eval()

# --------------------------------------------------------------------------------------------------
# transformers (hf)


def reinit(model: torch.nn.Module) -> None:
    """transformers initialises convolutions with std 0.02: activations vanish through the heads and
    the map is constant. PyTorch's default init keeps them alive."""
    for mod in model.modules():
        if isinstance(mod, (torch.nn.Conv2d, torch.nn.ConvTranspose2d, torch.nn.Linear)):
            mod.reset_parameters()


def make_dpt(seed: int = 0) -> DPTForDepthEstimation:
    """dpt-large style (own ViT): hidden 32, 4 layers, patch 16, image 64."""
    from transformers import DPTConfig, DPTForDepthEstimation

    torch.manual_seed(seed)
    cfg = DPTConfig(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64, image_size=64,
                    patch_size=16, backbone_out_indices=[0, 1, 2, 3], neck_hidden_sizes=[8, 16, 32, 32],
                    fusion_hidden_size=16)
    model = DPTForDepthEstimation(cfg).eval()
    reinit(model)
    with torch.no_grad():  # inverse-depth units: x of 0..500 -> 1 / (s x + t) of about 28..172 m
        last = model.head.head[4]
        last.weight.mul_(4000.0)
        last.bias.fill_(150.0)
    return model
