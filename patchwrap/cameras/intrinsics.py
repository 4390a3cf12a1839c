"""Pinhole intrinsics, with pixel centres at integer coordinates (docs/conventions.md).

Convention: pixel (column i, row j) is centred at x = i, y = j; an image of width W spans
x in [-0.5, W - 0.5]. Camera frame x right, y down, z forward. No skew.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

__all__ = ["Intrinsics"]


@dataclass(frozen=True)
class Intrinsics:
    """Focal lengths and principal point of a pinhole camera, in pixels.

    Convention: pixel centres at integer coordinates (OpenCV, KITTI, kornia).
    """

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise TypeError(f"Intrinsics.{name} must be a real number, got {type(value).__name__}")
            if not math.isfinite(float(value)):
                raise ValueError(f"Intrinsics.{name} must be finite, got {value}")
            object.__setattr__(self, name, float(value))
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"Intrinsics focal lengths must be > 0, got fx={self.fx}, fy={self.fy}")

    @classmethod
    def from_matrix(cls, K: Any) -> Intrinsics:
        """Build from a 3x3 matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (array, tensor or nested list)."""
        M = _as_float64(K, "K")
        if M.shape != (3, 3):
            raise ValueError(f"K must be a 3x3 matrix, got shape {tuple(M.shape)}")
        if not np.all(np.isfinite(M)):
            raise ValueError("K must be finite, got non-finite entries")
        if abs(M[0, 1]) > 1e-9 * max(1.0, abs(M[0, 0])) or abs(M[1, 0]) > 1e-9 or np.any(M[2] != (0.0, 0.0, 1.0)):
            raise ValueError(
                "K must have the form [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got "
                f"{M.tolist()}"
            )
        return cls(M[0, 0], M[1, 1], M[0, 2], M[1, 2])

    @classmethod
    def from_projection(cls, P: Any) -> Intrinsics:
        """Build from a 3x4 projection matrix such as KITTI's ``P_rect_02`` (its left 3x3 block).

        The rectified KITTI matrices carry the stereo baseline in the fourth column; the left
        block is the camera's K.
        """
        M = _as_float64(P, "P")
        if M.shape != (3, 4):
            raise ValueError(f"P must be a 3x4 projection matrix, got shape {tuple(M.shape)}")
        return cls.from_matrix(M[:, :3])

    def matrix(self, *, dtype: torch.dtype = torch.float64, device: Any = None) -> torch.Tensor:
        """The 3x3 matrix as a tensor."""
        return torch.as_tensor(self.numpy(), dtype=dtype, device=device)

    def numpy(self) -> np.ndarray:
        """The 3x3 matrix as a float64 array."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, sx: float, sy: float | None = None) -> Intrinsics:
        """Intrinsics of the image resized by factors (sx, sy) = (W'/W, H'/H).

        Convention: pixel centres map as x' = sx (x + 0.5) - 0.5, so fx' = sx fx and
        cx' = sx (cx + 0.5) - 0.5 (same for y; sy defaults to sx).
        """
        sy = sx if sy is None else sy
        for name, s in (("sx", sx), ("sy", sy)):
            if isinstance(s, bool) or not isinstance(s, (int, float, np.floating, np.integer)):
                raise TypeError(f"{name} must be a real number, got {type(s).__name__}")
            if not (math.isfinite(s) and s > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {s!r}")
        sx, sy = float(sx), float(sy)
        return Intrinsics(sx * self.fx, sy * self.fy, sx * (self.cx + 0.5) - 0.5, sy * (self.cy + 0.5) - 0.5)

    def cropped(self, x0: int, y0: int) -> Intrinsics:
        """Intrinsics of the crop whose top-left pixel is image pixel (x0, y0): c' = c - (x0, y0)."""
        for name, v in (("x0", x0), ("y0", y0)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"{name} must be an integer pixel offset, got {v!r}")
        return Intrinsics(self.fx, self.fy, self.cx - int(x0), self.cy - int(y0))

    def flipped(self, width: int) -> Intrinsics:
        """Intrinsics of the horizontally flipped image of that width: cx' = W - 1 - cx."""
        if isinstance(width, bool) or not isinstance(width, (int, np.integer)) or width < 1:
            raise ValueError(f"width must be a positive integer, got {width!r}")
        return Intrinsics(self.fx, self.fy, width - 1 - self.cx, self.cy)


def _as_float64(value: Any, name: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().to("cpu", torch.float64).numpy()
    if isinstance(value, Intrinsics):
        return value.numpy()
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a numeric matrix (array, tensor or nested list), got {type(value).__name__}") from exc
