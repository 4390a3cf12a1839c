"""What the patches of a pinhole planner's layout see: coverage counted per image column, not rasterised.

The planner scores many candidate layouts by the share of a grid of image pixels (every ``step``-th) that some
patch sees, with the rule of ``patch.coverage_mask`` (``patch.inside_patch``). Each footprint is a convex
quadrilateral, so the grid rows it holds in a column are one range (``footprints.spans_at``); the grid points
the closed form leaves undecided are tested with the rule itself, and the ranges of a layout are united per
column (``footprints.union_sizes``). The counts equal the rasterised ones.

Convention: image pixels with integer centres; the grid of ``step`` holds the pixels (c * step, r * step);
homographies H map image to patch pixels.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from .footprints import (
    PatchShape,
    footprint_columns,
    footprint_points,
    pair_union_mask,
    patch_to_image,
    spans_at,
    union_sizes,
)
from .geometry import patch_corners
from .patch import PatchCamera, PatchLayout, inside_patch

__all__ = ["coverages", "seen_map", "layout_coverage", "patches_coverage", "enclosed_holes"]


def _spans(image_size: tuple[int, int], step: int, corners: np.ndarray, homographies, sizes: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rows lo..hi of the ``step`` grid inside each of N footprints (corners (N, 4, 2), patch sizes (N, 2)), per
    (footprint p, column c) pair of ``footprints.footprint_columns`` (the other columns are empty): (p, c, lo,
    hi), each (P,), exactly as ``inside_patch`` decides them; ``homographies(p)`` gives the image-to-patch H
    (k, 3, 3) of patches p (k,), asked only for the grid points the closed form leaves undecided."""
    H_img, W_img = image_size
    xs = np.arange(0, W_img, step, dtype=np.float64)
    rows = len(range(0, H_img, step))
    p, c = footprint_columns(corners, step, len(xs))
    lo, hi, c_lo, c_hi = spans_at(corners, xs[c], step, rows, p)
    empty_sure = hi < lo
    n_lo = np.clip(np.minimum(lo, c_hi + 1) - c_lo, 0, None)
    n_hi = np.where(empty_sure, 0, np.clip(c_hi - np.maximum(hi, c_lo - 1), 0, None))
    if not (n_lo.any() or n_hi.any()):
        return p, c, lo, hi
    q_idx, r_idx = [], []
    for start, count in ((c_lo, n_lo), (np.where(empty_sure, 0, hi + 1), n_hi)):
        q = np.flatnonzero(count)
        reps = count[q]
        offs = np.arange(reps.sum()) - np.repeat(np.cumsum(reps) - reps, reps)
        q_idx.append(np.repeat(q, reps))
        r_idx.append(np.repeat(start[q], reps) + offs)
    q, r = np.concatenate(q_idx), np.concatenate(r_idx)
    fp = p[q]
    pts = np.stack([xs[c[q]], r * float(step), np.ones(len(r))], 1)
    inside = np.zeros(len(r), dtype=bool)
    order = np.argsort(fp, kind="stable")
    bounds = np.flatnonzero(np.diff(fp[order])) + 1
    for sel in np.split(order, bounds):
        k = int(fp[sel[0]])
        inside[sel] = inside_patch(pts[sel] @ homographies(np.array([k]))[0].T, (int(sizes[k, 0]), int(sizes[k, 1])))
    lo, hi = lo.copy(), hi.copy()
    np.minimum.at(lo, q, np.where(inside, r, rows))
    np.maximum.at(hi, q, np.where(inside, r, -1))
    return p, c, np.where(hi >= lo, lo, rows), hi


