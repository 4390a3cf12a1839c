"""The camera interface every model shares: pixels to unit rays and back, per-pixel geometry, derived cameras.

Convention (every camera): pixel centres at integer coordinates, an image of width W spans
x in [-0.5, W - 0.5]; camera frame x right, y down, z forward; rays are unit vectors, angles in radians.
``project`` and ``unproject`` take numpy arrays or torch tensors of any float dtype and device and
return the same kind. The math is written once against a small array namespace (numpy or torch):
numpy arrays and CPU tensors without gradients run in numpy (zero-copy, by cache-sized chunks of
points, warnings off), CUDA tensors and tensors that need gradients in torch; float16/bfloat16 are
computed in float32. Distorted models unproject by Newton's method and keep a pixel only where the
re-projection error is below 1e-6 px (float64) or 1e-3 px (float32). The solve is a fast path checked
by that re-projection, then a robust one for what it leaves: a few fixed Newton iterations from a
start read off a per-camera table of the inverse radial distortion (for whole images: from the
solution on a coarse grid of pixels, bilinearly interpolated), accepted where the re-projection error
is below 1e-3 of the tolerance (float64); every other pixel, unless it provably has no valid solution,
is solved again from scratch by Newton iterations run to convergence. Pixel grids (``valid_mask``,
``pixel_rays``, ``off_axis_angle``, depth conversions) share one float64 solve per camera, also shared
by the ``with_mask`` / ``with_max_angle`` copies. The monotonic region of each
distortion is found once per camera: a sweep of the derivative of distorted against undistorted
radius (or angle), refined by bisection; beyond it points and pixels are invalid. Invalid rays are
(0, 0, 1) and invalid pixels finite, never NaN. An OpenCV camera whose distortion folds inside its
image is refused at construction unless max_angle or the mask excludes the fold (see ``OpenCV``);
fisheye and MEI images normally hold an image circle, so there the fold only bounds the valid pixels.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import weakref
from collections.abc import Callable
from typing import Any, ClassVar, Optional

import numpy as np
import torch

from . import _pixel_solve
from ._array import Array, as_array, chunked
from ._checks import mask_array, positive_int, real
from ._solvers import StartsOfRows

#: Default max_angle of Pinhole and OpenCV cameras: just under 90 degrees (their rays need Z > 0).
PINHOLE_MAX_ANGLE = math.pi / 2 - 1e-9

#: The per-pixel model geometry of live cameras, by identity (a camera is immutable): computed once per camera and
#: shared by its ``with_mask`` / ``with_max_angle`` copies, dropped with the camera.
_GEOMETRY_CELLS: weakref.WeakKeyDictionary[Any, dict[str, Any]] = weakref.WeakKeyDictionary()
_CELLS_LOCK = threading.Lock()


class Camera:
    """A camera of width x height pixels: unit rays of its frame to pixels and back.

    Convention: pixel centres at integer coordinates (an image of width W spans x in [-0.5, W - 0.5]);
    camera frame x right, y down, z forward; rays unit vectors; ``max_angle`` is the half-angle of the
    image circle (radians, angle to +z); ``mask`` (H, W) bool, True where the lens sees the scene.
    Concrete models are frozen dataclasses; ``max_angle=None`` at construction means the model's default.
    """

    model: ClassVar[str]
    default_depth_kind: ClassVar[str]
    _params: ClassVar[tuple[str, ...]]
    _iterative: ClassVar[bool] = False

    width: int
    height: int
    max_angle: float
    mask: Optional[np.ndarray]

    def __post_init__(self) -> None:
        cls = type(self).__name__
        for name in self._params:
            object.__setattr__(self, name, real(getattr(self, name), f"{cls}.{name}"))
        for name in ("width", "height"):
            object.__setattr__(self, name, positive_int(getattr(self, name), f"{cls}.{name}"))
        self._check_params()
        given = self.max_angle is not None
        object.__setattr__(self, "_max_angle_given", given)
        if given:
            angle = real(self.max_angle, f"{cls}.max_angle")
            if not 0 < angle <= math.pi:
                raise ValueError(f"{cls}.max_angle must be in (0, pi] radians, got {angle!r}")
        else:
            angle = self._default_max_angle()
        object.__setattr__(self, "max_angle", float(angle))
        object.__setattr__(self, "mask", mask_array(self.mask, self.image_size, f"{cls}.mask"))

    # -------------------------------------------------------------------------------- model hooks

    def _check_params(self) -> None:
        cls = type(self).__name__
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{cls}.{name} must be a focal length > 0 (pixels), got {getattr(self, name)!r}")

    def _default_max_angle(self) -> float:
        return PINHOLE_MAX_ANGLE

    def _project_xyz(self, x: Array, y: Array, z: Array, angle: Array) -> tuple[Array, Array, Array]:
        """(pixel x, pixel y, valid for the model) of points with components x, y, z (finite, norm > 0)
        whose off-axis angle is angle; no max_angle."""
        raise NotImplementedError

    def _unproject_uv(
        self, u: Array, v: Array, start: Optional[tuple[Array, Array]] = None, robust: bool = False
    ) -> tuple[Array, Array, Array, Array, Optional[Callable[[Array], Array]]]:
        """(ray x, y, z, valid for the model, final) of finite pixels (u, v), before the re-projection check.

        Convention: iterative models run their fast path, or with ``robust`` Newton iterations to
        convergence from the distorted point; ``start`` replaces the fast path's start (whole-image grids).
        ``final`` is None or final(idx) -> bool (len(idx),): True where the pixel idx, invalid after the fast
        path, is proven to have no valid solution, so the robust solve is not tried there.
        """
        raise NotImplementedError

    def _grid_starts(self) -> Optional[StartsOfRows]:
        """None, or starts(r0, r1) -> fast-path start (flat arrays) of the pixels of rows r0..r1-1."""
        return None

    def _pinhole_params(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) of the on-axis pinhole camera."""
        return self.fx, self.fy, self.cx, self.cy

    def _scaled_params(self, sx: float, sy: float) -> dict[str, float]:
        return {"fx": sx * self.fx, "fy": sy * self.fy, "cx": sx * (self.cx + 0.5) - 0.5, "cy": sy * (self.cy + 0.5) - 0.5}

    def _cropped_params(self, x0: int, y0: int, width: int, height: int) -> dict[str, float]:
        return {"cx": self.cx - x0, "cy": self.cy - y0}

    def _flipped_params(self) -> dict[str, float]:
        return {"cx": self.width - 1 - self.cx}

    def _dict_params(self) -> dict[str, float]:
        return {name: getattr(self, name) for name in self._params}

    # -------------------------------------------------------------------------------- properties

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W)."""
        return (self.height, self.width)

    @property
    def is_pinhole(self) -> bool:
        """True for a Pinhole camera, or an OpenCV one whose coefficients are all exactly 0."""
        return False

    @property
    def wraps(self) -> bool:
        """True only for an equirectangular camera spanning the full 360 degrees of longitude."""
        return False

    @property
    def principal_point(self) -> tuple[float, float]:
        """(cx, cy): the image point of the +z ray."""
        _, _, cx, cy = self._pinhole_params()
        return (cx, cy)

    @property
    def focal_per_radian(self) -> float:
        """On-axis pixels per radian along y: fy (pinhole, opencv, fisheye), fy / (1 + xi) (mei), H / lat span (erp)."""
        return self._pinhole_params()[1]

    def pinhole_K(self) -> np.ndarray:
        """K (3, 3) float64 of the on-axis resolution.

        Convention: pinhole/opencv: K itself; fisheye: fx, fy, cx, cy; mei: fx / (1 + xi), fy / (1 + xi),
        cx, cy; equirectangular: W / lon span, H / lat span (equal for square pixels), principal point.
        """
        fx, fy, cx, cy = self._pinhole_params()
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    # -------------------------------------------------------------------------------- project / unproject

    def project(self, X: Array, *, return_valid: bool = True) -> Any:
        """Pixels (..., 2) of points or rays X (..., 3) (any norm > 0), and valid (...,) bool.

        Convention: camera frame x right, y down, z forward; pixel centres at integer coordinates.
        Same type, dtype and device as X (numpy or torch). valid = in the model's domain (Z > 0 where
        the model needs it, inside the monotonic region, before MEI's fold) and off-axis angle <=
        max_angle; it does not test the image rectangle (see ``in_image``). Pixels of invalid points
        are finite and meaningless.
        """
        t, back = as_array(X, "X", 3)
        xy, ok = chunked(lambda a: _pixel_solve.project_checked(self, a), t)
        return (back(xy), back(ok)) if return_valid else back(xy)

    def unproject(self, xy: Array) -> tuple[Any, Any]:
        """Unit rays (..., 3) of pixels xy (..., 2), and valid (...,) bool.

        Convention: pixel centres at integer coordinates; camera frame x right, y down, z forward.
        Same type, dtype and device as xy. valid = in the model's domain, off-axis angle <= max_angle
        and, for distorted models, a Newton solution whose re-projection error is below 1e-6 px
        (float64) or 1e-3 px (float32). Invalid rays are (0, 0, 1).
        """
        t, back = as_array(xy, "xy", 2)
        rays, ok = self._solve_flat(t.reshape(-1, 2), self.max_angle)
        return back(rays.reshape(t.shape[:-1] + (3,))), back(ok.reshape(t.shape[:-1]))

    def in_image(self, xy: Array) -> Any:
        """True where xy (..., 2) lies inside [-0.5, W - 0.5] x [-0.5, H - 0.5] (numpy or torch)."""
        t, back = as_array(xy, "xy", 2)
        x, y = t[..., 0], t[..., 1]
        return back((x >= -0.5) & (x <= self.width - 0.5) & (y >= -0.5) & (y <= self.height - 0.5))

    def _solve_flat(self, xy: Array, max_angle: Optional[float] = None) -> tuple[Array, ...]:
        """(rays (n, 3), valid for the model (n,), off-axis angle (n,)) of pixels xy, flattened; with max_angle,
        (rays, valid) where valid also needs the angle within it (``_pixel_solve.solve_pixels``)."""
        return _pixel_solve.solve_pixels(self, xy, max_angle)

    def _solve_robust(self, u: Array, v: Array) -> tuple[Array, Array, Array, Array, Array]:
        """(ray x, y, z, valid for the model, off-axis angle) of finite pixels (u, v) by the robust path."""
        return _pixel_solve.solve_robust(self, u, v)

    # -------------------------------------------------------------------------------- per pixel

    def pixel_rays(self, *, dtype: torch.dtype = torch.float64, device: Any = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Unit rays (H, W, 3) of every pixel centre and valid (H, W) (= ``valid_mask``), torch.

        Convention: pixel (column i, row j) at (i, j); rays invalid for the model or beyond max_angle are
        (0, 0, 1); the rays of pixels outside ``mask`` are kept, their valid is False. Computed once per
        camera in float64 (shared with ``valid_mask``), then cast to dtype (a float dtype; float32 for
        others) on device.
        """
        rays, ok = self._pixel_geometry()
        out = np.array(rays)
        out[~ok] = (0.0, 0.0, 1.0)
        valid = ok if self.mask is None else ok & self.mask
        if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            dtype = torch.float32
        return torch.from_numpy(out).to(device=device, dtype=dtype), torch.from_numpy(valid).to(device=device)

    @property
    def _geometry_cell(self) -> dict[str, Any]:
        """Holds ``_model_geometry`` once computed (in ``_GEOMETRY_CELLS``, never on the camera);
        ``with_mask`` / ``with_max_angle`` copies share the cell."""
        with _CELLS_LOCK:
            return _GEOMETRY_CELLS.setdefault(self, {})

    @property
    def _model_geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rays (H, W, 3), model-valid (H, W), off-axis angle (H, W)) of every pixel centre, float64,
        before max_angle and mask; read-only."""
        cell = self._geometry_cell
        if "geometry" not in cell:
            cell["geometry"] = self._grid_geometry()
        return cell["geometry"]

    def _grid_geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``_model_geometry`` computed (``_pixel_solve.grid_geometry``)."""
        return _pixel_solve.grid_geometry(self)

    def _pixel_geometry(self) -> tuple[np.ndarray, np.ndarray]:
        """(rays (H, W, 3) float64, valid (H, W) for the model and max_angle) of every pixel centre."""
        rays, ok, angle = self._model_geometry
        return rays, ok & (angle <= self.max_angle)

    def valid_mask(self) -> np.ndarray:
        """(H, W) bool: pixel centres whose unprojection is valid (model, max_angle) and inside ``mask``."""
        ok = self._pixel_geometry()[1]
        return ok if self.mask is None else ok & self.mask

    def off_axis_angle(self) -> np.ndarray:
        """(H, W) float64 radians: the angle of each pixel's ray to +z; NaN where not ``valid_mask``."""
        return np.where(self.valid_mask(), self._model_geometry[2], np.nan)

    def depth_from_distance(self, distance: Array) -> Any:
        """z-depth (..., H, W) from distance along the ray: z = distance * rhat_z.

        Convention: rhat the unit ray of each pixel centre; 0 where the ray is invalid or rhat_z <= 0.
        numpy or torch, same type back.
        """
        return self._per_pixel(distance, "distance", lambda v, rz: v * rz)

    def distance_from_depth(self, depth: Array) -> Any:
        """Distance along the ray (..., H, W) from z-depth: distance = z / rhat_z.

        Convention: rhat the unit ray of each pixel centre; 0 where the ray is invalid or rhat_z <= 0.
        numpy or torch, same type back.
        """
        return self._per_pixel(depth, "depth", lambda v, rz: v / rz)

    def _per_pixel(self, values: Array, name: str, op: Callable[[Any, Any], Any]) -> Any:
        rays, ok = self._pixel_geometry()
        rz = rays[..., 2]
        usable = ok & (rz > 0)
        rz = np.where(usable, rz, 1.0)
        if tuple(np.shape(values))[-2:] != self.image_size:
            raise ValueError(
                f"{name} must have shape (..., H, W) = (..., {self.height}, {self.width}), got {tuple(np.shape(values))}"
            )
        if isinstance(values, torch.Tensor):
            dtype = values.dtype if values.is_floating_point() else torch.float32
            rz_t = torch.as_tensor(rz, dtype=dtype, device=values.device)
            usable_t = torch.as_tensor(usable, device=values.device)
            return torch.where(usable_t, op(values.to(dtype), rz_t), torch.zeros((), dtype=dtype, device=values.device))
        v = np.asarray(values, dtype=np.float64)
        return np.where(usable, op(v, rz), 0.0)

    # -------------------------------------------------------------------------------- derived cameras

    def _replace(self, **changes: Any) -> Camera:
        if "max_angle" not in changes and not self._max_angle_given:
            changes["max_angle"] = None
        return dataclasses.replace(self, **changes)

    def scaled(self, sx: float, sy: Optional[float] = None) -> Camera:
        """The camera of the image resized by (sx, sy) = (W' / W, H' / H) (sy defaults to sx).

        Convention: pixel centres map as x' = sx (x + 0.5) - 0.5, so f' = s f, c' = s (c + 0.5) - 0.5;
        an equirectangular window keeps its angles. W' = sx W must be an integer (ValueError otherwise);
        the mask is resized nearest-exact. Exact for every model (distortion acts before K).
        """
        sy = sx if sy is None else sy
        sx, sy = real(sx, "sx"), real(sy, "sy")
        W, H = _scaled_size("sx", sx, self.width), _scaled_size("sy", sy, self.height)
        mask = None if self.mask is None else _resize_mask(self.mask, H, W)
        return self._replace(width=W, height=H, mask=mask, **self._scaled_params(W / self.width, H / self.height))

    def cropped(self, x0: int, y0: int, width: int, height: int) -> Camera:
        """The camera of the crop of that size whose top-left pixel is image pixel (x0, y0).

        Convention: c' = c - (x0, y0); an equirectangular camera becomes the window of the crop. The crop
        must lie inside the image.
        """
        for name, v in (("x0", x0), ("y0", y0)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{name} must be a non-negative int pixel offset, got {v!r}")
        width, height = positive_int(width, "width"), positive_int(height, "height")
        if x0 + width > self.width or y0 + height > self.height:
            raise ValueError(
                f"crop x0={x0}, y0={y0}, width={width}, height={height} must lie inside the {self.width}x{self.height} image"
            )
        x0, y0 = int(x0), int(y0)
        mask = None if self.mask is None else self.mask[y0 : y0 + height, x0 : x0 + width]
        return self._replace(width=width, height=height, mask=mask, **self._cropped_params(x0, y0, width, height))

    def flipped(self) -> Camera:
        """The camera of the horizontally flipped image: pixel x -> W - 1 - x.

        Convention: the flipped camera sees the mirrored scene (X -> -X), so cx' = W - 1 - cx; in the
        tangential terms x' = x R + 2 p1 x y + p2 (r^2 + 2 x^2), y' = y R + p1 (r^2 + 2 y^2) + 2 p2 x y,
        negating x keeps the p1 terms and flips the p2 terms, so p1' = p1, p2' = -p2 (OpenCV, MEI);
        Kannala-Brandt is radially symmetric; an equirectangular window becomes (-lon_max, -lon_min).
        Exact for every model.
        """
        mask = None if self.mask is None else self.mask[:, ::-1]
        return self._replace(mask=mask, **self._flipped_params())

    def with_mask(self, mask: Any) -> Camera:
        """The same camera with mask (H, W) bool (non-zero = sees the scene), or None for no mask."""
        return self._sharing_geometry(self._replace(mask=mask))

    def with_max_angle(self, radians: float) -> Camera:
        """The same camera with the image circle's half-angle max_angle (radians, in (0, pi])."""
        return self._sharing_geometry(self._replace(max_angle=radians))

    def _sharing_geometry(self, camera: Camera) -> Camera:
        """camera (same model parameters as self) shares self's per-pixel rays, computed at most once."""
        cell = self._geometry_cell
        with _CELLS_LOCK:
            _GEOMETRY_CELLS[camera] = cell
        return camera

    def to_dict(self) -> dict[str, Any]:
        """The dict form read by ``camera_from_dict`` (model, width, height, parameters, max_angle_deg).

        Convention: ``max_angle_deg`` only when it was set (else the model's default is implied);
        equirectangular windows in degrees (lon_min_deg, ...); the mask is not part of the dict.
        """
        d: dict[str, Any] = {"model": self.model, "width": self.width, "height": self.height}
        d.update(self._dict_params())
        if self._max_angle_given:
            d["max_angle_deg"] = math.degrees(self.max_angle)
        return d


def _scaled_size(name: str, s: float, n: int) -> int:
    """s n as a pixel count: ValueError unless s > 0 and s n is a positive integer (an exact resize)."""
    if s <= 0:
        raise ValueError(f"{name} must be a scale factor > 0, got {s!r}")
    if abs(s * n - round(s * n)) > 1e-6 * max(1.0, s * n) or round(s * n) < 1:
        raise ValueError(f"{name} * {n} = {s * n!r} must be a positive integer image size (an exact resize)")
    return int(round(s * n))


def _resize_mask(mask: np.ndarray, H: int, W: int) -> np.ndarray:
    """mask (h, w) resized to (H, W), nearest-exact: each new pixel centre takes the old pixel it falls in."""
    h, w = mask.shape
    rows = np.minimum(((np.arange(H) + 0.5) * h / H).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(W) + 0.5) * w / W).astype(np.int64), w - 1)
    return mask[rows[:, None], cols[None, :]]
