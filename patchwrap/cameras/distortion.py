"""The lens maths of the distorted models as free functions: radial-tangential (OpenCV, MEI), Kannala-Brandt
(fisheye) and the MEI unit-sphere projection, with their inverses.

Every function works on normalised image coordinates (pixels with K removed: m = ((x - cx) / fx,
(y - cy) / fy)) or angles (radians), on floats, numpy arrays and torch tensors alike (plain arithmetic or
``array_ops``). Coefficients travel as tuples: k = (k1, k2, k3, k4, k5, k6) and p = (p1, p2) for
radial-tangential (MEI passes k3..k6 = 0), k = (k1, k2, k3, k4) for Kannala-Brandt.

>>> x, y = distort_radial_tangential(0.1, 0.2, (-0.2, 0.0, 0.0, 0.0, 0.0, 0.0), (0.0, 0.0))
>>> round(x, 6), round(y, 6)
(0.099, 0.198)
>>> round(theta_d_kannala_brandt(0.5, (0.1, 0.0, 0.0, 0.0)), 6)
0.5125
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Optional

import numpy as np

from ._array import Array, array_ops
from ._solvers import StartsOfRows, Table, coarse_grid_starts, inverse_table, lookup, monotonic_limit, newton, tolerance

#: Fast path of the iterative unprojections: Newton iterations from the table start (radial-tangential,
#: Kannala-Brandt) and from the interpolated coarse-grid start (whole images, radial-tangential).
TABLE_ITERATIONS = 3
KB_ITERATIONS = 2
GRID_ITERATIONS = 2
#: Sweeps of the monotonic limits: undistorted radius (radial-tangential), off-axis angle (Kannala-Brandt).
_RADIUS_SWEEP = np.concatenate([np.linspace(0.0, 2.0, 4001), np.geomspace(2.0, 1e6, 4000)[1:]])
_ANGLE_SWEEP = np.linspace(0.0, math.pi, 20001)

Coefficients = tuple[float, ...]


def horner(t: Any, coeffs: Coefficients) -> Any:
    """c0 + t (c1 + t (c2 + ...)), trailing zero coefficients left out (the same value, fewer passes)."""
    cs = list(coeffs)
    while len(cs) > 1 and cs[-1] == 0:
        cs.pop()
    acc = cs[-1]
    for c in reversed(cs[:-1]):
        acc = c + t * acc
    return acc


# ------------------------------------------------------------------------------------------------ radial-tangential


def radial_factor_and_slope(r2: Any, k: Coefficients) -> tuple[Any, Any]:
    """(1 + k1 r2 + k2 r2^2 + k3 r2^3) / (1 + k4 r2 + k5 r2^2 + k6 r2^3) and its derivative in r2.

    Convention: r2 = x^2 + y^2 of undistorted normalised points. Plain arithmetic: works on floats, numpy
    arrays and torch tensors alike (a float where every term it needs is 0). Without k4..k6 the quotient
    is the numerator alone.
    """
    k1, k2, k3, k4, k5, k6 = k
    if k4 == 0 and k5 == 0 and k6 == 0:
        return horner(r2, (1, k1, k2, k3)), horner(r2, (k1, 2 * k2, 3 * k3))
    num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
    dnum = k1 + r2 * (2 * k2 + r2 * 3 * k3)
    dden = k4 + r2 * (2 * k5 + r2 * 3 * k6)
    return num / den, (dnum * den - num * dden) / (den * den)


def radial_factor(r2: Any, k: Coefficients) -> Any:
    """R(r2) of ``radial_factor_and_slope`` without its derivative.

    Convention: r2 = x^2 + y^2 of undistorted normalised points; the distorted point is R m plus the
    tangential terms (``distort_radial_tangential``).
    """
    k1, k2, k3, k4, k5, k6 = k
    if k4 == 0 and k5 == 0 and k6 == 0:
        return horner(r2, (1, k1, k2, k3))
    return (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))


def radial_monotonic_radius(k: Coefficients) -> float:
    """Largest undistorted radius r with d(r R(r^2))/dr > 0 (and a positive denominator) up to r; inf if none.

    Convention: r is the normalised radius sqrt(x^2 + y^2); beyond it the radial distortion folds back, so
    points there are invalid and the inverse is sought inside the disc of that radius.
    """

    def derivative(r: np.ndarray) -> np.ndarray:
        r2 = r * r
        R, dR = radial_factor_and_slope(r2, k)
        den = 1 + r2 * (k[3] + r2 * (k[4] + r2 * k[5]))
        return np.where(den > 0, R + 2 * r2 * dR, -1.0)

    return monotonic_limit(derivative, _RADIUS_SWEEP)


def distort_radial_tangential(x: Array, y: Array, k: Coefficients, p: tuple[float, float]) -> tuple[Array, Array]:
    """(xd, yd): the radial-tangential distortion of undistorted normalised points (x, y), as cv2.projectPoints.

    Convention: xd = x R + 2 p1 x y + p2 (r^2 + 2 x^2), yd = y R + p1 (r^2 + 2 y^2) + 2 p2 x y with
    r^2 = x^2 + y^2 and R = ``radial_factor(r^2, k)``; pixels are then (fx xd + cx, fy yd + cy).
    """
    p1, p2 = p
    xx, yy = x * x, y * y
    r2 = xx + yy
    R = radial_factor(r2, k)
    if p1 == 0 and p2 == 0:
        return x * R, y * R
    xy = x * y
    return x * R + 2 * p1 * xy + p2 * (r2 + 2 * xx), y * R + p1 * (r2 + 2 * yy) + 2 * p2 * xy


def distort_radial_tangential_jacobian(
    x: Array, y: Array, k: Coefficients, p: tuple[float, float]
) -> tuple[Array, ...]:
    """(xd, yd, dxd/dx, dxd/dy, dyd/dx, dyd/dy) of the radial-tangential distortion at (x, y).

    Convention: the map of ``distort_radial_tangential`` and its Jacobian in the undistorted normalised
    point, for Newton's method (dxd/dy = dyd/dx).
    """
    p1, p2 = p
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    R, dR = radial_factor_and_slope(r2, k)
    t = 2 * dR
    if p1 == 0 and p2 == 0:
        cross = xy * t
        return x * R, y * R, R + xx * t, cross, cross, R + yy * t
    xd = x * R + 2 * p1 * xy + p2 * (r2 + 2 * xx)
    yd = y * R + p1 * (r2 + 2 * yy) + 2 * p2 * xy
    cross = xy * t + 2 * p1 * x + 2 * p2 * y
    return xd, yd, R + xx * t + 2 * p1 * y + 6 * p2 * x, cross, cross, R + yy * t + 6 * p1 * y + 2 * p2 * x


def newton_radial_tangential(x: Array, y: Array, gx: Array, gy: Array, k: Coefficients, p: tuple[float, float],
                             iterations: int) -> tuple[Array, Array, Array, Array]:
    """(x, y, last step x, last step y) after that many plain Newton iterations on distort(x, y) = (gx, gy).

    Convention: normalised coordinates; no safeguards (a singular Jacobian gives inf or NaN): the caller
    judges the result by its re-projection error.
    """
    dx = dy = x * 0
    for _ in range(iterations):
        xd, yd, a, b, c, d = distort_radial_tangential_jacobian(x, y, k, p)
        ex, ey = xd - gx, yd - gy
        inv = 1 / (a * d - b * c)
        dx = (d * ex - b * ey) * inv
        dy = (a * ey - c * ex) * inv
        x, y = x - dx, y - dy
    return x, y, dx, dy


def undistort_radial_tangential(md: Array, k: Coefficients, p: tuple[float, float], r_limit: float) -> Array:
    """Undistorted normalised points m with distort(m) = md (..., 2): 2-D Newton from m = md, to convergence.

    Convention: iterates stay within the monotonic radius r_limit; convergence is judged by the caller
    (re-projection error), so a point without a solution simply ends up wherever Newton left it.
    """
    xp = array_ops(md)

    def step(m: tuple[Array, ...], goal: tuple[Array, ...]) -> tuple[Array, ...]:
        x, y = m
        xd, yd, a, b, c, d = distort_radial_tangential_jacobian(x, y, k, p)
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
    x, y = newton(step, target, target)
    return xp.stack((x, y)).reshape(md.shape)


def corner_radius(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> float:
    """Largest normalised distance ((x - cx) / fx, (y - cy) / fy) of the image rectangle's corners.

    Convention: the corners of an image of width x height pixels are at (-0.5, -0.5) and (W - 0.5, H - 0.5)
    (pixel centres at integer coordinates); the result is a distorted radius, which sizes the start tables.
    """
    return max(
        math.hypot((x - cx) / fx, (y - cy) / fy)
        for x in (-0.5, width - 0.5)
        for y in (-0.5, height - 0.5)
    )


def radial_tangential_start_table(k: Coefficients, p: tuple[float, float], r_limit: float,
                                  rd_image: float) -> tuple[Table, float]:
    """Start table of the radial-tangential undistortion (ratio r_u / r_d of the radial part alone, nodes
    uniform in r_d^2) and the distorted radius beyond which no point of the monotonic disc lands.

    Convention: the table reaches 2 rd_image (the image corners' distorted radius, ``corner_radius``) or the
    distortion of the monotonic radius, whichever is smaller; the bound is inf without a monotonic limit,
    else g(r_limit) + 4 (|p1| + |p2|) r_limit^2 (the tangential terms are at most that long there).
    """

    def g(r: np.ndarray) -> np.ndarray:
        return r * radial_factor(r * r, k)

    def slope(r: np.ndarray) -> np.ndarray:
        R, dR = radial_factor_and_slope(r * r, k)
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
    return inverse_table(g, slope, x_top, y_top, squared=True), bound


def start_radial_tangential(mdx: Array, mdy: Array, table: Table) -> tuple[Array, Array]:
    """Start of the radial-tangential undistortion: md scaled by the radial inverse's ratio r_u / r_d.

    Convention: md the distorted normalised points (components mdx, mdy); table from
    ``radial_tangential_start_table``; the tangential terms are left to Newton's method.
    """
    q = lookup(mdx * mdx + mdy * mdy, table)
    return mdx * q, mdy * q


def fast_undistort_radial_tangential(mdx: Array, mdy: Array, k: Coefficients, p: tuple[float, float], table: Table,
                                     start: Optional[tuple[Array, Array]]) -> tuple[Array, ...]:
    """Fast path of the radial-tangential undistortion of md: (mx, my, last steps x, y).

    Convention: ``TABLE_ITERATIONS`` Newton steps from the table's start, or ``GRID_ITERATIONS`` from
    ``start`` (the interpolated coarse-grid solution of a whole image); judged by the caller.
    """
    if start is None:
        sx, sy = start_radial_tangential(mdx, mdy, table)
        return newton_radial_tangential(sx, sy, mdx, mdy, k, p, TABLE_ITERATIONS)
    return newton_radial_tangential(start[0], start[1], mdx, mdy, k, p, GRID_ITERATIONS)


def beyond_radial_tangential(mdx: Array, mdy: Array, bound: float, focal: float) -> Optional[Callable[[Array], Array]]:
    """None, or hopeless(idx): True where the distorted point lies farther out than any point of the
    monotonic disc distorts to: no valid solution exists there.

    Convention: md (mdx, mdy) distorted normalised points, flat; bound the distorted radius of
    ``radial_tangential_start_table`` (the result is None when it is inf), widened by twice the re-projection tolerance
    (pixels) over focal, the smaller focal length; idx indexes md.
    """
    if not math.isfinite(bound):
        return None
    bound += 2 * tolerance(mdx) / focal
    bound2 = bound * bound
    return lambda idx: mdx[idx] * mdx[idx] + mdy[idx] * mdy[idx] > bound2


def solve_radial_tangential(mdx: np.ndarray, mdy: np.ndarray, k: Coefficients, p: tuple[float, float], table: Table,
                            r_limit: float) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted points m of flat float64 md solved to convergence; md where none is found.

    Convention: the fast path from the table's start, then ``undistort_radial_tangential`` where its
    distortion misses md by more than 1e-12 (normalised).
    """

    def bad(mx: np.ndarray, my: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
        xd, yd = distort_radial_tangential(mx, my, k, p)
        return ~(np.abs(xd - gx) + np.abs(yd - gy) <= 1e-12)

    sx, sy = start_radial_tangential(mdx, mdy, table)
    mx, my, _, _ = newton_radial_tangential(sx, sy, mdx, mdy, k, p, TABLE_ITERATIONS)
    i = np.flatnonzero(bad(mx, my, mdx, mdy))
    if i.size:
        m = undistort_radial_tangential(np.stack((mdx[i], mdy[i]), axis=-1), k, p, r_limit)
        mx[i], my[i] = m[:, 0], m[:, 1]
        j = i[bad(mx[i], my[i], mdx[i], mdy[i])]
        mx[j], my[j] = mdx[j], mdy[j]
    return mx, my


def radial_tangential_grid_starts(intrinsics: tuple[float, float, float, float], size: tuple[int, int],
                                  k: Coefficients, p: tuple[float, float], table: Table,
                                  r_limit: float) -> Optional[StartsOfRows]:
    """Fast-path starts of every pixel of an image of size (H, W) with K = intrinsics (fx, fy, cx, cy):
    ``solve_radial_tangential`` on the coarse grid of ``coarse_grid_starts``, bilinearly interpolated.

    Convention: starts(r0, r1) gives the undistorted normalised (x, y) of the pixels of rows r0..r1-1,
    row-major, pixel centres at integer coordinates; None for images too small to gain from it.
    """
    fx, fy, cx, cy = intrinsics

    def solve(gx: np.ndarray, gy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return solve_radial_tangential(((gx - cx) / fx).ravel(), ((gy - cy) / fy).ravel(), k, p, table, r_limit)

    return coarse_grid_starts(size[0], size[1], solve)


# ------------------------------------------------------------------------------------------------ Kannala-Brandt


def theta_d_kannala_brandt(theta: Any, k: Coefficients) -> Any:
    """Kannala-Brandt theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8).

    Convention: theta the off-axis angle of the ray (radians), theta_d the normalised distance of its pixel
    from the principal point (pixel = (fx theta_d X / r, fy theta_d Y / r) + (cx, cy), r = sqrt(X^2 + Y^2)).
    """
    return theta * horner(theta * theta, (1, k[0], k[1], k[2], k[3]))


def theta_d_slope_kannala_brandt(theta: Any, k: Coefficients) -> Any:
    """d theta_d / d theta of ``theta_d_kannala_brandt``.

    Convention: theta the off-axis angle (radians); theta_d is monotonic (a valid model) while this is > 0.
    """
    return horner(theta * theta, (1, 3 * k[0], 5 * k[1], 7 * k[2], 9 * k[3]))


def kannala_brandt_fold_angle(k: Coefficients) -> float:
    """Off-axis angle (radians) up to which theta_d increases (pi when it does all the way).

    Convention: a sweep of ``theta_d_slope_kannala_brandt`` over [0, pi], refined by bisection; rays beyond
    it are invalid and it is the fisheye's default max_angle.
    """
    return min(monotonic_limit(lambda t: theta_d_slope_kannala_brandt(t, k), _ANGLE_SWEEP), math.pi)


def kannala_brandt_start_table(k: Coefficients, fold_angle: float, theta_d_max: float) -> Table:
    """Start table of theta(theta_d) over [0, theta_d_max], theta_d_max = theta_d(fold_angle).

    Convention: nodes uniform in theta_d (normalised radius of the pixel), values the off-axis angle
    (radians); a start for ``fast_undistort_kannala_brandt``, not a solution.
    """
    return inverse_table(lambda t: theta_d_kannala_brandt(t, k), lambda t: theta_d_slope_kannala_brandt(t, k),
                         fold_angle, theta_d_max, squared=False)


def fast_undistort_kannala_brandt(theta_d: Array, k: Coefficients, limit: float, table: Table) -> Array:
    """Fast path of theta with theta_d(theta) = theta_d: ``KB_ITERATIONS`` Newton steps from the table's start.

    Convention: theta stays in [0, limit] (limit = the fold angle); judged by the caller's re-projection.
    """
    xp = array_ops(theta_d)
    theta = lookup(theta_d, table)
    for _ in range(KB_ITERATIONS):
        theta = xp.clip(theta - (theta_d_kannala_brandt(theta, k) - theta_d) / theta_d_slope_kannala_brandt(theta, k),
                        lo=0.0, hi=limit)
    return theta


def undistort_kannala_brandt(theta_d: Array, k: Coefficients, limit: float) -> Array:
    """theta with theta_d(theta) = theta_d (flat arrays): Newton from theta = theta_d, to convergence.

    Convention: theta stays in [0, limit] (limit = the fold angle); a theta_d without a solution ends where
    Newton left it, for the caller's re-projection check to refuse.
    """
    xp = array_ops(theta_d)

    def step(theta: tuple[Array, ...], goal: tuple[Array, ...]) -> tuple[Array, ...]:
        (t,) = theta
        delta = xp.nan0((theta_d_kannala_brandt(t, k) - goal[0]) / theta_d_slope_kannala_brandt(t, k))
        return (xp.clip(t - delta, lo=0.0, hi=limit),)

    (theta,) = newton(step, (xp.clip(theta_d, hi=limit),), (theta_d,))
    return theta


# ------------------------------------------------------------------------------------------------ MEI


def mei_denominator(x: Array, y: Array, z: Array, xi: float) -> Array:
    """Z + xi ||X|| of points (x, y, z): MEI's normalised point is m = (X, Y) / (Z + xi ||X||).

    Convention: the unified model projects onto the unit sphere, then from the point (0, 0, -xi); the
    point is valid only where this denominator is > 0.
    """
    return z + xi * array_ops(x).sqrt(x * x + y * y + z * z)


def lift_mei(mx: Array, my: Array, xi: float) -> tuple[Array, Array, Array, Array]:
    """(ray x, y, z, valid) of undistorted MEI normalised points m: the unit ray (lambda m, lambda - xi).

    Convention: lambda = (xi + sqrt(1 + (1 - xi^2) r^2)) / (1 + r^2), r^2 = mx^2 + my^2; valid needs
    1 + (1 - xi^2) r^2 >= 0 (the square root is taken of its clip at 0).
    """
    xp = array_ops(mx)
    xi2 = xi * xi
    r2 = mx * mx + my * my
    discriminant = 1 + (1 - xi2) * r2
    lam = (xi + xp.sqrt(xp.clip(discriminant, lo=0.0))) / (1 + r2)
    return lam * mx, lam * my, lam - xi, discriminant >= 0


def mei_fold_angle(xi: float, r_limit: float) -> float:
    """Off-axis angle (radians) of MEI's first fold: the projection's (arccos(-1 / xi) for xi > 1, else
    where Z + xi ||X|| reaches 0) or the distortion's monotonic radius r_limit, whichever comes first.

    Convention: r_limit is an undistorted normalised radius (``radial_monotonic_radius``), turned into an
    angle by ``lift_mei``; rays beyond the fold are invalid and it is MEI's default max_angle.
    """
    geometric = math.acos(-1.0 / xi) if xi > 1 else math.acos(-xi)
    r = r_limit
    if not math.isfinite(r) or 1 + (1 - xi * xi) * r * r < 0:
        return geometric
    lam = (xi + math.sqrt(1 + (1 - xi * xi) * r * r)) / (1 + r * r)
    return min(geometric, math.acos(min(1.0, lam - xi)))
