"""The radial-tangential camera of OpenCV (cv2.projectPoints; COLMAP OPENCV / FULL_OPENCV, ROS plumb_bob)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import KW_ONLY, dataclass
from functools import cached_property
from typing import Optional

import numpy as np

from ._array import Array, array_ops
from ._solvers import StartsOfRows, Table
from .base import Camera
from .distortion import (
    beyond_radial_tangential,
    corner_radius,
    distort_radial_tangential,
    fast_undistort_radial_tangential,
    radial_monotonic_radius,
    radial_tangential_grid_starts,
    radial_tangential_start_table,
    undistort_radial_tangential,
)
from .pinhole import unit_rays


@dataclass(frozen=True, eq=False)
class OpenCV(Camera):
    """Radial-tangential camera (COLMAP OPENCV / FULL_OPENCV, ROS plumb_bob), exactly as cv2.projectPoints.

    Convention: a = X / Z, b = Y / Z, r^2 = a^2 + b^2, radial (1 + k1 r^2 + k2 r^4 + k3 r^6) /
    (1 + k4 r^2 + k5 r^4 + k6 r^6), tangential p1, p2, then fx, fy, cx, cy. Valid rays: Z > 0 and r
    below the monotonic radius (where d(r R)/dr first reaches 0). A camera whose distortion folds
    inside its image is refused (ValueError) unless max_angle is set at or below the fold's angle, or
    every True pixel of ``mask`` lies inside the monotonic region (without a mask, the border pixels
    are checked: the monotonic region is a disc around the principal point). ``flipped`` is exact
    with p2' = -p2.

    >>> import math
    >>> import numpy as np
    >>> cam = OpenCV(500.0, 500.0, 319.5, 239.5, k1=-0.1, p1=1e-3, width=640, height=480)
    >>> xy, valid = cam.project(np.array([[0.2, -0.1, 2.0]]))
    >>> xy.round(4).tolist(), valid.tolist()
    ([[369.4325, 214.54]], [True])
    >>> rays, valid = cam.unproject(xy)
    >>> (rays * np.sqrt(0.05 + 4.0)).round(9).tolist(), valid.tolist()
    ([[0.2, -0.1, 2.0]], [True])
    >>> round(math.degrees(cam.fold_angle), 2)  # where d(r R(r^2))/dr = 1 - 0.3 r^2 reaches 0
    61.29
    """

    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0
    k5: float = 0.0
    k6: float = 0.0
    _: KW_ONLY
    width: int
    height: int
    max_angle: Optional[float] = None
    mask: Optional[np.ndarray] = dataclasses.field(default=None, repr=False)

    model = "opencv"
    default_depth_kind = "z"
    _params = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
    _iterative = True

    @property
    def _k(self) -> tuple[float, ...]:
        return (self.k1, self.k2, self.k3, self.k4, self.k5, self.k6)

    @property
    def _p(self) -> tuple[float, float]:
        return (self.p1, self.p2)

    @cached_property
    def _r_limit(self) -> float:
        """Monotonic radius of the radial distortion (undistorted normalised radius; inf if none)."""
        return radial_monotonic_radius(self._k)

    @property
    def fold_angle(self) -> float:
        """Off-axis angle (radians) where the distortion stops being monotonic; pi / 2 when it never does."""
        return math.atan(self._r_limit) if math.isfinite(self._r_limit) else math.pi / 2

    @property
    def is_pinhole(self) -> bool:
        return all(getattr(self, name) == 0 for name in self._params[4:])

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_fold()

    def _check_fold(self) -> None:
        """Refuse a camera whose distortion folds inside its image (see the class docstring)."""
        if self.max_angle <= self.fold_angle:
            return
        if self.mask is not None:
            rows, cols = np.nonzero(self.mask)
        else:
            rows, cols = _border_pixels(self.height, self.width)
        _, ok, _ = self._solve_flat(np.stack((cols, rows), axis=-1).astype(np.float64))
        if not bool(ok.all()):
            raise ValueError(
                f"OpenCV distortion (k1..k6={self._k}) folds at {math.degrees(self.fold_angle):.2f} deg off axis, inside "
                f"the {self.width}x{self.height} image; pass max_angle <= {self.fold_angle:.6f} rad or a mask that "
                "excludes the pixels beyond it"
            )

    @cached_property
    def _start_table(self) -> tuple[Table, float]:
        """Start table of the undistortion and the distorted radius no valid pixel exceeds."""
        rd_image = corner_radius(self.fx, self.fy, self.cx, self.cy, self.width, self.height)
        return radial_tangential_start_table(self._k, self._p, self._r_limit, rd_image)

    def _project_xyz(self, x: Array, y: Array, z: Array, angle: Array) -> tuple[Array, Array, Array]:
        mx, my = x / z, y / z
        ok = z > 0
        if math.isfinite(self._r_limit):
            ok = ok & (array_ops(x).sqrt(mx * mx + my * my) <= self._r_limit)
        xd, yd = distort_radial_tangential(mx, my, self._k, self._p)
        return self.fx * xd + self.cx, self.fy * yd + self.cy, ok

    def _unproject_uv(
        self, u: Array, v: Array, start: Optional[tuple[Array, Array]] = None, robust: bool = False
    ) -> tuple[Array, Array, Array, Array, Optional[Callable[[Array], Array]]]:
        xp = array_ops(u)
        mdx, mdy = (u - self.cx) / self.fx, (v - self.cy) / self.fy
        final = None
        if self.is_pinhole:
            mx, my = mdx, mdy
        elif robust:
            m = undistort_radial_tangential(xp.stack((mdx, mdy)), self._k, self._p, self._r_limit)
            mx, my = m[..., 0], m[..., 1]
        else:
            mx, my, _, _ = fast_undistort_radial_tangential(mdx, mdy, self._k, self._p, self._start_table[0], start)
            final = beyond_radial_tangential(mdx, mdy, self._start_table[1], min(self.fx, self.fy))
        ok = xp.trues(u)
        if math.isfinite(self._r_limit):
            ok = xp.sqrt(mx * mx + my * my) <= self._r_limit
        x, y, z = unit_rays(mx, my)
        return x, y, z, ok, final

    def _grid_starts(self) -> Optional[StartsOfRows]:
        if self.is_pinhole:
            return None
        return radial_tangential_grid_starts((self.fx, self.fy, self.cx, self.cy), self.image_size, self._k, self._p,
                                             self._start_table[0], self._r_limit)

    def _flipped_params(self) -> dict[str, float]:
        return {"cx": self.width - 1 - self.cx, "p2": -self.p2}


def _border_pixels(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the pixel centres on the image border."""
    cols = np.arange(width)
    rows = np.arange(height)
    r = np.concatenate([np.zeros(width, int), np.full(width, height - 1), rows, rows])
    c = np.concatenate([cols, cols, np.zeros(height, int), np.full(height, width - 1)])
    return r, c