def _layouts_spans(K_image, image_size, step: int, layouts: Sequence[tuple[PatchShape, np.ndarray]]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``_spans`` of the footprints of many planned layouts (shape, centres (n, 2)): (layout, column, lo, hi) per
    pair of a patch and a column it reaches."""
    owner = np.concatenate([np.full(len(cs), k) for k, (_, cs) in enumerate(layouts)])
    local = np.concatenate([np.arange(len(cs)) for _, cs in layouts])
    centers = np.concatenate([cs for _, cs in layouts])
    size = np.concatenate([np.tile(np.asarray(sh.size, np.float64), (len(cs), 1)) for sh, cs in layouts])
    focal = np.concatenate([np.full(len(cs), sh.focal) for sh, cs in layouts])
    h, w = size[:, 0], size[:, 1]
    pts = np.stack([np.stack([-0.5 + 0 * w, w - 0.5, w - 0.5, -0.5 + 0 * w], 1),
                    np.stack([-0.5 + 0 * h, -0.5 + 0 * h, h - 0.5, h - 0.5], 1)], -1)
    corners = np.empty(pts.shape)
    groups: dict[tuple, list[int]] = {}
    for k, (sh, _) in enumerate(layouts):
        groups.setdefault((sh.method, sh.rotation), []).append(k)
    for (method, rotation), ks in groups.items():
        sel = np.isin(owner, ks)
        x, y, _ = footprint_points(K_image, centers[sel], pts[sel], focal[sel], size[sel], method, rotation)
        corners[sel] = np.stack([x, y], -1)
    inverses: dict[int, np.ndarray] = {}

    def homographies(p: np.ndarray) -> np.ndarray:
        out = []
        for g in p:
            k = int(owner[g])
            if k not in inverses:
                inverses[k] = np.linalg.inv(patch_to_image(K_image, layouts[k][1], layouts[k][0]))
            out.append(inverses[k][local[g]])
        return np.stack(out)

    p, c, lo, hi = _spans(image_size, step, corners, homographies, size)
    return owner[p], c, lo, hi


def coverages(K_image, image_size, step: int, layouts: Sequence[tuple[PatchShape, np.ndarray]]) -> list[float]:
    """The share of the ``step`` grid that each of many layouts (shape, centres (n, 2)) sees, counted per column."""
    if not layouts:
        return []
    owner, c, lo, hi = _layouts_spans(K_image, image_size, step, layouts)
    rows, cols = len(range(0, image_size[0], step)), len(range(0, image_size[1], step))
    counts = union_sizes(owner * cols + c, lo, hi, len(layouts) * cols, rows).reshape(len(layouts), cols).sum(axis=1)
    return [float(v / (rows * cols)) for v in counts]


def seen_map(K_image, image_size, step: int, shape: PatchShape, centers: np.ndarray) -> np.ndarray:
    """The grid points of ``step`` that a layout (shape, centres (n, 2)) sees, a (rows, cols) bool map, from the
    per-column spans."""
    _, c, lo, hi = _layouts_spans(K_image, image_size, step, [(shape, centers)])
    return pair_union_mask(c, lo, hi, len(range(0, image_size[0], step)), len(range(0, image_size[1], step)))


def layout_coverage(layout: PatchLayout, step: int = 1) -> float:
    """``coverage_mask(layout, step).mean()`` of a homography layout, counted per column instead of rasterised."""
    return patches_coverage(layout.image_size, layout.patches, step)


def patches_coverage(image_size: tuple[int, int], patches: Sequence[PatchCamera], step: int = 1) -> float:
    """``layout_coverage`` of the homography patches of an image of ``image_size`` (H, W)."""
    size = np.array([p.size for p in patches], np.float64)
    Hs = np.stack([p.H for p in patches])
    corners = []
    for p, Hm in zip(patches, Hs):
        c = np.concatenate([patch_corners(p.size), np.ones((4, 1))], 1)
        q = c @ np.linalg.inv(Hm).T
        corners.append(q[:, :2] / q[:, 2:3])
    _, col, lo, hi = _spans(image_size, step, np.stack(corners), lambda p: Hs[p], size)
    rows, cols = len(range(0, image_size[0], step)), len(range(0, image_size[1], step))
    return float(union_sizes(col, lo, hi, cols, rows).sum() / (rows * cols))


def enclosed_holes(seen: np.ndarray) -> int:
    """Pixels of a (H, W) coverage map that no patch sees yet are enclosed by seen pixels."""
    n, labels = cv2.connectedComponents((~seen).astype(np.uint8), connectivity=4)
    on_border = np.zeros(n, dtype=bool)
    on_border[np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])] = True
    return int((~on_border[labels] & ~seen).sum())
