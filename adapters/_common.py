"""What the adapters share: checked focal options, normalised inputs on the model's device, output maps, and
the domain presets of the camera-less families (``DomainPresets``)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any, ClassVar, Optional

import torch

from patchwrap.model.adapter import model_device, model_dtype
from patchwrap.model.constraints import InputConstraints

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "check_focal", "normalised", "depth_map", "DomainPresets"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def check_focal(focal: Optional[float]) -> Optional[float]:
    if focal is None:
        return None
    if isinstance(focal, bool) or not isinstance(focal, (int, float)) or not math.isfinite(focal) or focal <= 0:
        raise ValueError(f"focal must be a finite number of pixels > 0, got {focal!r}")
    return float(focal)


def normalised(images: torch.Tensor, model: Any, mean: tuple[float, ...], std: tuple[float, ...],
                stride: int, family: str) -> torch.Tensor:
    """RGB in [0, 1] (b, 3, h, w) -> the family's normalised input, on the model's device and dtype."""
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"{family}: images must be (b, 3, h, w) RGB in [0, 1], got {tuple(images.shape)}")
    h, w = images.shape[-2:]
    if h % stride or w % stride:
        raise ValueError(f"{family}: input sides must be multiples of {stride}, got {h}x{w} "
                         "(PatchWrapper plans such sizes from the adapter's constraints)")
    device = model_device(model, default=images.device)
    dtype = model_dtype(model)
    x = images.to(device=device, dtype=torch.float32)
    m = torch.tensor(mean, dtype=torch.float32, device=device).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32, device=device).view(1, 3, 1, 1)
    return ((x - m) / s).to(dtype)


def depth_map(out: Any, x: torch.Tensor, family: str, expected: str) -> torch.Tensor:
    """A family's depth output as (b, h, w) float32 at the input's size, or a clear error."""
    if not isinstance(out, torch.Tensor):
        raise TypeError(f"{family}: the model must return a {expected} tensor, got {type(out).__name__}")
    if out.ndim == 4 and out.shape[1] == 1:
        out = out[:, 0]
    if tuple(out.shape) != (x.shape[0], *x.shape[-2:]):
        raise ValueError(f"{family}: the model returned {tuple(out.shape)} for an input {tuple(x.shape)}; "
                         f"expected {expected}")
    return out.float()


class DomainPresets:
    """Mixin of a camera-less family whose released models come one per domain, each with its training focal.

    Listed before ``DepthAdapter`` (``class DPTAdapter(DomainPresets, DepthAdapter)``). ``domains`` maps a
    domain to its preset, a tuple whose first entry is the training focal (px) the model's metric scale
    belongs to; the rest is the family's (max_depth, scale and shift, ...). ``__init__`` checks ``domain``
    and sets ``render_focal``: ``focal`` when given (a model fine-tuned on another camera), else the preset's.
    Patches are rendered at that focal, at multiples of ``stride``, padded with ``mean`` (0 once normalised).
    """

    name: ClassVar[str]
    domains: ClassVar[Mapping[str, tuple[float, ...]]]
    stride: ClassVar[int]
    pixel_budget: ClassVar[int]
    mean: ClassVar[tuple[float, float, float]] = IMAGENET_MEAN
    std: ClassVar[tuple[float, float, float]] = IMAGENET_STD
    checkpoint_wrappers: ClassVar[tuple[str, ...]] = ("model",)
    checkpoint_strip: ClassVar[tuple[str, ...]] = ("module.",)

    def __init__(self, model: Any, constraints: Optional[InputConstraints] = None, *, domain: str,
                 focal: Optional[float] = None) -> None:
        super().__init__(model, constraints)
        if domain not in self.domains:
            raise ValueError(f"{self.name}: domain must be one of {', '.join(self.domains)}, got {domain!r}")
        self.domain = domain
        self.render_focal = check_focal(focal) or self.domains[domain][0]

    def other_domain(self, matches: Callable[[tuple[float, ...]], bool]) -> Optional[str]:
        """The first other domain whose preset ``matches`` the model (it looks like that domain's), or None."""
        return next((d for d, preset in self.domains.items() if d != self.domain and matches(preset)), None)

    def default_constraints(self) -> InputConstraints:
        return InputConstraints(stride=self.stride, render_focal=self.render_focal, pad_value=self.mean,
                                camera_input=False, pixel_budget=self.pixel_budget)

    def extra_repr(self) -> str:
        return f"domain={self.domain!r}, render_focal={self.render_focal}"
