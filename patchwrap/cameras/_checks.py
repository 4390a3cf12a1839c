"""Checks of the cameras' constructor arguments: real numbers, pixel counts, image sizes and masks."""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np
import torch


def real(value: Any, name: str) -> float:
    """value as a float; TypeError unless it is a real number (bool refused), ValueError unless finite."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a real number, got {value!r} ({type(value).__name__})")
    if not math.isfinite(float(value)):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def positive_int(value: Any, name: str) -> int:
    """value as an int >= 1 (a count of pixels); TypeError or ValueError naming it otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be a positive int (pixels), got {value!r} ({type(value).__name__})")
    if value < 1:
        raise ValueError(f"{name} must be a positive int (pixels), got {value!r}")
    return int(value)


def image_size(size: Any, name: str) -> tuple[int, int]:
    """size as (H, W), two positive ints."""
    try:
        H, W = size
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be (H, W), two positive ints, got {size!r}") from None
    return positive_int(H, f"{name}[0] (H)"), positive_int(W, f"{name}[1] (W)")


def mask_array(mask: Any, size: tuple[int, int], name: str) -> Optional[np.ndarray]:
    """mask as a read-only (H, W) bool array (non-zero = True), or None."""
    if mask is None:
        return None
    if isinstance(mask, torch.Tensor):
        mask = mask.detach().cpu().numpy()
    a = np.asarray(mask)
    if a.dtype.kind not in "biuf":
        raise TypeError(f"{name} must be an (H, W) bool array, got dtype {a.dtype}")
    if a.shape != tuple(size):
        raise ValueError(f"{name} must be an (H, W) = {tuple(size)} bool array, got shape {a.shape}")
    a = a != 0
    a.flags.writeable = False
    return a
