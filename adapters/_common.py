"""Helpers the adapters share: checked focal options, normalised inputs on the model's device, output maps."""

from __future__ import annotations

import math
from typing import Any, Optional

import torch

from patchwrap.model.adapter import model_device, model_dtype

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "check_focal", "normalised", "depth_map"]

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
