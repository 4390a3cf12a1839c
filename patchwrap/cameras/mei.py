"""The unified omnidirectional camera of Mei (cv2.omnidir; KITTI-360 image_02/03)."""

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
    lift_mei,
    mei_denominator,
    mei_fold_angle,
    radial_monotonic_radius,
    radial_tangential_grid_starts,
    radial_tangential_start_table,
    undistort_radial_tangential,
)

#: Step (relative to max(1, |m|)) under which a fast-path undistortion counts as settled (float64, float32).
_SETTLED = (1e-7, 1e-4)


@dataclass(frozen=True, eq=False)
class Mei(Camera):
    """Unified omnidirectional camera (MEI; cv2.omnidir, KITTI-360 image_02/03.yaml).

    Convention: m = (X, Y) / (Z + xi ||X||), then radial 1 + k1 r^2 + k2 r^4 and tangential p1, p2 as
    OpenCV, then fx, fy, cx, cy. Valid rays: Z + xi ||X|| > 0, before the fold theta = arccos(-1 / xi)
    (xi > 1) and inside the monotonic radius of the distortion; max_angle defaults to that limit.
    Unprojection: undistort m (2-D Newton), then lambda = (xi + sqrt(1 + (1 - xi^2) r^2)) / (1 + r^2),
    ray = (lambda m, lambda - xi), which needs 1 + (1 - xi^2) r^2 >= 0.

    >>> import math
    >>> import numpy as np
    >>> cam = Mei(600.0, 600.0, 699.5, 699.5, xi=2.0, k1=0.02, width=1400, height=1400)
    >>> round(math.degrees(cam.fold_angle), 6), round(cam.focal_per_radian, 6)
    (120.0, 200.0)
    >>> xy, valid = cam.project(np.array([[1.0, 0.0, 0.0]]))  # 90 degrees off axis
    >>> xy.round(3).tolist(), valid.tolist()
    ([[1001.0, 699.5]], [True])
    >>> rays, valid = cam.unproject(xy)
    >>> rays.round(9).tolist(), valid.tolist()
    ([[1.0, 0.0, 0.0]], [True])
    """

    fx: float
    fy: float
    cx: float
    cy: float
    xi: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    _: KW_ONLY
    width: int
    height: int
    max_angle: Optional[float] = None
    mask: Optional[np.ndarray] = dataclasses.field(default=None, repr=False)

    model = "mei"
    default_depth_kind = "distance"
    _params = ("fx", "fy", "cx", "cy", "xi", "k1", "k2", "p1", "p2")
    _iterative = True

    def _check_params(self) -> None:
        super()._check_params()
        if self.xi < 0:
            raise ValueError(f"Mei.xi must be >= 0, got {self.xi!r}")

    @property
    def _k(self) -> tuple[float, ...]:
        return (self.k1, self.k2, 0.0, 0.0, 0.0, 0.0)

    @property
    def _p(self) -> tuple[float, float]:
        return (self.p1, self.p2)

    @cached_property
    def _r_limit(self) -> float:
        """Monotonic radius of the distortion in the undistorted m (inf if none)."""
        return radial_monotonic_radius(self._k)

    @cached_property
    def fold_angle(self) -> float:
        """Off-axis angle (radians) of the first fold: the projection's (arccos(-1 / xi) for xi > 1, else
        where Z + xi ||X|| reaches 0) or the distortion's monotonic radius, whichever comes first."""
        return mei_fold_angle(self.xi, self._r_limit)

    def _default_max_angle(self) -> float:
        return self.fold_angle

    def _pinhole_params(self) -> tuple[float, float, float, float]:
        return self.fx / (1 + self.xi), self.fy / (1 + self.xi), self.cx, self.cy

    @cached_property
    def _start_table(self) -> tuple[Table, float]:
        """Start table of the undistortion and the distorted radius no valid pixel exceeds."""
        rd_image = corner_radius(self.fx, self.fy, self.cx, self.cy, self.width, self.height)
        return radial_tangential_start_table(self._k, self._p, self._r_limit, rd_image)

    def _project_xyz(self, x: Array, y: Array, z: Array, angle: Array) -> tuple[Array, Array, Array]:
        denominator = mei_denominator(x, y, z, self.xi)
        ok = (denominator > 0) & (angle <= self.fold_angle)
        xd, yd = distort_radial_tangential(x / denominator, y / denominator, self._k, self._p)
        return self.fx * xd + self.cx, self.fy * yd + self.cy, ok

    def _unproject_uv(
        self, u: Array, v: Array, start: Optional[tuple[Array, Array]] = None, robust: bool = False
    ) -> tuple[Array, Array, Array, Array, Optional[Callable[[Array], Array]]]:
        # the fold (off-axis angle <= fold_angle) is checked by the re-projection (``_project_xyz``)
        xp = array_ops(u)
        mdx, mdy = (u - self.cx) / self.fx, (v - self.cy) / self.fy
        final = None
        if robust:
            m = undistort_radial_tangential(xp.stack((mdx, mdy)), self._k, self._p, self._r_limit)
            mx, my = m[..., 0], m[..., 1]
        else:
            mx, my, dx, dy = fast_undistort_radial_tangential(mdx, mdy, self._k, self._p, self._start_table[0], start)
            final = self._no_ray(mx, my, dx, dy, beyond_radial_tangential(mdx, mdy, self._start_table[1],
                                                                          min(self.fx, self.fy)))
        x, y, z, ok = lift_mei(mx, my, self.xi)
        return x, y, z, ok, final

    def _no_ray(self, mx: Array, my: Array, dx: Array, dy: Array,
                hopeless: Optional[Callable[[Array], Array]]) -> Callable[[Array], Array]:
        """final(idx) of the fast path: True where pixel idx provably has no ray.

        Convention: a settled solution (last step (dx, dy) below ``_SETTLED``) inside the monotonic disc is
        the only one there, so no ray exists where 1 + (1 - xi^2) r^2 < 0 (by a margin: the robust solve
        decides the pixels at the fold itself); also where ``hopeless`` says so.
        """
        xp = array_ops(mx)
        xi2 = self.xi * self.xi
        settled = _SETTLED[0] if xp.is_double(mx) else _SETTLED[1]
        r_limit2 = self._r_limit * self._r_limit

        def final(idx: Array) -> Array:
            x, y, sx, sy = mx[idx], my[idx], dx[idx], dy[idx]
            r2 = x * x + y * y
            out = (sx * sx + sy * sy <= settled * settled * xp.clip(r2, lo=1.0)) & (1 + (1 - xi2) * r2 < -1e-9)
            if math.isfinite(r_limit2):
                out = out & (r2 <= r_limit2)
            return out if hopeless is None else out | hopeless(idx)

        return final

    def _grid_starts(self) -> Optional[StartsOfRows]:
        return radial_tangential_grid_starts((self.fx, self.fy, self.cx, self.cy), self.image_size, self._k, self._p,
                                             self._start_table[0], self._r_limit)

    def _flipped_params(self) -> dict[str, float]:
        return {"cx": self.width - 1 - self.cx, "p2": -self.p2}
