"""The equirectangular camera: a panorama, or a window of longitude and latitude of one."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ._array import Array, array_ops
from .base import Camera


@dataclass(frozen=True, eq=False)
class Equirectangular(Camera):
    """Equirectangular panorama, or a window (lon_min..lon_max, lat_min..lat_max radians) of one.

    Convention: lon = atan2(X, Z), lat = asin(-Y / ||X||) (up positive); x = (lon - lon_min) /
    (lon_max - lon_min) W - 0.5, y = (lat_max - lat) / (lat_max - lat_min) H - 0.5, which is
    x = (lon / 2pi + 0.5) W - 0.5, y = (0.5 - lat / pi) H - 0.5 for the full sphere (straight ahead at
    the image centre). Longitudes are taken within pi of the window's centre. max_angle defaults to pi.

    >>> import math
    >>> import numpy as np
    >>> cam = Equirectangular(width=2048, height=1024)
    >>> cam.wraps, cam.focal_per_radian == 1024 / math.pi
    (True, True)
    >>> xy, valid = cam.project(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))
    >>> xy.tolist(), valid.tolist()  # ahead, right (lon 90 deg), up (lat 90 deg)
    ([[1023.5, 511.5], [1535.5, 511.5], [1023.5, -0.5]], [True, True, True])
    >>> window = cam.cropped(1024, 0, 512, 1024)  # longitudes 0..90 degrees
    >>> round(math.degrees(window.lon_min), 6), round(math.degrees(window.lon_max), 6), window.wraps
    (0.0, 90.0, False)
    """

    width: int
    height: int
    lon_min: float = -math.pi
    lon_max: float = math.pi
    lat_min: float = -math.pi / 2
    lat_max: float = math.pi / 2
    max_angle: Optional[float] = None
    mask: Optional[np.ndarray] = dataclasses.field(default=None, repr=False)

    model = "equirectangular"
    default_depth_kind = "distance"
    _params = ("lon_min", "lon_max", "lat_min", "lat_max")

    def _check_params(self) -> None:
        span = self.lon_max - self.lon_min
        if not 0 < span <= 2 * math.pi + 1e-9:
            raise ValueError(
                f"Equirectangular lon_min < lon_max <= lon_min + 2 pi required, got {self.lon_min!r}, {self.lon_max!r}"
            )
        if not -math.pi / 2 - 1e-9 <= self.lat_min < self.lat_max <= math.pi / 2 + 1e-9:
            raise ValueError(
                f"Equirectangular -pi/2 <= lat_min < lat_max <= pi/2 required, got {self.lat_min!r}, {self.lat_max!r}"
            )

    def _default_max_angle(self) -> float:
        return math.pi

    @property
    def wraps(self) -> bool:
        return abs(self.lon_max - self.lon_min - 2 * math.pi) <= 1e-9

    @property
    def _lon_centre(self) -> float:
        return 0.5 * (self.lon_min + self.lon_max)

    def _pinhole_params(self) -> tuple[float, float, float, float]:
        lon0 = self._lon_centre + math.remainder(-self._lon_centre, 2 * math.pi)
        fx = self.width / (self.lon_max - self.lon_min)
        fy = self.height / (self.lat_max - self.lat_min)
        return fx, fy, fx * (lon0 - self.lon_min) - 0.5, fy * self.lat_max - 0.5

    def _project_xyz(self, x: Array, y: Array, z: Array, angle: Array) -> tuple[Array, Array, Array]:
        xp = array_ops(x)
        lon = xp.atan2(x, z)
        lon = self._lon_centre + xp.remainder(lon - self._lon_centre + math.pi, 2 * math.pi) - math.pi
        lat = xp.atan2(-y, xp.sqrt(x * x + z * z))
        u = (lon - self.lon_min) / (self.lon_max - self.lon_min) * self.width - 0.5
        v = (self.lat_max - lat) / (self.lat_max - self.lat_min) * self.height - 0.5
        return u, v, xp.trues(u)

    def _unproject_uv(
        self, u: Array, v: Array, start: Optional[tuple[Array, Array]] = None, robust: bool = False
    ) -> tuple[Array, Array, Array, Array, None]:
        xp = array_ops(u)
        lon = self.lon_min + (u + 0.5) / self.width * (self.lon_max - self.lon_min)
        lat = self.lat_max - (v + 0.5) / self.height * (self.lat_max - self.lat_min)
        ok = (abs(lat) <= math.pi / 2) & (abs(lon - self._lon_centre) <= math.pi)
        c = xp.cos(lat)
        return c * xp.sin(lon), -xp.sin(lat), c * xp.cos(lon), ok, None

    def _scaled_params(self, sx: float, sy: float) -> dict[str, float]:
        return {}

    def _cropped_params(self, x0: int, y0: int, width: int, height: int) -> dict[str, float]:
        du = (self.lon_max - self.lon_min) / self.width
        dv = (self.lat_max - self.lat_min) / self.height
        return {
            "lon_min": self.lon_min + x0 * du,
            "lon_max": self.lon_min + (x0 + width) * du,
            "lat_max": self.lat_max - y0 * dv,
            "lat_min": self.lat_max - (y0 + height) * dv,
        }

    def _flipped_params(self) -> dict[str, float]:
        return {"lon_min": -self.lon_max, "lon_max": -self.lon_min}

    def _dict_params(self) -> dict[str, float]:
        return {f"{name}_deg": math.degrees(getattr(self, name)) for name in self._params}
