"""References of the pinhole planner: rasterised coverage and spans, the interval scans one line at a time,
the patch count of a row one count at a time, and the footprint unions by sorting (``patchwrap.planning``'s
``intervals``, ``pinhole``, ``coverage`` and ``footprints`` compute the same without them)."""

from __future__ import annotations

from typing import Literal, Optional

import numpy as np

from patchwrap.planning.coverage import coverages
from patchwrap.planning.footprints import PatchShape, patch_to_image, spans_at
from patchwrap.planning.intervals import _REFINE_SAMPLES, _REFINE_STEPS, _ROW_SAMPLES, _admissible, _chosen_run
from patchwrap.planning.patch import inside_patch
from patchwrap.planning.pinhole import _MAX_PATCHES_PER_ROW, _row_extent


def solve_interval(K_image, image_size, shape: PatchShape, padding: float, *, along: Literal["x", "y"], at: float
                   ) -> Optional[tuple[float, float]]:
    """The admissible interval of one line: a scan of ``_ROW_SAMPLES`` centres, then ``_REFINE_STEPS`` scans of
    ``_REFINE_SAMPLES`` between each end's last admissible and first inadmissible centre; ``_admissible`` decides."""
    H_img, W_img = image_size
    extent = W_img if along == "x" else H_img
    s = np.linspace(-0.5, extent - 0.5, _ROW_SAMPLES)

    def centers(v: np.ndarray) -> np.ndarray:
        other = np.full_like(v, at)
        return np.stack([v, other], 1) if along == "x" else np.stack([other, v], 1)

    ok = _admissible(K_image, image_size, centers(s), shape, padding)
    if not ok.any():
        return None
    lo_in, lo_out, hi_in, hi_out = _chosen_run(s, ok, (extent - 1) / 2)
    ends = np.array([[lo_in, lo_out], [hi_in, hi_out]])
    for _ in range(_REFINE_STEPS):
        t = np.linspace(0.0, 1.0, _REFINE_SAMPLES)
        pts = ends[:, :1] + t * (ends[:, 1:] - ends[:, :1])
        ok = _admissible(K_image, image_size, centers(pts.ravel()), shape, padding).reshape(2, -1)
        last = np.array([_last_true_prefix(r) for r in ok])
        ends = np.stack([pts[np.arange(2), last], pts[np.arange(2), np.minimum(last + 1, _REFINE_SAMPLES - 1)]], 1)
    return float(ends[0, 0]), float(ends[1, 0])


def _last_true_prefix(ok: np.ndarray) -> int:
    """Index of the last True of the leading run of True values (ok[0] is True)."""
    bad = np.flatnonzero(~ok)
    return int(bad[0] - 1) if len(bad) else len(ok) - 1


def row_centers(K_image, shape: PatchShape, interval: tuple[float, float], y: float, n: Optional[int]) -> np.ndarray:
    """Centres (n, 2) of one row: patch counts tried from 2 up until adjacent footprints overlap along the row."""
    lo, hi = interval
    if n is None:
        if hi - lo < 1.0:
            n = 1
        else:
            for n in range(2, _MAX_PATCHES_PER_ROW + 1):
                xs = np.linspace(lo, hi, n)
                left, right = _row_extent(K_image, np.stack([xs, np.full(n, y)], 1), shape, y)
                if np.all(right[:-1] > left[1:]):
                    break
    xs = np.array([(lo + hi) / 2]) if n == 1 else np.linspace(lo, hi, n)
    return np.stack([xs, np.full(len(xs), y)], 1)


def spans_reference(image_size: tuple[int, int], step: int, Hs: np.ndarray, sizes: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Rows lo..hi (N, C) of the rasterised ``inside_patch`` map of each patch (``coverage._spans``)."""
    H_img, W_img = image_size
    rows, cols = len(range(0, H_img, step)), len(range(0, W_img, step))
    grid = grid_points(image_size, step)
    lo = np.full((len(Hs), cols), rows, np.int64)
    hi = np.full((len(Hs), cols), -1, np.int64)
    r = np.arange(rows)[:, None]
    for k, Hm in enumerate(Hs):
        seen = inside_patch(grid @ Hm.T, (int(sizes[k, 0]), int(sizes[k, 1]))).reshape(rows, cols)
        lo[k] = np.where(seen, r, rows).min(axis=0)
        hi[k] = np.where(seen, r, -1).max(axis=0)
    return lo, hi


def coverage_fast(K_image, image_size, step: int, shape: PatchShape, centers: np.ndarray) -> float:
    """``coverage.coverages`` of one layout on the ``step`` grid."""
    return coverages(K_image, image_size, step, [(shape, centers)])[0]


def grid_points(image_size: tuple[int, int], step: int) -> np.ndarray:
    """The homogeneous image pixels (P, 3) of the ``step`` grid, row by row."""
    H_img, W_img = image_size
    X, Y = np.meshgrid(np.arange(0, W_img, step, dtype=np.float64), np.arange(0, H_img, step, dtype=np.float64))
    return np.stack([X.ravel(), Y.ravel(), np.ones(X.size)], axis=1)


def seen_reference(K_image, shape: PatchShape, centers: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """(P,) bool: the grid points some patch of the layout sees, each tested against each patch."""
    H = np.linalg.inv(patch_to_image(K_image, centers, shape))
    seen = np.zeros(len(grid), dtype=bool)
    for Hi in H:
        seen |= inside_patch(grid @ Hi.T, shape.size)
    return seen


def coverage_reference(K_image, shape: PatchShape, centers: np.ndarray, grid: np.ndarray) -> float:
    """The share of the grid points the layout sees, rasterised."""
    return float(seen_reference(K_image, shape, centers, grid).mean())


def column_spans(corners: np.ndarray, xs: np.ndarray, ys_step: int, rows: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``footprints.spans_at`` of N footprints (N, 4, 2) at every column of ``xs`` (C,): each (N, C)."""
    return spans_at(corners[:, None], xs[None, :], ys_step, rows)


def union_counts(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Sizes of the unions of integer ranges lo..hi (inclusive; empty when lo > hi) over axis 0: (...)."""
    lo = np.where(hi >= lo, lo, np.iinfo(np.int64).max // 2)
    order = np.argsort(lo, axis=0, kind="stable")
    lo = np.take_along_axis(lo, order, 0)
    hi = np.take_along_axis(hi, order, 0)
    reach = np.maximum.accumulate(hi, axis=0)
    prev = np.concatenate([np.full((1,) + hi.shape[1:], -1, np.int64), reach[:-1]], 0)
    return np.maximum(0, hi - np.maximum(lo, prev + 1) + 1).sum(axis=0)


def union_mask(lo: np.ndarray, hi: np.ndarray, rows: int) -> np.ndarray:
    """(rows, C) bool: grid rows inside any range lo..hi (N, C) of their column."""
    N, C = lo.shape
    diff = np.zeros((C, rows + 1), np.int32)
    keep = hi >= lo
    cols = np.broadcast_to(np.arange(C), (N, C))[keep]
    np.add.at(diff, (cols, lo[keep]), 1)
    np.add.at(diff, (cols, hi[keep] + 1), -1)
    return (np.cumsum(diff, axis=1)[:, :rows] > 0).T
