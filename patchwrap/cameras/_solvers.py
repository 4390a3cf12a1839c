"""The numerical tools of the distorted models: Newton's method on flat arrays, start tables of inverse
functions, the monotonic limit of a distortion and the coarse-grid starts of whole-image solves.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple, Optional

import numpy as np

from ._array import Array, array_ops

#: Newton iterations of ``newton`` at most (each element stops when its own step settles).
NEWTON_ITERATIONS = 40
#: Nodes of the start tables (``inverse_table``).
TABLE_NODES = 4096
#: Step (pixels) of the coarse grid of ``coarse_grid_starts``.
GRID_STEP = 16


def tolerance(xy: Array) -> float:
    """Re-projection error (pixels) below which an iterative unprojection counts as converged."""
    return 1e-6 if array_ops(xy).is_double(xy) else 1e-3


class Table(NamedTuple):
    """Values of a function at nodes t = i / inv_step (i = 0 .. N-1) and the slopes values[i+1] - values[i]
    (0 after the last node: beyond the table the last value holds)."""

    inv_step: float
    values: np.ndarray
    slopes: np.ndarray


def lookup(t: Array, table: Table) -> Array:
    """Linear interpolation of table at t >= 0 (the last value beyond it, and for NaN)."""
    xp = array_ops(t)
    s = t * table.inv_step
    top = float(table.values.shape[0] - 1)
    s = xp.where(s < top, s, top)
    f = xp.floor(s)
    i = xp.to_index(f)
    return xp.take(xp.table(table.values, t), i) + (s - f) * xp.take(xp.table(table.slopes, t), i)


def inverse_table(forward: Callable[[np.ndarray], np.ndarray], slope: Callable[[np.ndarray], np.ndarray],
                  x_top: float, y_top: float, squared: bool) -> Table:
    """Table of the inverse x(y) of forward, increasing on [0, x_top] from forward(0) = 0, at nodes uniform in
    y over [0, y_top] (or in y^2 over [0, y_top^2] with squared, then of the ratio x / y, 1 / slope(0) at 0).

    Convention: a start for Newton's method, not a solution: np.interp of a sweep, polished by a few
    Newton steps kept inside [0, x_top].
    """
    with np.errstate(all="ignore"):
        sweep = np.linspace(0.0, x_top, 20001)
        ys = np.maximum.accumulate(np.nan_to_num(forward(sweep), nan=0.0))
        nodes = np.linspace(0.0, y_top * y_top if squared else y_top, TABLE_NODES)
        y = np.sqrt(nodes) if squared else nodes
        x = np.interp(y, ys, sweep)
        for _ in range(4):
            x = np.clip(x - np.nan_to_num((forward(x) - y) / slope(x), nan=0.0, posinf=0.0, neginf=0.0), 0.0, x_top)
        if squared:
            x = np.where(y > 0, x / np.where(y > 0, y, 1.0), 1.0 / float(slope(np.array(0.0))))
    values = np.ascontiguousarray(x, dtype=np.float64)
    slopes = np.append(np.diff(values), 0.0)
    return Table(float((TABLE_NODES - 1) / nodes[-1]) if nodes[-1] > 0 else 0.0, values, slopes)


def monotonic_limit(derivative: Callable[[np.ndarray], np.ndarray], sweep: np.ndarray) -> float:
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


def newton(
    step: Callable[[tuple[Array, ...], tuple[Array, ...]], tuple[Array, ...]],
    start: tuple[Array, ...],
    target: tuple[Array, ...],
) -> tuple[Array, ...]:
    """Newton iterations on flat arrays, each element until its own step settles.

    Convention: ``step(values, targets)`` returns the next values of the elements still iterating;
    an element settles when its step is below 1e-13 (float64) or 1e-6 (float32) times max(1, |value|)
    and then leaves the active set, so late iterations touch few elements.
    """
    xp = array_ops(start[0])
    values = tuple(xp.copy(v) for v in start)
    stop = 1e-13 if xp.is_double(values[0]) else 1e-6
    active: Optional[Array] = None
    for _ in range(NEWTON_ITERATIONS):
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


StartsOfRows = Callable[[int, int], tuple[np.ndarray, np.ndarray]]


def coarse_grid_starts(
    height: int, width: int, solve: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
) -> Optional[StartsOfRows]:
    """Starts of every pixel of a height x width image: ``solve`` on a grid of every ``GRID_STEP``-th pixel
    (and the last row and column), bilinearly interpolated; None for images too small to gain from it.

    Convention: ``solve(gx, gy)`` takes the grid's pixel coordinates (two (h, w) float64 arrays) and returns
    the two components of its solution, flat and row-major; starts(r0, r1) gives the (x, y) starts of the
    pixels of rows r0..r1-1, row-major.
    """
    H, W, step = height, width, GRID_STEP
    if H < 2 * step or W < 2 * step:
        return None
    xc = np.unique(np.append(np.arange(0, W, step), W - 1)).astype(np.float64)
    yc = np.unique(np.append(np.arange(0, H, step), H - 1)).astype(np.float64)
    mx, my = solve(*np.meshgrid(xc, yc))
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
