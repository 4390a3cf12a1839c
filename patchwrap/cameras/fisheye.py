"""The Kannala-Brandt fisheye camera (cv2.fisheye, COLMAP OPENCV_FISHEYE), valid beyond 90 degrees."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import KW_ONLY, dataclass
from functools import cached_property
from typing import Optional

import numpy as np

from ._array import Array, array_ops
from ._solvers import Table, tolerance
from .base import Camera
from .distortion import (
    fast_undistort_kannala_brandt,
    kannala_brandt_fold_angle,
    kannala_brandt_start_table,
    theta_d_kannala_brandt,
    undistort_kannala_brandt,
)


@dataclass(frozen=True, eq=False)
class Fisheye(Camera):
    """Kannala-Brandt fisheye (COLMAP OPENCV_FISHEYE, cv2.fisheye), valid beyond 90 degrees.

    Convention: theta = atan2(sqrt(X^2 + Y^2), Z), theta_d = theta (1 + k1 theta^2 + k2 theta^4 +
    k3 theta^6 + k4 theta^8), pixel = (fx theta_d X / r, fy theta_d Y / r) + (cx, cy), r = sqrt(X^2 + Y^2)
    (the principal point on the axis). Valid while theta_d grows with theta; max_angle defaults to that
    monotonic limit (at most pi). No skew (``alpha``).

    >>> import math
    >>> import numpy as np
    >>> cam = Fisheye(300.0, 300.0, 511.5, 511.5, k1=0.02, width=1024, height=1024, max_angle=math.radians(100))
    >>> side = np.array([[1.0, 0.0, 0.0]])  # 90 degrees off axis: in view
    >>> xy, valid = cam.project(side)
    >>> xy.round(3).tolist(), valid.tolist()
    ([[1005.994, 511.5]], [True])
    >>> rays, valid = cam.unproject(xy)
    >>> rays.round(9).tolist(), valid.tolist()
    ([[1.0, 0.0, 0.0]], [True])
    """

    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0
    _: KW_ONLY
    width: int
    height: int
    max_angle: Optional[float] = None
    mask: Optional[np.ndarray] = dataclasses.field(default=None, repr=False)

    model = "opencv_fisheye"
    default_depth_kind = "distance"
    _params = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")
    _iterative = True

    @property
    def _k(self) -> tuple[float, ...]:
        return (self.k1, self.k2, self.k3, self.k4)

    @cached_property
    def fold_angle(self) -> float:
        """Off-axis angle (radians) up to which theta_d increases (pi when it does all the way)."""
        return kannala_brandt_fold_angle(self._k)

    def _default_max_angle(self) -> float:
        return self.fold_angle

    @cached_property
    def _theta_table(self) -> Table:
        """Start table of theta(theta_d) over [0, theta_d(fold_angle)]."""
        return kannala_brandt_start_table(self._k, self.fold_angle, self._theta_d_max)

    @cached_property
    def _theta_d_max(self) -> float:
        """theta_d at the fold angle: no valid pixel is farther (normalised) from the principal point."""
        return float(theta_d_kannala_brandt(self.fold_angle, self._k))

    def _project_xyz(self, x: Array, y: Array, z: Array, angle: Array) -> tuple[Array, Array, Array]:
        xp = array_ops(x)
        r2 = x * x + y * y
        off = r2 > 0
        r = xp.sqrt(xp.where(off, r2, 1.0))
        # theta is the off-axis angle; on the axis theta_d / r tends to 1 / Z (finite values and gradients there)
        scale = xp.where(off, theta_d_kannala_brandt(angle, self._k) / r, 1 / z)
        return self.fx * (x * scale) + self.cx, self.fy * (y * scale) + self.cy, angle <= self.fold_angle

    def _unproject_uv(
        self, u: Array, v: Array, start: Optional[tuple[Array, Array]] = None, robust: bool = False
    ) -> tuple[Array, Array, Array, Array, Optional[Callable[[Array], Array]]]:
        xp = array_ops(u)
        mdx, mdy = (u - self.cx) / self.fx, (v - self.cy) / self.fy
        theta_d = xp.sqrt(mdx * mdx + mdy * mdy)
        k, limit = self._k, self.fold_angle
        final = None
        if robust:
            theta = undistort_kannala_brandt(theta_d, k, limit)
        else:
            theta = fast_undistort_kannala_brandt(theta_d, k, limit, self._theta_table)
            # beyond theta_d(fold) by more than the tolerance no ray re-projects to the pixel
            beyond = self._theta_d_max + 2 * tolerance(u) / min(self.fx, self.fy)
            final = lambda idx: theta_d[idx] > beyond  # noqa: E731
        den = xp.where(theta_d > 0, theta_d, 1.0)
        s = xp.sin(theta)
        return mdx / den * s, mdy / den * s, xp.cos(theta), theta <= limit, final
