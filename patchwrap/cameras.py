"""Camera models beyond pinhole: pixels to unit rays and back (DESIGN.md "Any camera").

Five models share one interface (:class:`Camera`): :class:`Pinhole`, :class:`OpenCV` (radial-tangential,
``cv2.projectPoints``), :class:`Fisheye` (Kannala-Brandt, ``cv2.fisheye``), :class:`Mei` (unified
omnidirectional, ``cv2.omnidir``, KITTI-360 image_02/03) and :class:`Equirectangular` (panoramas and
windows of them). ``camera_from_dict`` reads the camera blocks of the data manifests, ``as_camera``
turns a K, an :class:`~patchwrap.camera.Intrinsics`, a dict or a camera into a camera.

Convention (every camera here): pixel centres at integer coordinates, an image of width W spans
x in [-0.5, W - 0.5]; camera frame x right, y down, z forward; rays are unit vectors, angles in radians.
``project`` and ``unproject`` take numpy arrays or torch tensors of any float dtype and device and
return the same kind. The math is written once against a small array namespace (numpy or torch):
numpy arrays and CPU tensors without gradients run in numpy (zero-copy, by cache-sized chunks of
points, warnings off), CUDA tensors and tensors that need gradients in torch; float16/bfloat16 are
computed in float32. Distorted models unproject by Newton's method and keep a pixel only where the
re-projection error is below 1e-6 px (float64) or 1e-3 px (float32). The monotonic region of each
distortion is found once per camera: a sweep of the derivative of distorted against undistorted
radius (or angle), refined by bisection; beyond it points and pixels are invalid. Invalid rays are
(0, 0, 1) and invalid pixels finite, never NaN. An OpenCV camera whose distortion folds inside its
image is refused at construction unless max_angle or the mask excludes the fold (see ``OpenCV``);
fisheye and MEI images normally hold an image circle, so there the fold only bounds the valid pixels.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import KW_ONLY, dataclass
from functools import cached_property
from types import SimpleNamespace
from typing import Any, ClassVar, Optional, Union

import numpy as np
import torch

from .camera import Intrinsics

__all__ = [
    "Camera",
    "Pinhole",
    "OpenCV",
    "Fisheye",
    "Mei",
    "Equirectangular",
    "CAMERA_MODELS",
    "camera_from_dict",
    "as_camera",
    "PINHOLE_MAX_ANGLE",
]

#: Default max_angle of Pinhole and OpenCV cameras: just under 90 degrees (their rays need Z > 0).
PINHOLE_MAX_ANGLE = math.pi / 2 - 1e-9

_NEWTON_ITERATIONS = 40
_CPU_CHUNK = 1 << 14
_GPU_CHUNK = 1 << 22
_RADIUS_SWEEP = np.concatenate([np.linspace(0.0, 2.0, 4001), np.geomspace(2.0, 1e6, 4000)[1:]])
_ANGLE_SWEEP = np.linspace(0.0, math.pi, 20001)

Array = Union[np.ndarray, torch.Tensor]


# ------------------------------------------------------------------------------------------------ plumbing


_NUMPY = SimpleNamespace(
    stack=lambda arrays, axis=-1: np.stack(arrays, axis=axis),
    cat=lambda arrays, axis=-1: np.concatenate(arrays, axis=axis),
    where=np.where,
    atan2=np.arctan2,
    hypot=np.hypot,
    sqrt=np.sqrt,
    sin=np.sin,
    cos=np.cos,
    remainder=np.remainder,
    isfinite=np.isfinite,
    norm=lambda x: np.sqrt((x * x).sum(axis=-1)),
    clip=lambda x, lo=None, hi=None: np.clip(x, lo, hi),
    nan0=lambda x: np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0),
    flatnonzero=np.flatnonzero,
    copy=np.copy,
    falses=lambda x: np.zeros(x.shape, dtype=bool),
    trues=lambda x: np.ones(x.shape, dtype=bool),
    const=lambda values, like: np.asarray(values, dtype=like.dtype),
    empty=lambda like, n: np.empty((n,) + like.shape[1:], dtype=like.dtype),
    all_last=lambda x: x.all(axis=-1),
    is_double=lambda x: x.dtype == np.float64,
)

_TORCH = SimpleNamespace(
    stack=lambda arrays, axis=-1: torch.stack(arrays, dim=axis),
    cat=lambda arrays, axis=-1: torch.cat(arrays, dim=axis),
    where=torch.where,
    atan2=torch.atan2,
    hypot=torch.hypot,
    sqrt=torch.sqrt,
    sin=torch.sin,
    cos=torch.cos,
    remainder=torch.remainder,
    isfinite=torch.isfinite,
    norm=lambda x: torch.linalg.vector_norm(x, dim=-1),
    clip=lambda x, lo=None, hi=None: torch.clamp(x, min=lo, max=hi),
    nan0=lambda x: torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0),
    flatnonzero=lambda x: torch.nonzero(x).flatten(),
    copy=torch.clone,
    falses=lambda x: torch.zeros(x.shape, dtype=torch.bool, device=x.device),
    trues=lambda x: torch.ones(x.shape, dtype=torch.bool, device=x.device),
    const=lambda values, like: torch.tensor(values, dtype=like.dtype, device=like.device),
    empty=lambda like, n: torch.empty((n,) + tuple(like.shape[1:]), dtype=like.dtype, device=like.device),
    all_last=lambda x: x.all(dim=-1),
    is_double=lambda x: x.dtype == torch.float64,
)


def _ops(x: Array) -> SimpleNamespace:
    """The array namespace of x: the same few functions for numpy arrays and torch tensors."""
    return _TORCH if isinstance(x, torch.Tensor) else _NUMPY


def _as_array(x: Any, name: str, last: int) -> tuple[Array, Callable[[Array], Any]]:
    """x as a float array (..., last) to compute with, and the function that turns results back into
    x's kind and float dtype (float16/bfloat16 are computed in float32).

    Convention: numpy arrays and CPU tensors that need no gradient are computed with numpy (zero-copy;
    single-threaded numpy beats torch's thread pool on small per-point kernels); other tensors with torch.
    """
    if isinstance(x, torch.Tensor):
        dtype = x.dtype if x.dtype in (torch.float32, torch.float64) else torch.float32
        out_dtype = x.dtype if x.is_floating_point() else dtype
        device = x.device
        if device.type == "cpu" and not x.requires_grad:
            a: Array = x.detach().to(dtype).numpy()

            def back(r: Array) -> Any:
                t = torch.from_numpy(np.ascontiguousarray(r))
                return t.to(out_dtype) if t.is_floating_point() else t

        else:
            a = x.to(dtype)

            def back(r: Array) -> Any:
                return r.to(out_dtype) if r.is_floating_point() else r

    else:
        try:
            arr = np.asarray(x)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name} must be a numpy array or torch tensor, got {type(x).__name__}") from exc
        if arr.dtype.kind not in "fiub":
            raise TypeError(f"{name} must be numeric, got dtype {arr.dtype}")
        out = arr.dtype if arr.dtype.kind == "f" else np.dtype(np.float64)
        a = arr.astype(out if out in (np.float32, np.float64) else np.float32, copy=False)

        def back(r: Array) -> Any:
            return r.astype(out, copy=False) if r.dtype.kind == "f" else r

    if a.ndim == 0 or a.shape[-1] != last:
        raise ValueError(f"{name} must have shape (..., {last}), got {tuple(a.shape)}")
    return a, back


def _chunked(fn: Callable[[Array], tuple[Array, ...]], a: Array) -> tuple[Array, ...]:
    """fn applied to a (..., C) in chunks of points (all its work is per point): on the CPU, chunks
    that fit the cache are several times faster than whole-image temporaries. Numpy warnings are off."""
    flat = a.reshape(-1, a.shape[-1])
    n = flat.shape[0]
    chunk = _GPU_CHUNK if isinstance(a, torch.Tensor) and a.device.type != "cpu" else _CPU_CHUNK
    with np.errstate(all="ignore"):
        first = fn(flat[:chunk])
        outs = first if n <= chunk else tuple(_ops(a).empty(o, n) for o in first)
        for i in range(0, n, chunk) if n > chunk else ():
            for o, part in zip(outs, first if i == 0 else fn(flat[i : i + chunk])):
                o[i : i + chunk] = part
    return tuple(o.reshape(a.shape[:-1] + o.shape[1:]) for o in outs)


def _tolerance(xy: Array) -> float:
    """Re-projection error (pixels) below which an iterative unprojection counts as converged."""
    return 1e-6 if _ops(xy).is_double(xy) else 1e-3


def _off_axis(X: Array) -> Array:
    """Angle of X (..., 3) to +z."""
    xp = _ops(X)
    return xp.atan2(xp.hypot(X[..., 0], X[..., 1]), X[..., 2])


def _axis_rays_where(ok: Array, rays: Array) -> Array:
    """rays where ok, (0, 0, 1) elsewhere."""
    xp = _ops(rays)
    return xp.where(ok[..., None], rays, xp.const([0.0, 0.0, 1.0], rays))


def _homogeneous_rays(m: Array) -> Array:
    """Unit rays along (m_x, m_y, 1) for normalised points m (..., 2)."""
    xp = _ops(m)
    X = xp.cat((m, m[..., :1] * 0 + 1))
    return X / xp.norm(X)[..., None]


def _real(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a real number, got {value!r} ({type(value).__name__})")
    if not math.isfinite(float(value)):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def _positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be a positive int (pixels), got {value!r} ({type(value).__name__})")
    if value < 1:
        raise ValueError(f"{name} must be a positive int (pixels), got {value!r}")
    return int(value)


def _mask_array(mask: Any, size: tuple[int, int], name: str) -> Optional[np.ndarray]:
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


def _monotonic_limit(derivative: Callable[[np.ndarray], np.ndarray], sweep: np.ndarray) -> float:
    """Largest t such that derivative > 0 on [sweep[0], t]; inf when it stays positive over the sweep.

    Convention: the first sweep sample where the derivative is <= 0 (or not finite) brackets the limit
    with its predecessor; 80 bisection steps refine it to the last point known to be positive.
    """
    with np.errstate(all="ignore"):
        positive = derivative(sweep) > 0
    bad = np.flatnonzero(~positive)
    if bad.size == 0:
        return math.inf
    lo, hi = float(sweep[max(bad[0] - 1, 0)]), float(sweep[bad[0]])
    with np.errstate(all="ignore"):
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            if derivative(np.array(mid)) > 0:
                lo = mid
            else:
                hi = mid
    return lo


# ------------------------------------------------------------------------------------------------ distortion


def _radial(r2: Any, k: tuple[float, ...]) -> tuple[Any, Any]:
    """(1 + k1 r2 + k2 r2^2 + k3 r2^3) / (1 + k4 r2 + k5 r2^2 + k6 r2^3) and its derivative in r2.

    Plain arithmetic: works on floats, numpy arrays and torch tensors alike.
    """
    k1, k2, k3, k4, k5, k6 = k
    num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    dnum = k1 + r2 * (2 * k2 + r2 * 3 * k3)
    dden = k4 + r2 * (2 * k5 + r2 * 3 * k6)
    return num / den, (dnum * den - num * dden) / (den * den)


def _radial_limit(k: tuple[float, ...]) -> float:
    """Largest undistorted radius r with d(r R(r^2))/dr > 0 (and a positive denominator) up to r."""

    def derivative(r: np.ndarray) -> np.ndarray:
        r2 = r * r
        R, dR = _radial(r2, k)
        den = 1 + r2 * (k[3] + r2 * (k[4] + r2 * k[5]))
        return np.where(den > 0, R + 2 * r2 * dR, -1.0)

    return _monotonic_limit(derivative, _RADIUS_SWEEP)


def _distort(m: Array, k: tuple[float, ...], p: tuple[float, float]) -> Array:
    """Radial-tangential distortion of normalised points m (..., 2), exactly as cv2.projectPoints."""
    xd, yd = _distort_xy(m[..., 0], m[..., 1], k, p)[:2]
    return _ops(m).stack((xd, yd))


def _distort_xy(x: Array, y: Array, k: tuple[float, ...], p: tuple[float, float]) -> tuple[Array, ...]:
    """(xd, yd, dxd/dx, dxd/dy, dyd/dx, dyd/dy) of the radial-tangential distortion at (x, y).

    Convention: xd = x R + 2 p1 x y + p2 (r^2 + 2 x^2), yd = y R + p1 (r^2 + 2 y^2) + 2 p2 x y with
    R = R(r^2) of ``_radial``.
    """
    p1, p2 = p
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    R, dR = _radial(r2, k)
    xd = x * R + 2 * p1 * xy + p2 * (r2 + 2 * xx)
    yd = y * R + p1 * (r2 + 2 * yy) + 2 * p2 * xy
    cross = 2 * xy * dR + 2 * p1 * x + 2 * p2 * y
    return xd, yd, R + 2 * xx * dR + 2 * p1 * y + 6 * p2 * x, cross, cross, R + 2 * yy * dR + 6 * p1 * y + 2 * p2 * x


def _newton(
    step: Callable[[tuple[Array, ...], tuple[Array, ...]], tuple[Array, ...]],
    start: tuple[Array, ...],
    target: tuple[Array, ...],
) -> tuple[Array, ...]:
    """Newton iterations on flat arrays, each element until its own step settles.

    Convention: ``step(values, targets)`` returns the next values of the elements still iterating;
    an element settles when its step is below 1e-13 (float64) or 1e-6 (float32) times max(1, |value|)
    and then leaves the active set, so late iterations touch few elements.
    """
    xp = _ops(start[0])
    values = tuple(xp.copy(v) for v in start)
    stop = 1e-13 if xp.is_double(values[0]) else 1e-6
    active: Optional[Array] = None
    for _ in range(_NEWTON_ITERATIONS):
        now = values if active is None else tuple(v[active] for v in values)
        goal = target if active is None else tuple(t[active] for t in target)
        new = step(now, goal)
        moved = xp.falses(new[0])
        for v, n in zip(now, new):
            moved |= ~(abs(n - v) <= stop * xp.clip(abs(v), lo=1.0))
        if active is None:
            values = new
            active = xp.flatnonzero(moved)
        else:
            for v, n in zip(values, new):
                v[active] = n
            active = active[moved]
        if active.shape[0] == 0:
            break
    return values


def _undistort(md: Array, k: tuple[float, ...], p: tuple[float, float], r_limit: float) -> Array:
    """Normalised points m with _distort(m) = md (..., 2): 2-D Newton from m = md.

    Convention: iterates stay within the monotonic radius r_limit; convergence is judged by the caller
    (re-projection error), so a point without a solution simply ends up wherever Newton left it.
    """
    xp = _ops(md)

    def step(m: tuple[Array, ...], goal: tuple[Array, ...]) -> tuple[Array, ...]:
        x, y = m
        xd, yd, a, b, c, d = _distort_xy(x, y, k, p)
        ex, ey = xd - goal[0], yd - goal[1]
        det = a * d - b * c
        usable = xp.isfinite(det) & (abs(det) > 1e-30)
        det = xp.where(usable, det, det * 0 + 1)
        x = x - xp.nan0(xp.where(usable, (d * ex - b * ey) / det, det * 0))
        y = y - xp.nan0(xp.where(usable, (a * ey - c * ex) / det, det * 0))
        if math.isfinite(r_limit):
            shrink = r_limit / xp.clip(xp.hypot(x, y), lo=r_limit)
            x, y = x * shrink, y * shrink
        return x, y

    flat = md.reshape(-1, 2)
    target = (xp.copy(flat[:, 0]), xp.copy(flat[:, 1]))
    x, y = _newton(step, target, target)
    return xp.stack((x, y)).reshape(md.shape)


def _kb_theta_d(theta: Any, k: tuple[float, ...]) -> Any:
    """Kannala-Brandt theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)."""
    t2 = theta * theta
    return theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


def _kb_slope(theta: Any, k: tuple[float, ...]) -> Any:
    """d theta_d / d theta."""
    t2 = theta * theta
    return 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))


# ------------------------------------------------------------------------------------------------ base class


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
            object.__setattr__(self, name, _real(getattr(self, name), f"{cls}.{name}"))
        for name in ("width", "height"):
            object.__setattr__(self, name, _positive_int(getattr(self, name), f"{cls}.{name}"))
        self._check_params()
        given = self.max_angle is not None
        object.__setattr__(self, "_max_angle_given", given)
        if given:
            angle = _real(self.max_angle, f"{cls}.max_angle")
            if not 0 < angle <= math.pi:
                raise ValueError(f"{cls}.max_angle must be in (0, pi] radians, got {angle!r}")
        else:
            angle = self._default_max_angle()
        object.__setattr__(self, "max_angle", float(angle))
        object.__setattr__(self, "mask", _mask_array(self.mask, self.image_size, f"{cls}.mask"))
        self._check_fold()

    # -------------------------------------------------------------------------------- model hooks

    def _check_params(self) -> None:
        cls = type(self).__name__
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{cls}.{name} must be a focal length > 0 (pixels), got {getattr(self, name)!r}")

    def _default_max_angle(self) -> float:
        return PINHOLE_MAX_ANGLE

    def _check_fold(self) -> None:
        """Refuse a camera whose distortion folds inside its image (OpenCV; see there)."""

    def _project_points(self, X: Array) -> tuple[Array, Array]:
        raise NotImplementedError

    def _unproject_pixels(self, xy: Array) -> tuple[Array, Array]:
        raise NotImplementedError

    def _pinhole_params(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) of the on-axis pinhole camera."""
        return self.fx, self.fy, self.cx, self.cy

    def _scaled_params(self, sx: float, sy: float) -> dict[str, float]:
        return {"fx": sx * self.fx, "fy": sy * self.fy, "cx": sx * (self.cx + 0.5) - 0.5, "cy": sy * (self.cy + 0.5) - 0.5}

    def _cropped_params(self, x0: int, y0: int, width: int, height: int) -> dict[str, float]:
        return {"cx": self.cx - x0, "cy": self.cy - y0}

    def _flipped_params(self) -> dict[str, float]:
        return {"cx": self.width - 1 - self.cx}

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
        t, back = _as_array(X, "X", 3)
        xy, ok = _chunked(self._project_checked, t)
        return (back(xy), back(ok)) if return_valid else back(xy)

    def _project_checked(self, X: Array) -> tuple[Array, Array]:
        xp = _ops(X)
        n = xp.norm(X)
        usable = xp.isfinite(n) & (n > 0)
        X = _axis_rays_where(usable, X)
        xy, ok = self._project_points(X)
        return xp.nan0(xy), ok & usable & (_off_axis(X) <= self.max_angle)

    def unproject(self, xy: Array) -> tuple[Any, Any]:
        """Unit rays (..., 3) of pixels xy (..., 2), and valid (...,) bool.

        Convention: pixel centres at integer coordinates; camera frame x right, y down, z forward.
        Same type, dtype and device as xy. valid = in the model's domain, off-axis angle <= max_angle
        and, for distorted models, a Newton solution whose re-projection error is below 1e-6 px
        (float64) or 1e-3 px (float32). Invalid rays are (0, 0, 1).
        """
        t, back = _as_array(xy, "xy", 2)
        rays, ok = _chunked(self._unproject_checked, t)
        return back(rays), back(ok)

    def _unproject_checked(self, xy: Array) -> tuple[Array, Array]:
        rays, ok = self._solve(xy)
        ok = ok & (_off_axis(rays) <= self.max_angle)
        return _axis_rays_where(ok, rays), ok

    def _solve(self, xy: Array) -> tuple[Array, Array]:
        """Rays and model validity of pixels xy (no max_angle): a Newton result must re-project."""
        xp = _ops(xy)
        finite = xp.all_last(xp.isfinite(xy))
        xy = xp.where(finite[..., None], xy, xp.const(self.principal_point, xy))
        rays, ok = self._unproject_pixels(xy)
        ok = ok & finite & xp.all_last(xp.isfinite(rays))
        rays = _axis_rays_where(ok, rays)
        if self._iterative:
            again, ok_again = self._project_points(rays)
            ok = ok & ok_again & (xp.norm(again - xy) < _tolerance(xy))
        return rays, ok

    def in_image(self, xy: Array) -> Any:
        """True where xy (..., 2) lies inside [-0.5, W - 0.5] x [-0.5, H - 0.5] (numpy or torch)."""
        t, back = _as_array(xy, "xy", 2)
        x, y = t[..., 0], t[..., 1]
        return back((x >= -0.5) & (x <= self.width - 0.5) & (y >= -0.5) & (y <= self.height - 0.5))

    # -------------------------------------------------------------------------------- per pixel

    def pixel_rays(self, *, dtype: torch.dtype = torch.float64, device: Any = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Unit rays (H, W, 3) of every pixel centre and valid (H, W) (= ``valid_mask``), torch.

        Convention: pixel (column i, row j) at (i, j); rays invalid for the model are (0, 0, 1); the
        rays of pixels outside ``mask`` are kept, their valid is False.
        """
        ys = torch.arange(self.height, dtype=dtype, device=device)
        xs = torch.arange(self.width, dtype=dtype, device=device)
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        rays, ok = self.unproject(torch.stack((gx, gy), dim=-1))
        if self.mask is not None:
            ok = ok & torch.from_numpy(np.array(self.mask)).to(ok.device)
        return rays, ok

    @cached_property
    def _geometry_cell(self) -> dict[str, Any]:
        """Holds ``_model_geometry`` once computed; ``with_mask`` / ``with_max_angle`` copies share the cell."""
        return {}

    @property
    def _model_geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rays (H, W, 3), model-valid (H, W), off-axis angle (H, W)) of every pixel centre, float64,
        before max_angle and mask."""
        cell = self._geometry_cell
        if "geometry" not in cell:
            ys, xs = np.meshgrid(np.arange(self.height, dtype=np.float64), np.arange(self.width, dtype=np.float64), indexing="ij")
            rays, ok = _chunked(self._solve, np.stack((xs, ys), axis=-1))
            cell["geometry"] = (rays, ok, _off_axis(rays))
        return cell["geometry"]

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
        sx, sy = _real(sx, "sx"), _real(sy, "sy")
        size = []
        for name, s, n in (("sx", sx, self.width), ("sy", sy, self.height)):
            if s <= 0:
                raise ValueError(f"{name} must be a scale factor > 0, got {s!r}")
            if abs(s * n - round(s * n)) > 1e-6 * max(1.0, s * n) or round(s * n) < 1:
                raise ValueError(f"{name} * {n} = {s * n!r} must be a positive integer image size (an exact resize)")
            size.append(int(round(s * n)))
        W, H = size
        mask = None
        if self.mask is not None:
            rows = np.minimum(((np.arange(H) + 0.5) * self.height / H).astype(np.int64), self.height - 1)
            cols = np.minimum(((np.arange(W) + 0.5) * self.width / W).astype(np.int64), self.width - 1)
            mask = self.mask[rows[:, None], cols[None, :]]
        return self._replace(width=W, height=H, mask=mask, **self._scaled_params(W / self.width, H / self.height))

    def cropped(self, x0: int, y0: int, width: int, height: int) -> Camera:
        """The camera of the crop of that size whose top-left pixel is image pixel (x0, y0).

        Convention: c' = c - (x0, y0); an equirectangular camera becomes the window of the crop. The crop
        must lie inside the image.
        """
        for name, v in (("x0", x0), ("y0", y0)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{name} must be a non-negative int pixel offset, got {v!r}")
        width, height = _positive_int(width, "width"), _positive_int(height, "height")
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
        camera.__dict__["_geometry_cell"] = self._geometry_cell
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

    def _dict_params(self) -> dict[str, float]:
        return {name: getattr(self, name) for name in self._params}


# ------------------------------------------------------------------------------------------------ models


@dataclass(frozen=True, eq=False)
class Pinhole(Camera):
    """Pinhole camera: pixel = (fx X / Z + cx, fy Y / Z + cy).

    Convention: pixel centres at integer coordinates; valid rays have Z > 0; max_angle defaults to just
    under 90 degrees (``PINHOLE_MAX_ANGLE``).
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
        H, W = _image_size(image_size, "image_size")
        return cls(intr.fx, intr.fy, intr.cx, intr.cy, W, H)

    def numpy(self) -> np.ndarray:
        """K (3, 3) float64."""
        return self.pinhole_K()

    @property
    def is_pinhole(self) -> bool:
        return True

    def _project_points(self, X: Array) -> tuple[Array, Array]:
        Z = X[..., 2]
        m = X[..., :2] / Z[..., None]
        return self._to_pixels(m), Z > 0

    def _to_pixels(self, m: Array) -> Array:
        return _ops(m).stack((self.fx * m[..., 0] + self.cx, self.fy * m[..., 1] + self.cy))

    def _from_pixels(self, xy: Array) -> Array:
        return _ops(xy).stack(((xy[..., 0] - self.cx) / self.fx, (xy[..., 1] - self.cy) / self.fy))

    def _unproject_pixels(self, xy: Array) -> tuple[Array, Array]:
        return _homogeneous_rays(self._from_pixels(xy)), _ops(xy).trues(xy[..., 0])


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

    _to_pixels = Pinhole._to_pixels
    _from_pixels = Pinhole._from_pixels

    @property
    def _k(self) -> tuple[float, ...]:
        return (self.k1, self.k2, self.k3, self.k4, self.k5, self.k6)

    @property
    def _p(self) -> tuple[float, float]:
        return (self.p1, self.p2)

    @cached_property
    def _r_limit(self) -> float:
        """Monotonic radius of the radial distortion (undistorted normalised radius; inf if none)."""
        return _radial_limit(self._k)

    @property
    def fold_angle(self) -> float:
        """Off-axis angle (radians) where the distortion stops being monotonic; pi / 2 when it never does."""
        return math.atan(self._r_limit) if math.isfinite(self._r_limit) else math.pi / 2

    @property
    def is_pinhole(self) -> bool:
        return all(getattr(self, name) == 0 for name in self._params[4:])

    def _check_fold(self) -> None:
        if self.max_angle <= self.fold_angle:
            return
        if self.mask is not None:
            rows, cols = np.nonzero(self.mask)
        else:
            rows, cols = _border_pixels(self.height, self.width)
        _, ok = _chunked(self._solve, np.stack((cols, rows), axis=-1).astype(np.float64))
        if not bool(ok.all()):
            raise ValueError(
                f"OpenCV distortion (k1..k6={self._k}) folds at {math.degrees(self.fold_angle):.2f} deg off axis, inside "
                f"the {self.width}x{self.height} image; pass max_angle <= {self.fold_angle:.6f} rad or a mask that "
                "excludes the pixels beyond it"
            )

    def _project_points(self, X: Array) -> tuple[Array, Array]:
        Z = X[..., 2]
        m = X[..., :2] / Z[..., None]
        ok = (Z > 0) & (_ops(X).norm(m) <= self._r_limit)
        return self._to_pixels(_distort(m, self._k, self._p)), ok

    def _unproject_pixels(self, xy: Array) -> tuple[Array, Array]:
        m = _undistort(self._from_pixels(xy), self._k, self._p, self._r_limit)
        return _homogeneous_rays(m), _ops(m).norm(m) <= self._r_limit

    def _flipped_params(self) -> dict[str, float]:
        return {"cx": self.width - 1 - self.cx, "p2": -self.p2}


@dataclass(frozen=True, eq=False)
class Fisheye(Camera):
    """Kannala-Brandt fisheye (COLMAP OPENCV_FISHEYE, cv2.fisheye), valid beyond 90 degrees.

    Convention: theta = atan2(sqrt(X^2 + Y^2), Z), theta_d = theta (1 + k1 theta^2 + k2 theta^4 +
    k3 theta^6 + k4 theta^8), pixel = (fx theta_d X / r, fy theta_d Y / r) + (cx, cy), r = sqrt(X^2 + Y^2)
    (the principal point on the axis). Valid while theta_d grows with theta; max_angle defaults to that
    monotonic limit (at most pi). No skew (``alpha``).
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

    _to_pixels = Pinhole._to_pixels
    _from_pixels = Pinhole._from_pixels

    @property
    def _k(self) -> tuple[float, ...]:
        return (self.k1, self.k2, self.k3, self.k4)

    @cached_property
    def fold_angle(self) -> float:
        """Off-axis angle (radians) up to which theta_d increases (pi when it does all the way)."""
        return min(_monotonic_limit(lambda t: _kb_slope(t, self._k), _ANGLE_SWEEP), math.pi)

    def _default_max_angle(self) -> float:
        return self.fold_angle

    def _project_points(self, X: Array) -> tuple[Array, Array]:
        xp = _ops(X)
        r2 = X[..., 0] * X[..., 0] + X[..., 1] * X[..., 1]
        off = r2 > 0
        r = xp.sqrt(xp.where(off, r2, r2 * 0 + 1))
        theta = xp.atan2(xp.where(off, r, r * 0), X[..., 2])
        # on the axis theta_d / r tends to 1 / Z (finite values and gradients there)
        scale = xp.where(off, _kb_theta_d(theta, self._k) / r, 1 / X[..., 2])
        return self._to_pixels(X[..., :2] * scale[..., None]), theta <= self.fold_angle

    def _unproject_pixels(self, xy: Array) -> tuple[Array, Array]:
        xp = _ops(xy)
        md = self._from_pixels(xy)
        theta_d = xp.norm(md)
        k, limit = self._k, self.fold_angle

        def step(theta: tuple[Array, ...], goal: tuple[Array, ...]) -> tuple[Array, ...]:
            (t,) = theta
            delta = xp.nan0((_kb_theta_d(t, k) - goal[0]) / _kb_slope(t, k))
            return (xp.clip(t - delta, lo=0.0, hi=limit),)

        flat = theta_d.reshape(-1)
        (theta,) = _newton(step, (xp.clip(flat, hi=limit),), (flat,))
        theta = theta.reshape(theta_d.shape)
        direction = md / xp.where(theta_d > 0, theta_d, theta_d * 0 + 1)[..., None]
        rays = xp.cat((direction * xp.sin(theta)[..., None], xp.cos(theta)[..., None]))
        return rays, theta <= limit


@dataclass(frozen=True, eq=False)
class Mei(Camera):
    """Unified omnidirectional camera (MEI; cv2.omnidir, KITTI-360 image_02/03.yaml).

    Convention: m = (X, Y) / (Z + xi ||X||), then radial 1 + k1 r^2 + k2 r^4 and tangential p1, p2 as
    OpenCV, then fx, fy, cx, cy. Valid rays: Z + xi ||X|| > 0, before the fold theta = arccos(-1 / xi)
    (xi > 1) and inside the monotonic radius of the distortion; max_angle defaults to that limit.
    Unprojection: undistort m (2-D Newton), then lambda = (xi + sqrt(1 + (1 - xi^2) r^2)) / (1 + r^2),
    ray = (lambda m, lambda - xi), which needs 1 + (1 - xi^2) r^2 >= 0.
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

    _to_pixels = Pinhole._to_pixels
    _from_pixels = Pinhole._from_pixels
    _flipped_params = OpenCV._flipped_params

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
        return _radial_limit(self._k)

    @cached_property
    def fold_angle(self) -> float:
        """Off-axis angle (radians) of the first fold: the projection's (arccos(-1 / xi) for xi > 1, else
        where Z + xi ||X|| reaches 0) or the distortion's monotonic radius, whichever comes first."""
        xi = self.xi
        geometric = math.acos(-1.0 / xi) if xi > 1 else math.acos(-xi)
        r = self._r_limit
        if not math.isfinite(r) or 1 + (1 - xi * xi) * r * r < 0:
            return geometric
        lam = (xi + math.sqrt(1 + (1 - xi * xi) * r * r)) / (1 + r * r)
        return min(geometric, math.acos(min(1.0, lam - xi)))

    def _default_max_angle(self) -> float:
        return self.fold_angle

    def _pinhole_params(self) -> tuple[float, float, float, float]:
        return self.fx / (1 + self.xi), self.fy / (1 + self.xi), self.cx, self.cy

    def _project_points(self, X: Array) -> tuple[Array, Array]:
        denominator = X[..., 2] + self.xi * _ops(X).norm(X)
        m = X[..., :2] / denominator[..., None]
        ok = (denominator > 0) & (_off_axis(X) <= self.fold_angle)
        return self._to_pixels(_distort(m, self._k, self._p)), ok

    def _unproject_pixels(self, xy: Array) -> tuple[Array, Array]:
        xp = _ops(xy)
        m = _undistort(self._from_pixels(xy), self._k, self._p, self._r_limit)
        r2 = m[..., 0] * m[..., 0] + m[..., 1] * m[..., 1]
        discriminant = 1 + (1 - self.xi * self.xi) * r2
        lam = (self.xi + xp.sqrt(xp.clip(discriminant, lo=0.0))) / (1 + r2)
        rays = xp.cat((m * lam[..., None], (lam - self.xi)[..., None]))
        ok = (discriminant >= 0) & (_off_axis(rays) <= self.fold_angle)
        return rays, ok


@dataclass(frozen=True, eq=False)
class Equirectangular(Camera):
    """Equirectangular panorama, or a window (lon_min..lon_max, lat_min..lat_max radians) of one.

    Convention: lon = atan2(X, Z), lat = asin(-Y / ||X||) (up positive); x = (lon - lon_min) /
    (lon_max - lon_min) W - 0.5, y = (lat_max - lat) / (lat_max - lat_min) H - 0.5, which is
    x = (lon / 2pi + 0.5) W - 0.5, y = (0.5 - lat / pi) H - 0.5 for the full sphere (straight ahead at
    the image centre). Longitudes are taken within pi of the window's centre. max_angle defaults to pi.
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

    def _project_points(self, X: Array) -> tuple[Array, Array]:
        xp = _ops(X)
        lon = xp.atan2(X[..., 0], X[..., 2])
        lon = self._lon_centre + xp.remainder(lon - self._lon_centre + math.pi, 2 * math.pi) - math.pi
        lat = xp.atan2(-X[..., 1], xp.hypot(X[..., 0], X[..., 2]))
        x = (lon - self.lon_min) / (self.lon_max - self.lon_min) * self.width - 0.5
        y = (self.lat_max - lat) / (self.lat_max - self.lat_min) * self.height - 0.5
        return xp.stack((x, y)), xp.trues(x)

    def _unproject_pixels(self, xy: Array) -> tuple[Array, Array]:
        xp = _ops(xy)
        lon = self.lon_min + (xy[..., 0] + 0.5) / self.width * (self.lon_max - self.lon_min)
        lat = self.lat_max - (xy[..., 1] + 0.5) / self.height * (self.lat_max - self.lat_min)
        ok = (abs(lat) <= math.pi / 2) & (abs(lon - self._lon_centre) <= math.pi)
        c = xp.cos(lat)
        return xp.stack((c * xp.sin(lon), -xp.sin(lat), c * xp.cos(lon))), ok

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


CAMERA_MODELS: dict[str, type[Camera]] = {
    cls.model: cls for cls in (Pinhole, OpenCV, Fisheye, Mei, Equirectangular)
}


# ------------------------------------------------------------------------------------------------ construction


def _border_pixels(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the pixel centres on the image border."""
    cols = np.arange(width)
    rows = np.arange(height)
    r = np.concatenate([np.zeros(width, int), np.full(width, height - 1), rows, rows])
    c = np.concatenate([cols, cols, np.zeros(height, int), np.full(height, width - 1)])
    return r, c


def _image_size(size: Any, name: str) -> tuple[int, int]:
    try:
        H, W = size
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be (H, W), two positive ints, got {size!r}") from None
    return _positive_int(H, f"{name}[0] (H)"), _positive_int(W, f"{name}[1] (W)")


def _dict_fields(cls: type[Camera]) -> tuple[set[str], set[str]]:
    """(required, optional) keys of a camera dict of that model."""
    if cls is Equirectangular:
        return {"width", "height"}, {f"{n}_deg" for n in cls._params} | {"max_angle_deg"}
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in ("mask", "max_angle")}
    required = {n for n, f in fields.items() if f.default is dataclasses.MISSING}
    return required, (set(fields) - required) | {"max_angle_deg"}


