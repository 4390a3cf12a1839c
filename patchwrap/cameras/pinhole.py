"""The pinhole camera: K alone, no distortion."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from . import _checks
from ._array import Array, array_ops
from .base import Camera
from .intrinsics import Intrinsics


def unit_rays(mx: Array, my: Array) -> tuple[Array, Array, Array]:
    """Components of the unit rays along (m_x, m_y, 1) of normalised image points m.

    Convention: m = ((x - cx) / fx, (y - cy) / fy) for pixel (x, y); the ray has z > 0.
    """
    n = array_ops(mx).sqrt(mx * mx + my * my + 1)
    return mx / n, my / n, 1 / n


@dataclass(frozen=True, eq=False)
class Pinhole(Camera):
    """Pinhole camera: pixel = (fx X / Z + cx, fy Y / Z + cy).

    Convention: pixel centres at integer coordinates; valid rays have Z > 0; max_angle defaults to just
    under 90 degrees (``PINHOLE_MAX_ANGLE``).

    >>> import numpy as np
    >>> cam = Pinhole(500.0, 500.0, 319.5, 239.5, width=640, height=480)
    >>> xy, valid = cam.project(np.array([[0.2, -0.1, 2.0], [0.0, 0.0, -1.0]]))
    >>> xy[0].tolist(), valid.tolist()
    ([369.5, 214.5], [True, False])
    >>> rays, valid = cam.unproject(np.array([[319.5, 239.5]]))
    >>> rays.tolist(), valid.tolist()
    ([[0.0, 0.0, 1.0]], [True])
    >>> cam.scaled(0.5).numpy().tolist()
    [[250.0, 0.0, 159.5], [0.0, 250.0, 119.5], [0.0, 0.0, 1.0]]
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    max_angle: Optional[float] = None
    mask: Optional[np.ndarray] = dataclasses.field(default=None, repr=False)

    model = "pinhole"
    default_depth_kind = "z"
    _params = ("fx", "fy", "cx", "cy")

    @classmethod
    def from_matrix(cls, K: Any, image_size: tuple[int, int]) -> Pinhole:
        """Build from a 3x3 K (array, tensor, nested list or Intrinsics) and image_size (H, W); skew refused."""
        intr = Intrinsics.from_matrix(K)
        H, W = _checks.image_size(image_size, "image_size")
        return cls(intr.fx, intr.fy, intr.cx, intr.cy, W, H)

    def numpy(self) -> np.ndarray:
        """K (3, 3) float64."""
        return self.pinhole_K()

    @property
    def is_pinhole(self) -> bool:
        return True

    def _project_xyz(self, x: Array, y: Array, z: Array, angle: Array) -> tuple[Array, Array, Array]:
        return self.fx * (x / z) + self.cx, self.fy * (y / z) + self.cy, z > 0

    def _unproject_uv(
        self, u: Array, v: Array, start: Optional[tuple[Array, Array]] = None, robust: bool = False
    ) -> tuple[Array, Array, Array, Array, None]:
        x, y, z = unit_rays((u - self.cx) / self.fx, (v - self.cy) / self.fy)
        return x, y, z, array_ops(u).trues(u), None

