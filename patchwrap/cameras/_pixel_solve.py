"""The projection and unprojection passes every camera model shares, written against the model hooks of
:class:`~patchwrap.cameras.base.Camera` (``_project_xyz``, ``_unproject_uv``, ``_grid_starts``).

Convention: a distorted (``_iterative``) model's unprojection is a fast path checked by re-projection, then
one robust pass (Newton to convergence from the distorted point) over the finite pixels it leaves, unless
the model proves they have no valid solution. Invalid rays are (0, 0, 1) with off-axis angle 0.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Optional

import numpy as np

from ._array import CPU_CHUNK, NUMPY, Array, array_ops, chunked
from ._solvers import tolerance

if TYPE_CHECKING:
    from .base import Camera

#: Share of the tolerance a fast-path result must meet to be kept (float64; float32 keeps its tolerance).
STRICT = 1e-3

Rays = tuple[Array, Array, Array, Array, Array]


def project_checked(camera: Camera, X: Array) -> tuple[Any, Array]:
    """((pixel x, pixel y), valid) of a flat chunk of points X (n, 3): unusable points (zero, inf, NaN)
    projected as +z and invalid, non-finite pixels set to 0, valid within the model and max_angle."""
    xp = array_ops(X)
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    s2 = x * x + y * y
    n2 = s2 + z * z
    usable = (n2 > 0) & (n2 < math.inf)
    if not bool(usable.all()):  # unusable points (zero, inf, NaN) become +z
        x, y, z, s2 = xp.where(usable, x, 0.0), xp.where(usable, y, 0.0), xp.where(usable, z, 1.0), xp.where(usable, s2, 0.0)
    if xp is NUMPY:
        angle = np.arctan2(np.sqrt(s2), z)
    else:  # the same values, the square root kept away from 0 (finite gradients on the axis)
        off = s2 > 0
        angle = xp.atan2(xp.where(off, xp.sqrt(xp.where(off, s2, 1.0)), 0.0), z)
    u, v, ok = camera._project_xyz(x, y, z, angle)
    finite = xp.isfinite(u) & xp.isfinite(v)
    if not bool(finite.all()):
        u, v = xp.where(xp.isfinite(u), u, 0.0), xp.where(xp.isfinite(v), v, 0.0)
    return (u, v), ok & usable & (angle <= camera.max_angle)


def solve_pixels(camera: Camera, xy: Array, max_angle: Optional[float] = None) -> tuple[Array, ...]:
    """(rays (n, 3), valid for the model (n,), off-axis angle (n,)) of pixels xy (..., 2), flattened; with
    max_angle, (rays, valid) where valid also needs the angle within it.

    Convention: the fast path by cache-sized chunks, then one robust pass over all the pixels it
    leaves (see ``solve_fast``); invalid rays are (0, 0, 1) (with angle 0).
    """
    xp = array_ops(xy)
    xy = xy.reshape(-1, 2)
    *out, retry = chunked(lambda a: solve_chunk(camera, a, max_angle, fast=True), xy)
    idx = xp.flatnonzero(retry)
    if idx.shape[0]:
        again = chunked(lambda a: solve_chunk(camera, a, max_angle, fast=False), xy[idx])
        out = [xp.put(a, idx, b) for a, b in zip(out, again)]
    return tuple(out)


def solve_chunk(camera: Camera, xy: Array, max_angle: Optional[float], fast: bool) -> tuple[Any, ...]:
    """One chunk of ``solve_pixels``: the fast path (its outputs and retry) or the robust one."""
    if fast:
        x, y, z, ok, angle, retry = solve_fast(camera, xy[:, 0], xy[:, 1])
    else:
        x, y, z, ok, angle = solve_robust(camera, xy[:, 0], xy[:, 1])
    if max_angle is None:
        out: tuple[Any, ...] = ((x, y, z), ok, angle)
    else:
        within = angle <= max_angle  # invalid rays have angle 0
        if not bool(within.all()):
            xp = array_ops(x)
            ok = ok & within
            x, y, z = xp.where(ok, x, 0.0), xp.where(ok, y, 0.0), xp.where(ok, z, 1.0)
        out = ((x, y, z), ok)
    return out + (retry,) if fast else out


def solve_fast(
    camera: Camera, u: Array, v: Array, start: Optional[tuple[Array, Array]] = None
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """(ray x, y, z, valid for the model, off-axis angle, retry) of pixels (u, v) (flat arrays) by the
    fast path; no max_angle.

    Convention: a distorted model's result must re-project to the pixel within the tolerance; the
    fast path's result is kept where it re-projects within ``STRICT`` of it (float64; float32: the
    tolerance). retry marks the finite pixels it leaves that the model does not prove to have no valid
    solution: ``solve_robust`` (Newton to convergence from the distorted point, checked against the
    tolerance) decides them. Invalid rays are (0, 0, 1) with angle 0.
    """
    xp = array_ops(u)
    finite = xp.isfinite(u) & xp.isfinite(v)
    if not bool(finite.all()):
        cx, cy = camera.principal_point
        u, v = xp.where(finite, u, cx), xp.where(finite, v, cy)
    x, y, z, ok, final = camera._unproject_uv(u, v, start)
    tol = tolerance(u)
    x, y, z, ok, angle = verified(camera, u, v, x, y, z, ok & finite, tol * STRICT if xp.is_double(u) else tol)
    retry = xp.falses(u)
    if camera._iterative:
        idx = xp.flatnonzero(finite & ~ok)
        if final is not None and idx.shape[0]:
            idx = idx[~final(idx)]
        if idx.shape[0]:
            retry = xp.put(retry, idx, xp.trues(idx))
    return x, y, z, ok, angle, retry


def solve_robust(camera: Camera, u: Array, v: Array) -> Rays:
    """(ray x, y, z, valid for the model, off-axis angle) of finite pixels (u, v) by the robust path."""
    x, y, z, ok, _ = camera._unproject_uv(u, v, robust=True)
    return verified(camera, u, v, x, y, z, ok, tolerance(u))


def verified(camera: Camera, u: Array, v: Array, x: Array, y: Array, z: Array, ok: Array, tol: float) -> Rays:
    """(x, y, z, ok, angle) with ok also requiring finite rays that (iterative models) re-project to
    (u, v) within tol and are valid for the model; rays (0, 0, 1) and angle 0 where not ok."""
    xp = array_ops(u)
    angle = xp.atan2(xp.sqrt(x * x + y * y), z)
    if camera._iterative:
        # NaN or inf anywhere fails the comparison: no separate finiteness test needed
        pu, pv, valid = camera._project_xyz(x, y, z, angle)
        du, dv = pu - u, pv - v
        ok = ok & valid & (xp.sqrt(du * du + dv * dv) < tol)
    else:
        ok = ok & xp.isfinite(x) & xp.isfinite(y) & xp.isfinite(z)
    if bool(ok.all()):
        return x, y, z, ok, angle
    return xp.where(ok, x, 0.0), xp.where(ok, y, 0.0), xp.where(ok, z, 1.0), ok, xp.where(ok, angle, 0.0)


def grid_geometry(camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rays (H, W, 3), model-valid (H, W), off-axis angle (H, W)) of every pixel centre, float64, before
    max_angle and mask; read-only.

    Convention: blocks of whole rows (about a cache-sized chunk each), each pixel by ``solve_fast`` (a
    distorted model started from its coarse-grid solution), then one robust pass over the pixels it leaves.
    """
    H, W = camera.height, camera.width
    rays = np.empty((H, W, 3))
    ok = np.empty((H, W), dtype=bool)
    angle = np.empty((H, W))
    retry = np.empty((H, W), dtype=bool)
    rows = max(1, min(H, CPU_CHUNK // W))
    us = np.tile(np.arange(W, dtype=np.float64), rows)
    vs = np.repeat(np.arange(rows, dtype=np.float64), W)
    with np.errstate(all="ignore"):
        starts = camera._grid_starts() if camera._iterative else None
        for r0 in range(0, H, rows):
            r1 = min(H, r0 + rows)
            n = (r1 - r0) * W
            x, y, z, k, a, again = solve_fast(camera, us[:n], vs[:n] + r0, None if starts is None else starts(r0, r1))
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
        r, k, a = chunked(lambda xy: solve_chunk(camera, xy, None, fast=False), pixels)
        rays.reshape(-1, 3)[idx], ok.reshape(-1)[idx], angle.reshape(-1)[idx] = r, k, a
    for arr in (rays, ok, angle):
        arr.flags.writeable = False
    return rays, ok, angle