def camera_from_dict(d: Mapping[str, Any]) -> Camera:
    """The camera of a dict {"model": name, "width", "height", parameters..., "max_angle_deg"?}.

    Convention: parameters named as the model's fields (pixels; distortion coefficients default to 0);
    angles in degrees: ``max_angle_deg`` and, for equirectangular, ``lon_min_deg``, ``lon_max_deg``,
    ``lat_min_deg``, ``lat_max_deg``. Reads the camera blocks of the data manifests. A mask is not a
    key (masks come from files). Unknown model or key, missing or non-finite parameter, fx <= 0 ->
    ValueError naming it.
    """
    if not isinstance(d, Mapping):
        raise TypeError(f"camera dict must be a mapping with a 'model' key, got {type(d).__name__}")
    model = d.get("model")
    if model not in CAMERA_MODELS:
        raise ValueError(f"camera dict 'model' must be one of {', '.join(CAMERA_MODELS)}, got {model!r}")
    cls = CAMERA_MODELS[model]
    required, optional = _dict_fields(cls)
    unknown = sorted(set(d) - required - optional - {"model"})
    if model == "opencv_fisheye" and "alpha" in unknown:
        raise ValueError("camera dict key 'alpha' (skew) is not supported by model 'opencv_fisheye'; it must be absent")
    if unknown:
        raise ValueError(
            f"camera dict for model {model!r} has unknown key(s) {unknown}; expected keys: "
            f"{sorted(required)} and optionally {sorted(optional)}"
        )
    missing = sorted(required - set(d))
    if missing:
        raise ValueError(f"camera dict for model {model!r} is missing {missing} (finite numbers; width, height ints)")
    kwargs: dict[str, Any] = {}
    for key, value in d.items():
        if key == "model":
            continue
        if key.endswith("_deg"):
            kwargs[key[: -len("_deg")]] = math.radians(_real(value, f"camera dict {key!r}"))
        else:
            kwargs[key] = value
    return cls(**kwargs)


def as_camera(camera_or_K: Any, image_size: Optional[tuple[int, int]] = None, name: str = "camera") -> Camera:
    """A Camera from a Camera, a dict (``camera_from_dict``) or a 3x3 K / Intrinsics / tensor (-> Pinhole).

    Convention: image_size is (H, W); a K needs it; a camera or dict must match it when it is given.
    """
    size = None if image_size is None else _image_size(image_size, "image_size")
    if isinstance(camera_or_K, Camera):
        camera = camera_or_K
    elif isinstance(camera_or_K, Mapping):
        camera = camera_from_dict(camera_or_K)
    elif isinstance(camera_or_K, (Intrinsics, np.ndarray, torch.Tensor, list, tuple)):
        if size is None:
            raise ValueError(f"{name}: a 3x3 K or Intrinsics needs image_size=(H, W) to become a camera")
        return Pinhole.from_matrix(camera_or_K, size)
    else:
        raise TypeError(f"{name} must be a Camera, a camera dict or a 3x3 K, got {type(camera_or_K).__name__}")
    if size is not None and camera.image_size != size:
        raise ValueError(f"{name} is for images of (H, W) = {camera.image_size}, but image_size is {size}")
    return camera
