"""Camera models beyond pinhole: pixels to unit rays and back (docs/conventions.md "Any camera").

Five models share one interface (:class:`Camera`): :class:`Pinhole`, :class:`OpenCV` (radial-tangential,
``cv2.projectPoints``), :class:`Fisheye` (Kannala-Brandt, ``cv2.fisheye``), :class:`Mei` (unified
omnidirectional, ``cv2.omnidir``, KITTI-360 image_02/03) and :class:`Equirectangular` (panoramas and
windows of them). ``camera_from_dict`` reads the camera blocks of the data manifests, ``as_camera``
turns a K, an :class:`~patchwrap.cameras.intrinsics.Intrinsics`, a dict or a camera into a camera.

Convention (every camera here): pixel centres at integer coordinates, an image of width W spans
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
import hashlib
import math
from collections.abc import Callable, Hashable, Mapping
from dataclasses import KW_ONLY, dataclass
from functools import cached_property
from types import SimpleNamespace
from typing import Any, ClassVar, NamedTuple, Optional, Union

import numpy as np
import torch

from .intrinsics import Intrinsics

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
    "camera_cache_key",
]

#: Default max_angle of Pinhole and OpenCV cameras: just under 90 degrees (their rays need Z > 0).
PINHOLE_MAX_ANGLE = math.pi / 2 - 1e-9

_NEWTON_ITERATIONS = 40
_CPU_CHUNK = 1 << 13
_GPU_CHUNK = 1 << 22
#: Fast path of the iterative unprojections: Newton iterations from the table start (radial-tangential,
#: Kannala-Brandt) and from the interpolated coarse-grid start (whole images, radial-tangential), nodes
#: of the start tables, the coarse grid's step (pixels), the step (relative to max(1, |m|)) under which a
#: fast-path result counts as settled (float64, float32), and the share of the tolerance a fast-path
#: result must meet to be kept (float64; float32 keeps its tolerance).
_TABLE_ITERATIONS = 3
_KB_ITERATIONS = 2
_GRID_ITERATIONS = 2
_TABLE_NODES = 4096
_GRID_STEP = 16
_SETTLED = (1e-7, 1e-4)
_STRICT = 1e-3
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
    floor=np.floor,
    to_index=lambda x: x.astype(np.intp),
    take=lambda table, i: np.take(table, i),
    put=lambda a, i, b: _np_put(a, i, b),
    table=lambda values, like: np.asarray(values, dtype=like.dtype),
    stack_out=lambda arrays: np.stack(arrays, axis=-1),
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
    floor=torch.floor,
    to_index=lambda x: x.long(),
    take=lambda table, i: table[i],
    put=lambda a, i, b: a.index_put((i,), b),
    table=lambda values, like: torch.as_tensor(values, dtype=like.dtype, device=like.device),
    stack_out=lambda arrays: torch.stack(arrays, dim=-1),
)


def _np_put(a: np.ndarray, i: np.ndarray, b: np.ndarray) -> np.ndarray:
    a[i] = b
    return a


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


def _chunked(fn: Callable[[Array], tuple[Any, ...]], a: Array) -> tuple[Array, ...]:
    """fn applied to a (..., C) in chunks of points (all its work is per point): on the CPU, chunks
    that fit the cache are several times faster than whole-image temporaries. Numpy warnings are off.

    Convention: fn takes a flat chunk (n, C) and returns a tuple of outputs, each an array (n,) or a
    tuple of component arrays (n,) that make an (n, len) output (components avoid the slow numpy
    reductions and broadcasts over a short last axis).
    """
    flat = a.reshape(-1, a.shape[-1])
    n = flat.shape[0]
    xp = _ops(a)
    chunk = _GPU_CHUNK if isinstance(a, torch.Tensor) and a.device.type != "cpu" else _CPU_CHUNK
    outs: list[Any] = []
    with np.errstate(all="ignore"):
        if n <= chunk:
            outs = [xp.stack_out(o) if isinstance(o, tuple) else o for o in fn(flat)]
        elif xp is _NUMPY:
            for i in range(0, n, chunk):
                parts = fn(flat[i : i + chunk])
                if i == 0:
                    outs = [
                        np.empty((n, len(o)), o[0].dtype) if isinstance(o, tuple) else np.empty((n,) + o.shape[1:], o.dtype)
                        for o in parts
                    ]
                for o, part in zip(outs, parts):
                    if isinstance(part, tuple):
                        for c, comp in enumerate(part):
                            o[i : i + chunk, c] = comp
                    else:
                        o[i : i + chunk] = part
        else:
            for i in range(0, n, chunk):
                parts = [xp.stack_out(o) if isinstance(o, tuple) else o for o in fn(flat[i : i + chunk])]
                if i == 0:
                    outs = [xp.empty(o, n) for o in parts]
                for o, part in zip(outs, parts):
                    o[i : i + chunk] = part
    return tuple(o.reshape(a.shape[:-1] + o.shape[1:]) for o in outs)


def _tolerance(xy: Array) -> float:
    """Re-projection error (pixels) below which an iterative unprojection counts as converged."""
    return 1e-6 if _ops(xy).is_double(xy) else 1e-3


def _homogeneous(mx: Array, my: Array) -> tuple[Array, Array, Array]:
    """Components of the unit rays along (m_x, m_y, 1)."""
    n = _ops(mx).sqrt(mx * mx + my * my + 1)
    return mx / n, my / n, 1 / n


class _Table(NamedTuple):
    """Values of a function at nodes t = i / inv_step (i = 0 .. N-1) and the slopes values[i+1] - values[i]
    (0 after the last node: beyond the table the last value holds)."""

    inv_step: float
    values: np.ndarray
    slopes: np.ndarray


def _lookup(t: Array, table: _Table) -> Array:
    """Linear interpolation of table at t >= 0 (the last value beyond it, and for NaN)."""
    xp = _ops(t)
    s = t * table.inv_step
    top = float(table.values.shape[0] - 1)
    s = xp.where(s < top, s, top)
    f = xp.floor(s)
    i = xp.to_index(f)
    return xp.take(xp.table(table.values, t), i) + (s - f) * xp.take(xp.table(table.slopes, t), i)


def _inverse_table(forward: Callable[[np.ndarray], np.ndarray], slope: Callable[[np.ndarray], np.ndarray],
                   x_top: float, y_top: float, squared: bool) -> _Table:
    """Table of the inverse x(y) of forward, increasing on [0, x_top] from forward(0) = 0, at nodes uniform in
    y over [0, y_top] (or in y^2 over [0, y_top^2] with squared, then of the ratio x / y, 1 / slope(0) at 0).

    Convention: a start for Newton's method, not a solution: np.interp of a sweep, polished by a few
    Newton steps kept inside [0, x_top].
    """
    with np.errstate(all="ignore"):
        sweep = np.linspace(0.0, x_top, 20001)
        ys = np.maximum.accumulate(np.nan_to_num(forward(sweep), nan=0.0))
        nodes = np.linspace(0.0, y_top * y_top if squared else y_top, _TABLE_NODES)
        y = np.sqrt(nodes) if squared else nodes
        x = np.interp(y, ys, sweep)
        for _ in range(4):
            x = np.clip(x - np.nan_to_num((forward(x) - y) / slope(x), nan=0.0, posinf=0.0, neginf=0.0), 0.0, x_top)
        if squared:
            x = np.where(y > 0, x / np.where(y > 0, y, 1.0), 1.0 / float(slope(np.array(0.0))))
    values = np.ascontiguousarray(x, dtype=np.float64)
    slopes = np.append(np.diff(values), 0.0)
    return _Table(float((_TABLE_NODES - 1) / nodes[-1]) if nodes[-1] > 0 else 0.0, values, slopes)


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
        positive = np.broadcast_to(np.asarray(derivative(sweep) > 0), sweep.shape)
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


def _horner(t: Any, coeffs: tuple[float, ...]) -> Any:
    """c0 + t (c1 + t (c2 + ...)), trailing zero coefficients left out (the same value, fewer passes)."""
    cs = list(coeffs)
    while len(cs) > 1 and cs[-1] == 0:
        cs.pop()
    acc = cs[-1]
    for c in reversed(cs[:-1]):
        acc = c + t * acc
    return acc


def _radial(r2: Any, k: tuple[float, ...]) -> tuple[Any, Any]:
    """(1 + k1 r2 + k2 r2^2 + k3 r2^3) / (1 + k4 r2 + k5 r2^2 + k6 r2^3) and its derivative in r2.

    Plain arithmetic: works on floats, numpy arrays and torch tensors alike (a float where every term
    it needs is 0). Without k4..k6 the quotient is the numerator alone.
    """
    k1, k2, k3, k4, k5, k6 = k
    if k4 == 0 and k5 == 0 and k6 == 0:
        return _horner(r2, (1, k1, k2, k3)), _horner(r2, (k1, 2 * k2, 3 * k3))
    num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    dnum = k1 + r2 * (2 * k2 + r2 * 3 * k3)
    dden = k4 + r2 * (2 * k5 + r2 * 3 * k6)
    return num / den, (dnum * den - num * dden) / (den * den)


def _radial_value(r2: Any, k: tuple[float, ...]) -> Any:
    """R(r2) of ``_radial`` without its derivative."""
    k1, k2, k3, k4, k5, k6 = k
    if k4 == 0 and k5 == 0 and k6 == 0:
        return _horner(r2, (1, k1, k2, k3))
    return (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))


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
    xd, yd = _distort_plain(m[..., 0], m[..., 1], k, p)
    return _ops(m).stack((xd, yd))


def _distort_plain(x: Array, y: Array, k: tuple[float, ...], p: tuple[float, float]) -> tuple[Array, Array]:
    """(xd, yd) of ``_distort_xy`` without the Jacobian."""
    p1, p2 = p
    xx, yy = x * x, y * y
    r2 = xx + yy
    R = _radial_value(r2, k)
    if p1 == 0 and p2 == 0:
        return x * R, y * R
    xy = x * y
    return x * R + 2 * p1 * xy + p2 * (r2 + 2 * xx), y * R + p1 * (r2 + 2 * yy) + 2 * p2 * xy


def _distort_xy(x: Array, y: Array, k: tuple[float, ...], p: tuple[float, float]) -> tuple[Array, ...]:
    """(xd, yd, dxd/dx, dxd/dy, dyd/dx, dyd/dy) of the radial-tangential distortion at (x, y).

    Convention: xd = x R + 2 p1 x y + p2 (r^2 + 2 x^2), yd = y R + p1 (r^2 + 2 y^2) + 2 p2 x y with
    R = R(r^2) of ``_radial``.
    """
    p1, p2 = p
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    R, dR = _radial(r2, k)
    t = 2 * dR
    if p1 == 0 and p2 == 0:
        cross = xy * t
        return x * R, y * R, R + xx * t, cross, cross, R + yy * t
    xd = x * R + 2 * p1 * xy + p2 * (r2 + 2 * xx)
    yd = y * R + p1 * (r2 + 2 * yy) + 2 * p2 * xy
    cross = xy * t + 2 * p1 * x + 2 * p2 * y
    return xd, yd, R + xx * t + 2 * p1 * y + 6 * p2 * x, cross, cross, R + yy * t + 6 * p1 * y + 2 * p2 * x


def _rt_newton(x: Array, y: Array, gx: Array, gy: Array, k: tuple[float, ...], p: tuple[float, float],
               iterations: int) -> tuple[Array, Array, Array, Array]:
    """(x, y, last step x, last step y) after that many plain Newton iterations on _distort(x, y) = (gx, gy).

    Convention: no safeguards (a singular Jacobian gives inf or NaN): the caller judges the result by
    its re-projection error.
    """
    dx = dy = x * 0
    for _ in range(iterations):
        xd, yd, a, b, c, d = _distort_xy(x, y, k, p)
        ex, ey = xd - gx, yd - gy
        inv = 1 / (a * d - b * c)
        dx = (d * ex - b * ey) * inv
        dy = (a * ey - c * ex) * inv
        x, y = x - dx, y - dy
    return x, y, dx, dy


def _rt_table(k: tuple[float, ...], p: tuple[float, float], r_limit: float, rd_image: float) -> tuple[_Table, float]:
    """Start table of the radial-tangential undistortion (ratio r_u / r_d of the radial part alone, nodes
    uniform in r_d^2) and the distorted radius beyond which no point of the monotonic disc lands.

    Convention: the table reaches 2 rd_image (the image corners' distorted radius) or the distortion of
    the monotonic radius, whichever is smaller; the bound is inf without a monotonic limit, else
    g(r_limit) + 4 (|p1| + |p2|) r_limit^2 (the tangential terms are at most that long there).
    """

    def g(r: np.ndarray) -> np.ndarray:
        return r * _radial_value(r * r, k)

    def slope(r: np.ndarray) -> np.ndarray:
        R, dR = _radial(r * r, k)
        return R + 2 * r * r * dR

    cap = max(2.0 * rd_image, 1e-6)
    with np.errstate(all="ignore"):
        if math.isfinite(r_limit) and float(g(np.array(r_limit))) <= cap:
            x_top = r_limit
            y_top = float(g(np.array(r_limit)))
        else:
            hi = min(cap, r_limit)
            while float(g(np.array(hi))) < cap and hi < r_limit and hi < 1e12:
                hi = min(2.0 * hi, r_limit)
            lo = 0.0
            for _ in range(100):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if float(g(np.array(mid))) < cap else (lo, mid)
            x_top, y_top = hi, float(g(np.array(hi)))
        bound = math.inf
        if math.isfinite(r_limit):
            bound = float(g(np.array(r_limit))) + 4 * (abs(p[0]) + abs(p[1])) * r_limit * r_limit
    return _inverse_table(g, slope, x_top, y_top, squared=True), bound


def _corner_radius(camera: Any) -> float:
    """Largest normalised distance ((x - cx) / fx, (y - cy) / fy) of the image rectangle's corners."""
    return max(
        math.hypot((x - camera.cx) / camera.fx, (y - camera.cy) / camera.fy)
        for x in (-0.5, camera.width - 0.5)
        for y in (-0.5, camera.height - 0.5)
    )


def _rt_start(mdx: Array, mdy: Array, table: _Table) -> tuple[Array, Array]:
    """Start of the radial-tangential undistortion: md scaled by the radial inverse's ratio r_u / r_d."""
    q = _lookup(mdx * mdx + mdy * mdy, table)
    return mdx * q, mdy * q


def _rt_fast(camera: Any, mdx: Array, mdy: Array, start: Optional[tuple[Array, Array]]) -> tuple[Array, ...]:
    """Fast path of the radial-tangential undistortion of md (OpenCV, Mei): (mx, my, last steps x, y)."""
    if start is None:
        sx, sy = _rt_start(mdx, mdy, camera._start_table[0])
        return _rt_newton(sx, sy, mdx, mdy, camera._k, camera._p, _TABLE_ITERATIONS)
    return _rt_newton(start[0], start[1], mdx, mdy, camera._k, camera._p, _GRID_ITERATIONS)


def _rt_hopeless(camera: Any, mdx: Array, mdy: Array) -> Optional[Callable[[Array], Array]]:
    """None, or hopeless(idx): True where the distorted point lies farther out than any point of the
    monotonic disc distorts to (plus twice the tolerance): no valid solution exists there."""
    bound = camera._start_table[1]
    if not math.isfinite(bound):
        return None
    bound += 2 * _tolerance(mdx) / min(camera.fx, camera.fy)
    bound2 = bound * bound
    return lambda idx: mdx[idx] * mdx[idx] + mdy[idx] * mdy[idx] > bound2


def _rt_solution(camera: Any, mdx: np.ndarray, mdy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted points m of flat float64 md (OpenCV, Mei) solved to convergence; md where none is found."""
    k, p = camera._k, camera._p

    def bad(mx: np.ndarray, my: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        xd, yd = _distort_plain(mx, my, k, p)
        return ~(np.abs(xd - gx) + np.abs(yd - gy) <= 1e-12)

    sx, sy = _rt_start(mdx, mdy, camera._start_table[0])
    mx, my, _, _ = _rt_newton(sx, sy, mdx, mdy, k, p, _TABLE_ITERATIONS)
    i = np.flatnonzero(bad(mx, my, mdx, mdy))
    if i.size:
        m = _undistort(np.stack((mdx[i], mdy[i]), axis=-1), k, p, camera._r_limit)
        mx[i], my[i] = m[:, 0], m[:, 1]
        j = i[bad(mx[i], my[i], mdx[i], mdy[i])]
        mx[j], my[j] = mdx[j], mdy[j]
    return mx, my


def _rt_grid_starts(camera: Any) -> Optional[Callable[[int, int], tuple[np.ndarray, np.ndarray]]]:
    """Fast-path starts of every pixel of the image (OpenCV, Mei): the undistorted points solved on a grid
    of every ``_GRID_STEP``-th pixel (and the last row and column), bilinearly interpolated; None for
    images too small to gain from it.

    Convention: starts(r0, r1) gives the (x, y) starts of the pixels of rows r0..r1-1, row-major.
    """
    H, W, step = camera.height, camera.width, _GRID_STEP
    if H < 2 * step or W < 2 * step:
        return None
    xc = np.unique(np.append(np.arange(0, W, step), W - 1)).astype(np.float64)
    yc = np.unique(np.append(np.arange(0, H, step), H - 1)).astype(np.float64)
    gx, gy = np.meshgrid(xc, yc)
    mx, my = _rt_solution(camera, ((gx - camera.cx) / camera.fx).ravel(), ((gy - camera.cy) / camera.fy).ravel())
    xs, ys = np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64)
    ix = np.minimum(np.searchsorted(xc, xs, side="right") - 1, len(xc) - 2)
    tx = (xs - xc[ix]) / (xc[ix + 1] - xc[ix])
    # along x for every coarse row once (values and differences to the next coarse row), along y per block
    rows = []
    for m in (mx.reshape(len(yc), len(xc)), my.reshape(len(yc), len(xc))):
        h = m[:, ix] + tx * (m[:, ix + 1] - m[:, ix])
        rows.append((h, np.diff(h, axis=0)))
    iy = np.minimum(np.searchsorted(yc, ys, side="right") - 1, len(yc) - 2)
    ty = ((ys - yc[iy]) / (yc[iy + 1] - yc[iy]))[:, None]

    def starts(r0: int, r1: int) -> tuple[np.ndarray, np.ndarray]:
        out = (np.empty((r1 - r0, W)), np.empty((r1 - r0, W)))
        b = r0
        while b < r1:
            j = iy[b]
            e = b + 1
            while e < r1 and iy[e] == j:
                e += 1
            for (h, dh), o in zip(rows, out):
                block = o[b - r0 : e - r0]
                np.multiply(ty[b:e], dh[j], out=block)
                block += h[j]
            b = e
        return out[0].ravel(), out[1].ravel()

    return starts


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
            shrink = r_limit / xp.clip(xp.sqrt(x * x + y * y), lo=r_limit)
            x, y = x * shrink, y * shrink
        return x, y

    flat = md.reshape(-1, 2)
    target = (xp.copy(flat[:, 0]), xp.copy(flat[:, 1]))
    x, y = _newton(step, target, target)
    return xp.stack((x, y)).reshape(md.shape)


def _kb_theta_d(theta: Any, k: tuple[float, ...]) -> Any:
    """Kannala-Brandt theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)."""
    return theta * _horner(theta * theta, (1, k[0], k[1], k[2], k[3]))


def _kb_slope(theta: Any, k: tuple[float, ...]) -> Any:
    """d theta_d / d theta."""
    return _horner(theta * theta, (1, 3 * k[0], 5 * k[1], 7 * k[2], 9 * k[3]))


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

    def _project_points(self, X: Array) -> tuple[Array, Array]:
        """Pixels (..., 2) and model validity of points X (..., 3) (finite, norm > 0); no max_angle."""
        xp = _ops(X)
        x, y, z = X[..., 0], X[..., 1], X[..., 2]
        u, v, ok = self._project_xyz(x, y, z, xp.atan2(xp.sqrt(x * x + y * y), z))
        return xp.stack((u, v)), ok

    def _unproject_pixels(self, xy: Array) -> tuple[Array, Array]:
        """Rays (..., 3) and model validity of finite pixels xy (..., 2) by the robust solve, before the
        re-projection check (see ``_solve``)."""
        x, y, z, ok, _ = self._unproject_uv(xy[..., 0], xy[..., 1], robust=True)
        return _ops(xy).stack((x, y, z)), ok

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

    def _project_checked(self, X: Array) -> tuple[Any, Array]:
        xp = _ops(X)
        x, y, z = X[:, 0], X[:, 1], X[:, 2]
        s2 = x * x + y * y
        n2 = s2 + z * z
        usable = (n2 > 0) & (n2 < math.inf)
        if not bool(usable.all()):  # unusable points (zero, inf, NaN) become +z
            x, y, z, s2 = xp.where(usable, x, 0.0), xp.where(usable, y, 0.0), xp.where(usable, z, 1.0), xp.where(usable, s2, 0.0)
        if xp is _NUMPY:
            angle = np.arctan2(np.sqrt(s2), z)
        else:  # the same values, the square root kept away from 0 (finite gradients on the axis)
            off = s2 > 0
            angle = xp.atan2(xp.where(off, xp.sqrt(xp.where(off, s2, 1.0)), 0.0), z)
        u, v, ok = self._project_xyz(x, y, z, angle)
        finite = xp.isfinite(u) & xp.isfinite(v)
        if not bool(finite.all()):
            u, v = xp.where(xp.isfinite(u), u, 0.0), xp.where(xp.isfinite(v), v, 0.0)
        return (u, v), ok & usable & (angle <= self.max_angle)

    def unproject(self, xy: Array) -> tuple[Any, Any]:
        """Unit rays (..., 3) of pixels xy (..., 2), and valid (...,) bool.

        Convention: pixel centres at integer coordinates; camera frame x right, y down, z forward.
        Same type, dtype and device as xy. valid = in the model's domain, off-axis angle <= max_angle
        and, for distorted models, a Newton solution whose re-projection error is below 1e-6 px
        (float64) or 1e-3 px (float32). Invalid rays are (0, 0, 1).
        """
        t, back = _as_array(xy, "xy", 2)
        rays, ok = self._solve_flat(t.reshape(-1, 2), self.max_angle)
        return back(rays.reshape(t.shape[:-1] + (3,))), back(ok.reshape(t.shape[:-1]))

    def _solve_flat(self, xy: Array, max_angle: Optional[float] = None) -> tuple[Array, ...]:
        """(rays (n, 3), valid for the model (n,), off-axis angle (n,)) of pixels xy (..., 2), flattened; with
        max_angle, (rays, valid) where valid also needs the angle within it.

        Convention: the fast path by cache-sized chunks, then one robust pass over all the pixels it
        leaves (see ``_solve_fast``); invalid rays are (0, 0, 1) (with angle 0).
        """
        xp = _ops(xy)
        xy = xy.reshape(-1, 2)
        *out, retry = _chunked(lambda a: self._solve_chunk(a, max_angle, fast=True), xy)
        idx = xp.flatnonzero(retry)
        if idx.shape[0]:
            again = _chunked(lambda a: self._solve_chunk(a, max_angle, fast=False), xy[idx])
            out = [xp.put(a, idx, b) for a, b in zip(out, again)]
        return tuple(out)

    def _solve_chunk(self, xy: Array, max_angle: Optional[float], fast: bool) -> tuple[Any, ...]:
        """One chunk of ``_solve_flat``: the fast path (its outputs and retry) or the robust one."""
        if fast:
            x, y, z, ok, angle, retry = self._solve_fast(xy[:, 0], xy[:, 1])
        else:
            x, y, z, ok, angle = self._solve_robust(xy[:, 0], xy[:, 1])
        if max_angle is None:
            out: tuple[Any, ...] = ((x, y, z), ok, angle)
        else:
            within = angle <= max_angle  # invalid rays have angle 0
            if not bool(within.all()):
                xp = _ops(x)
                ok = ok & within
                x, y, z = xp.where(ok, x, 0.0), xp.where(ok, y, 0.0), xp.where(ok, z, 1.0)
            out = ((x, y, z), ok)
        return out + (retry,) if fast else out

    def _solve(self, xy: Array) -> tuple[Array, Array]:
        """Rays (..., 3) and model validity (no max_angle) of pixels xy (..., 2) (see ``_solve_flat``)."""
        rays, ok, _ = self._solve_flat(xy)
        return rays.reshape(xy.shape[:-1] + (3,)), ok.reshape(xy.shape[:-1])

    def _solve_fast(
        self, u: Array, v: Array, start: Optional[tuple[Array, Array]] = None
    ) -> tuple[Array, Array, Array, Array, Array, Array]:
        """(ray x, y, z, valid for the model, off-axis angle, retry) of pixels (u, v) (flat arrays) by the
        fast path; no max_angle.

        Convention: a distorted model's result must re-project to the pixel within the tolerance; the
        fast path's result is kept where it re-projects within ``_STRICT`` of it (float64; float32: the
        tolerance). retry marks the finite pixels it leaves that the model does not prove to have no valid
        solution: ``_solve_robust`` (Newton to convergence from the distorted point, checked against the
        tolerance) decides them. Invalid rays are (0, 0, 1) with angle 0.
        """
        xp = _ops(u)
        finite = xp.isfinite(u) & xp.isfinite(v)
        if not bool(finite.all()):
            cx, cy = self.principal_point
            u, v = xp.where(finite, u, cx), xp.where(finite, v, cy)
        x, y, z, ok, final = self._unproject_uv(u, v, start)
        tol = _tolerance(u)
        x, y, z, ok, angle = self._verified(u, v, x, y, z, ok & finite, tol * _STRICT if xp.is_double(u) else tol)
        retry = xp.falses(u)
        if self._iterative:
            idx = xp.flatnonzero(finite & ~ok)
            if final is not None and idx.shape[0]:
                idx = idx[~final(idx)]
            if idx.shape[0]:
                retry = xp.put(retry, idx, xp.trues(idx))
        return x, y, z, ok, angle, retry

    def _solve_robust(self, u: Array, v: Array) -> tuple[Array, Array, Array, Array, Array]:
        """(ray x, y, z, valid for the model, off-axis angle) of finite pixels (u, v) by the robust path."""
        x, y, z, ok, _ = self._unproject_uv(u, v, robust=True)
        return self._verified(u, v, x, y, z, ok, _tolerance(u))

    def _verified(
        self, u: Array, v: Array, x: Array, y: Array, z: Array, ok: Array, tol: float
    ) -> tuple[Array, Array, Array, Array, Array]:
        """(x, y, z, ok, angle) with ok also requiring finite rays that (iterative models) re-project to
        (u, v) within tol and are valid for the model; rays (0, 0, 1) and angle 0 where not ok."""
        xp = _ops(u)
        angle = xp.atan2(xp.sqrt(x * x + y * y), z)
        if self._iterative:
            # NaN or inf anywhere fails the comparison: no separate finiteness test needed
            pu, pv, valid = self._project_xyz(x, y, z, angle)
            du, dv = pu - u, pv - v
            ok = ok & valid & (xp.sqrt(du * du + dv * dv) < tol)
        else:
            ok = ok & xp.isfinite(x) & xp.isfinite(y) & xp.isfinite(z)
        if bool(ok.all()):
            return x, y, z, ok, angle
        return xp.where(ok, x, 0.0), xp.where(ok, y, 0.0), xp.where(ok, z, 1.0), ok, xp.where(ok, angle, 0.0)

    def in_image(self, xy: Array) -> Any:
        """True where xy (..., 2) lies inside [-0.5, W - 0.5] x [-0.5, H - 0.5] (numpy or torch)."""
        t, back = _as_array(xy, "xy", 2)
        x, y = t[..., 0], t[..., 1]
        return back((x >= -0.5) & (x <= self.width - 0.5) & (y >= -0.5) & (y <= self.height - 0.5))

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

    @cached_property
    def _geometry_cell(self) -> dict[str, Any]:
        """Holds ``_model_geometry`` once computed; ``with_mask`` / ``with_max_angle`` copies share the cell."""
        return {}

    @property
    def _model_geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rays (H, W, 3), model-valid (H, W), off-axis angle (H, W)) of every pixel centre, float64,
        before max_angle and mask; read-only."""
        cell = self._geometry_cell
        if "geometry" not in cell:
            cell["geometry"] = self._grid_geometry()
        return cell["geometry"]

    def _grid_geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``_model_geometry`` computed: blocks of whole rows (about a cache-sized chunk each), each pixel
        by ``_solve_fast`` (a distorted model started from its coarse-grid solution), then one robust pass
        over the pixels it leaves."""
        H, W = self.height, self.width
        rays = np.empty((H, W, 3))
        ok = np.empty((H, W), dtype=bool)
        angle = np.empty((H, W))
        retry = np.empty((H, W), dtype=bool)
        rows = max(1, min(H, _CPU_CHUNK // W))
        us = np.tile(np.arange(W, dtype=np.float64), rows)
        vs = np.repeat(np.arange(rows, dtype=np.float64), W)
        with np.errstate(all="ignore"):
            starts = self._grid_starts() if self._iterative else None
            for r0 in range(0, H, rows):
                r1 = min(H, r0 + rows)
                n = (r1 - r0) * W
                x, y, z, k, a, again = self._solve_fast(us[:n], vs[:n] + r0, None if starts is None else starts(r0, r1))
                block = (r1 - r0, W)
                for c, comp in enumerate((x, y, z)):
                    rays[r0:r1, :, c] = comp.reshape(block)
                ok[r0:r1] = k.reshape(block)
                angle[r0:r1] = a.reshape(block)
                retry[r0:r1] = again.reshape(block)
        idx = np.flatnonzero(retry)
        if idx.size:
            rows_, cols = np.divmod(idx, W)
            pixels = np.stack((cols, rows_), axis=-1).astype(np.float64)
            r, k, a = _chunked(lambda xy: self._solve_chunk(xy, None, fast=False), pixels)
            rays.reshape(-1, 3)[idx], ok.reshape(-1)[idx], angle.reshape(-1)[idx] = r, k, a
        for arr in (rays, ok, angle):
            arr.flags.writeable = False
        return rays, ok, angle

    def _grid_starts(self) -> Optional[Callable[[int, int], tuple[np.ndarray, np.ndarray]]]:
        """None, or starts(r0, r1) -> fast-path start (flat arrays) of the pixels of rows r0..r1-1."""
        return None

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

    def _project_xyz(self, x: Array, y: Array, z: Array, angle: Array) -> tuple[Array, Array, Array]:
        return self.fx * (x / z) + self.cx, self.fy * (y / z) + self.cy, z > 0

    def _to_pixels(self, m: Array) -> Array:
        return _ops(m).stack((self.fx * m[..., 0] + self.cx, self.fy * m[..., 1] + self.cy))

    def _from_pixels(self, xy: Array) -> Array:
        return _ops(xy).stack(((xy[..., 0] - self.cx) / self.fx, (xy[..., 1] - self.cy) / self.fy))

    def _unproject_uv(
        self, u: Array, v: Array, start: Optional[tuple[Array, Array]] = None, robust: bool = False
    ) -> tuple[Array, Array, Array, Array, None]:
        x, y, z = _homogeneous((u - self.cx) / self.fx, (v - self.cy) / self.fy)
        return x, y, z, _ops(u).trues(u), None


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
        _, ok = self._solve(np.stack((cols, rows), axis=-1).astype(np.float64))
        if not bool(ok.all()):
            raise ValueError(
                f"OpenCV distortion (k1..k6={self._k}) folds at {math.degrees(self.fold_angle):.2f} deg off axis, inside "
                f"the {self.width}x{self.height} image; pass max_angle <= {self.fold_angle:.6f} rad or a mask that "
                "excludes the pixels beyond it"
            )

    @cached_property
    def _start_table(self) -> tuple[_Table, float]:
        """Start table of the undistortion and the distorted radius no valid pixel exceeds (``_rt_table``)."""
        return _rt_table(self._k, self._p, self._r_limit, _corner_radius(self))

    def _project_xyz(self, x: Array, y: Array, z: Array, angle: Array) -> tuple[Array, Array, Array]:
        mx, my = x / z, y / z
        ok = z > 0
        if math.isfinite(self._r_limit):
            ok = ok & (_ops(x).sqrt(mx * mx + my * my) <= self._r_limit)
        xd, yd = _distort_plain(mx, my, self._k, self._p)
        return self.fx * xd + self.cx, self.fy * yd + self.cy, ok

    def _unproject_uv(
        self, u: Array, v: Array, start: Optional[tuple[Array, Array]] = None, robust: bool = False
    ) -> tuple[Array, Array, Array, Array, Optional[Callable[[Array], Array]]]:
        xp = _ops(u)
        mdx, mdy = (u - self.cx) / self.fx, (v - self.cy) / self.fy
        final = None
        if self.is_pinhole:
            mx, my = mdx, mdy
        elif robust:
            m = _undistort(xp.stack((mdx, mdy)), self._k, self._p, self._r_limit)
            mx, my = m[..., 0], m[..., 1]
        else:
            mx, my, _, _ = _rt_fast(self, mdx, mdy, start)
            final = _rt_hopeless(self, mdx, mdy)
        ok = xp.trues(u)
        if math.isfinite(self._r_limit):
            ok = xp.sqrt(mx * mx + my * my) <= self._r_limit
        x, y, z = _homogeneous(mx, my)
        return x, y, z, ok, final

    def _grid_starts(self) -> Optional[Callable[[int, int], tuple[np.ndarray, np.ndarray]]]:
        return None if self.is_pinhole else _rt_grid_starts(self)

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

    @cached_property
    def _theta_table(self) -> _Table:
        """Start table of theta(theta_d) over [0, theta_d(fold_angle)]."""
        k = self._k
        return _inverse_table(lambda t: _kb_theta_d(t, k), lambda t: _kb_slope(t, k), self.fold_angle,
                              self._theta_d_max, squared=False)

    @cached_property
    def _theta_d_max(self) -> float:
        """theta_d at the fold angle: no valid pixel is farther (normalised) from the principal point."""
        return float(_kb_theta_d(self.fold_angle, self._k))

    def _project_xyz(self, x: Array, y: Array, z: Array, angle: Array) -> tuple[Array, Array, Array]:
        xp = _ops(x)
        r2 = x * x + y * y
        off = r2 > 0
        r = xp.sqrt(xp.where(off, r2, 1.0))
        # theta is the off-axis angle; on the axis theta_d / r tends to 1 / Z (finite values and gradients there)
        scale = xp.where(off, _kb_theta_d(angle, self._k) / r, 1 / z)
        return self.fx * (x * scale) + self.cx, self.fy * (y * scale) + self.cy, angle <= self.fold_angle

    def _unproject_uv(
        self, u: Array, v: Array, start: Optional[tuple[Array, Array]] = None, robust: bool = False
    ) -> tuple[Array, Array, Array, Array, Optional[Callable[[Array], Array]]]:
        xp = _ops(u)
        mdx, mdy = (u - self.cx) / self.fx, (v - self.cy) / self.fy
        theta_d = xp.sqrt(mdx * mdx + mdy * mdy)
        k, limit = self._k, self.fold_angle
        final = None
        if robust:

            def step(theta: tuple[Array, ...], goal: tuple[Array, ...]) -> tuple[Array, ...]:
                (t,) = theta
                delta = xp.nan0((_kb_theta_d(t, k) - goal[0]) / _kb_slope(t, k))
                return (xp.clip(t - delta, lo=0.0, hi=limit),)

            (theta,) = _newton(step, (xp.clip(theta_d, hi=limit),), (theta_d,))
        else:
            theta = _lookup(theta_d, self._theta_table)
            for _ in range(_KB_ITERATIONS):
                theta = xp.clip(theta - (_kb_theta_d(theta, k) - theta_d) / _kb_slope(theta, k), lo=0.0, hi=limit)
            # beyond theta_d(fold) by more than the tolerance no ray re-projects to the pixel
            beyond = self._theta_d_max + 2 * _tolerance(u) / min(self.fx, self.fy)
            final = lambda idx: theta_d[idx] > beyond  # noqa: E731
        den = xp.where(theta_d > 0, theta_d, 1.0)
        s = xp.sin(theta)
        return mdx / den * s, mdy / den * s, xp.cos(theta), theta <= limit, final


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

    @cached_property
    def _start_table(self) -> tuple[_Table, float]:
        """Start table of the undistortion and the distorted radius no valid pixel exceeds (``_rt_table``)."""
        return _rt_table(self._k, self._p, self._r_limit, _corner_radius(self))

    def _project_xyz(self, x: Array, y: Array, z: Array, angle: Array) -> tuple[Array, Array, Array]:
        denominator = z + self.xi * _ops(x).sqrt(x * x + y * y + z * z)
        ok = (denominator > 0) & (angle <= self.fold_angle)
        xd, yd = _distort_plain(x / denominator, y / denominator, self._k, self._p)
        return self.fx * xd + self.cx, self.fy * yd + self.cy, ok

    def _unproject_uv(
        self, u: Array, v: Array, start: Optional[tuple[Array, Array]] = None, robust: bool = False
    ) -> tuple[Array, Array, Array, Array, Optional[Callable[[Array], Array]]]:
        # the fold (off-axis angle <= fold_angle) is checked by the re-projection (``_project_xyz``)
        xp = _ops(u)
        mdx, mdy = (u - self.cx) / self.fx, (v - self.cy) / self.fy
        xi2 = self.xi * self.xi
        final = None
        if robust:
            m = _undistort(xp.stack((mdx, mdy)), self._k, self._p, self._r_limit)
            mx, my = m[..., 0], m[..., 1]
        else:
            mx, my, dx, dy = _rt_fast(self, mdx, mdy, start)
            hopeless = _rt_hopeless(self, mdx, mdy)
            settled = _SETTLED[0] if xp.is_double(u) else _SETTLED[1]
            r_limit2 = self._r_limit * self._r_limit

            def final(idx: Array) -> Array:
                # a settled solution inside the monotonic disc is the only one there: no ray if 1 + (1 - xi^2) r^2 < 0
                # (by a margin: the robust solve decides the pixels at the fold itself)
                x, y, sx, sy = mx[idx], my[idx], dx[idx], dy[idx]
                r2 = x * x + y * y
                out = (sx * sx + sy * sy <= settled * settled * xp.clip(r2, lo=1.0)) & (1 + (1 - xi2) * r2 < -1e-9)
                if math.isfinite(r_limit2):
                    out = out & (r2 <= r_limit2)
                return out if hopeless is None else out | hopeless(idx)

        r2 = mx * mx + my * my
        discriminant = 1 + (1 - xi2) * r2
        lam = (self.xi + xp.sqrt(xp.clip(discriminant, lo=0.0))) / (1 + r2)
        return lam * mx, lam * my, lam - self.xi, discriminant >= 0, final

    def _grid_starts(self) -> Optional[Callable[[int, int], tuple[np.ndarray, np.ndarray]]]:
        return _rt_grid_starts(self)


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

    def _project_xyz(self, x: Array, y: Array, z: Array, angle: Array) -> tuple[Array, Array, Array]:
        xp = _ops(x)
        lon = xp.atan2(x, z)
        lon = self._lon_centre + xp.remainder(lon - self._lon_centre + math.pi, 2 * math.pi) - math.pi
        lat = xp.atan2(-y, xp.sqrt(x * x + z * z))
        u = (lon - self.lon_min) / (self.lon_max - self.lon_min) * self.width - 0.5
        v = (self.lat_max - lat) / (self.lat_max - self.lat_min) * self.height - 0.5
        return u, v, xp.trues(u)

    def _unproject_uv(
        self, u: Array, v: Array, start: Optional[tuple[Array, Array]] = None, robust: bool = False
    ) -> tuple[Array, Array, Array, Array, None]:
        xp = _ops(u)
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


_INTRINSICS = ("fx", "fy", "cx", "cy")


def camera_cache_key(camera: Camera) -> tuple[Hashable, tuple[np.ndarray, ...]]:
    """(exact part, float arrays) of a camera for ``ToleranceCache``: the model, size, parameter names and a
    hash of the mask are exact; focal lengths and principal point are one array, the other parameters (xi,
    distortion, max_angle, a window) another, so each is compared relative to its own scale."""
    d = camera.to_dict()
    mask = camera.mask
    digest = None if mask is None else hashlib.blake2b(np.packbits(np.asarray(mask, bool)).tobytes() +
                                                       str(np.shape(mask)).encode(), digest_size=16).hexdigest()
    numeric = {k: float(v) for k, v in d.items() if k not in ("model", "width", "height") and
               isinstance(v, (int, float)) and not isinstance(v, bool)}
    intrinsics = [k for k in _INTRINSICS if k in numeric]
    others = sorted(k for k in numeric if k not in intrinsics)
    exact = (d["model"], camera.width, camera.height, tuple(intrinsics), tuple(others), digest)
    return exact, (np.array([numeric[k] for k in intrinsics]), np.array([numeric[k] for k in others]))
