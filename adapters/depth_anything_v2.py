"""``depth_anything_v2``: Depth Anything V2 metric models (Yang et al., 2024), camera-less.

Conventions read from DepthAnything/Depth-Anything-V2 at commit a561b849ebae10a6f5ef49e26c83cbbcd36c71bf
(2026-03-24), ``metric_depth/``:

- call (``depth_anything_v2/dpt.py``, ``DepthAnythingV2.forward(x)``): ``depth = model(x)``, x (B, 3, H, W)
  with H and W multiples of 14 (``dinov2_layers/patch_embed.py`` asserts it); the result is (B, H, W),
  the DPT head's sigmoid times ``max_depth``, so in (0, max_depth): 20 m for the Hypersim (indoor)
  models, 80 m for the Virtual KITTI 2 (outdoor) ones (``README.md``, ``run.py``).
- input (``DepthAnythingV2.image2tensor``): BGR uint8 -> RGB / 255, resized keeping aspect so that the
  short side is at least ``input_size`` (518) with sides multiples of 14, then ImageNet mean
  (0.485, 0.456, 0.406) / std (0.229, 0.224, 0.225). At 518 x 1708 that resize is the identity.
- camera: none; trained at short side 518 (crops 518 x 518, ``train.py --img-size``), so the metric scale
  belongs to the training camera at that scale: about 1001.5 px outdoor (Virtual KITTI 2, 375 -> 518),
  about 598 px indoor (Hypersim).
- checkpoint: the released files are plain state dicts (``pretrained.*`` DINOv2 encoder, ``depth_head.*``)
  loaded strictly (``run.py``); ``train.py`` saves ``{'model': ddp.state_dict(), 'optimizer': ...}`` with
  ``module.`` keys: both are read here. Encoder ``pretrained.*`` (its lr in ``train.py``; the head x10).
- quirks: ``image2tensor`` (used by ``infer_image``) moves the input to CUDA whenever CUDA is available,
  whatever the model's device. This adapter never calls it: it normalises tensors itself and feeds them
  on the model's own device and dtype, so a CPU model on a CUDA machine works. The DINOv2 attention
  (``dinov2_layers/attention.py``) calls xformers whenever it imports, with no device check, which
  breaks CPU runs; the adapter cannot change that without editing the user's model, so a failing CPU
  call with xformers present is re-raised with what to do.

Checked in CI against a stand-in built from real layers (a timm ViT with 14-pixel patches) with the
same API.
"""

from __future__ import annotations

import sys
import warnings
from typing import Any, ClassVar, Literal, Optional

import torch

from patchwrap.model.adapter import DepthAdapter, TrainOutput
from patchwrap.model.constraints import InputConstraints

from ._common import DomainPresets, depth_map, normalised

__all__ = ["DepthAnythingV2Adapter", "DEPTH_ANYTHING_V2_DOMAINS"]

#: domain -> (training focal in px at the 518 input scale, max_depth in m) of the released metric models.
DEPTH_ANYTHING_V2_DOMAINS: dict[str, tuple[float, float]] = {"outdoor": (1001.5, 80.0), "indoor": (598.0, 20.0)}


def _uses_xformers(model: Any) -> bool:
    """Whether a submodule's defining module imported xformers (upstream's ``XFORMERS_AVAILABLE`` flag)."""
    if not isinstance(model, torch.nn.Module):
        return False
    for m in model.modules():
        if getattr(sys.modules.get(type(m).__module__), "XFORMERS_AVAILABLE", False) is True:
            return True
    return False


class DepthAnythingV2Adapter(DomainPresets, DepthAdapter):
    """Depth Anything V2's metric ``DepthAnythingV2`` (or any model with its API) in the core contract.

    ``domain``: ``"outdoor"`` (Virtual KITTI 2: render focal 1001.5 px, max_depth 80) or ``"indoor"``
    (Hypersim: 598 px, max_depth 20); ``focal`` overrides the render focal
    (``PatchWrapper.from_adapter(..., focal=...)`` hands it here; the wrapper renders at it).
    Output (b, h, w) metric z-depth; sides multiples of 14; pad value the ImageNet mean.
    """

    domains = DEPTH_ANYTHING_V2_DOMAINS
    encoder_prefixes: ClassVar[tuple[str, ...]] = ("pretrained.",)
    #: Pixels per planned patch, near what the model was trained at: short side 518 (train crops 518x518),
    #: at aspect up to 2: 518x1036.
    pixel_budget: ClassVar[int] = 518 * 1036
    stride: ClassVar[int] = 14

    def __init__(self, model: Any, constraints: Optional[InputConstraints] = None, *,
                 domain: Literal["outdoor", "indoor"] = "outdoor", focal: Optional[float] = None) -> None:
        super().__init__(model, constraints, domain=domain, focal=focal)
        preset_focal, preset_max = self.domains[domain]
        self.max_depth = float(getattr(model, "max_depth", preset_max))
        other = self.other_domain(lambda preset: preset[1] == self.max_depth)
        if focal is None and other:
            warnings.warn(f"depth_anything_v2: the model's max_depth {self.max_depth:g} is the {other} models', but "
                          f"domain={domain!r} renders at {preset_focal} px; pass domain={other!r} if it is an "
                          f"{other} model", UserWarning, stacklevel=2)

    def forward_train(self, images: torch.Tensor, K: torch.Tensor) -> TrainOutput:
        x = normalised(images, self.model, self.mean, self.std, self.stride, self.name)  # asserted upstream
        try:
            out = self.model(x)
        except Exception as exc:
            if x.device.type == "cpu" and _uses_xformers(self.model):
                raise RuntimeError(f"depth_anything_v2: the model failed on the CPU ({type(exc).__name__}: {exc}); its "
                                   "DINOv2 attention calls xformers whenever xformers is installed, without a device "
                                   "check: run the model on CUDA, or in an environment without xformers") from exc
            raise
        return TrainOutput(depth_map(out, x, self.name, "(b, h, w)").to(images.device))

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, max_depth={self.max_depth:g}"
