"""The pinhole planner: the patch cameras of a pinhole source, chosen for the largest covered area.

Centres lie on ``rows`` horizontal lines, uniformly spaced from the leftmost to the rightmost admissible centre
(``intervals``); n per row is the smallest count whose adjacent footprints overlap along the row. What the
caller leaves free (f' unless fixed; h and w within the constraints; the row; n) is searched: every candidate
shape (``_candidate_shapes``) is placed at the middle row and scored by its coverage on a grid of pixels
(``coverage``); the ``_REFINED`` best are refined (one row: a coarse then a fine scan of rows; several rows:
their spread, with no enclosed hole), and among layouts within ``COVERAGE_TOLERANCE`` of the best coverage the
one without a resize before the network, f' nearest f, aspect nearest ``PREFERRED_ASPECT``, taller, wins.

Convention: image pixels with integer centres; K_image float64 3x3; centres (n, 2) image pixels (x, y); patch
sizes (h, w); f' in patch pixels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Optional

import numpy as np

from ..model.constraints import InputConstraints
from ..model.model_input import plan_model_input
from ..options import Method, Rotation
from .coverage import coverages, enclosed_holes, patches_coverage, seen_map
from .footprints import PatchShape, footprint_points, map_points, patch_to_image
from .geometry import patch_corners
from .intervals import line_intervals
from .patch import PatchLayout, make_patch

__all__ = ["plan_pinhole_layout", "DEFAULT_ASPECTS", "PREFERRED_ASPECT", "COVERAGE_TOLERANCE"]

#: Patch aspect ratios W/H tried when the constraints leave the aspect free (the paper's 5.5: about 1.5).
DEFAULT_ASPECTS = (1.0, 1.25, 1.5, 1.75, 2.0)
PREFERRED_ASPECT = 1.5
#: Layouts whose coverage is within this of the best are equivalent; ties go to f' = f, then aspect 1.5.
COVERAGE_TOLERANCE = 0.005
_MAX_PATCHES_PER_ROW = 256
#: Shapes whose row is searched after ranking at the default row.
_REFINED = 6
#: The row spreads (share of the admissible centre rows) that layouts of several rows try.
_SPREADS = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def plan_pinhole_layout(image_size: tuple[int, int], K_image: np.ndarray, c: InputConstraints, method: Method,
                        patch_size: Optional[tuple[int, int]], num_patches: Optional[int], focal: Optional[float],
                        rows: int, padding: float, rotation: Rotation, budget: Optional[int], default_budget: bool
                        ) -> PatchLayout:
    """The layout of a pinhole source (module docstring), its arguments checked. ``budget`` bounds the pixels of a
    planned patch; ``default_budget``: it is the default bound, which keeps f' = f unless it binds there and then
    adds a note. ``method="full"`` is one patch, the whole image. The layout has no ``model_view`` (the caller's)."""
    if method == "full":
        H_img, W_img = image_size
        patch = make_patch(K_image, ((W_img - 1) / 2, (H_img - 1) / 2), image_size, method="crop")
        return PatchLayout(image_size, K_image, (patch,), "full", rotation, 0.0, 1.0)
    over: list[int] = []
    if default_budget:
        # the default bound keeps f' = f unless it binds there: then f' may be lowered to cover the image
        shapes = _candidate_shapes(K_image, image_size, c, method, patch_size, focal, rotation, rows, budget, over,
                                   "none")
        if over:
            shapes = _candidate_shapes(K_image, image_size, c, method, patch_size, focal, rotation, rows, budget, [],
                                       "lower")
    else:
        shapes = _candidate_shapes(K_image, image_size, c, method, patch_size, focal, rotation, rows, budget, over)
    step = max(1, min(image_size) // 48)
    f_img = float(K_image[1, 1])
    placed = _place_many(K_image, image_size, padding, rows, num_patches, [(sh, None, 0.7) for sh in shapes])
    kept = [(sh, cs) for sh, cs in zip(shapes, placed) if cs is not None]
    scored = [(cov, sh, cs) for cov, (sh, cs) in zip(coverages(K_image, image_size, step, kept), kept)]
    if not scored:
        raise ValueError(_no_footprint_message(image_size, K_image, shapes, padding, method))
    scored.sort(key=lambda s: -s[0])
    refine = _best_rows if rows == 1 else _best_spreads
    scored = refine(K_image, image_size, padding, num_patches, scored[:_REFINED], step, rows)
    scored = [(cov, _preference(sh, c, f_img), sh, cs) for cov, sh, cs in scored]
    scored = [s for s in scored if s[0] >= 0]
    if not scored:
        raise ValueError(f"no admissible layout of {rows} rows without enclosed holes for the {image_size[0]}x"
                         f"{image_size[1]} image: use fewer rows or a taller patch_size")
    best_cov = max(s[0] for s in scored)
    pool = [s for s in scored if s[0] >= best_cov - COVERAGE_TOLERANCE]
    _, _, shape, centers = min(pool, key=lambda s: (s[1], -s[0]))
    patches = tuple(make_patch(K_image, (cx_, cy_), shape.size, method=method, focal=shape.focal, rotation=rotation)
                    for cx_, cy_ in centers)
    notes: tuple[str, ...] = ()
    if default_budget and over:
        h, w = shape.size
        notes = (f"no constraint bounds the patch size, so patches were kept to at most {budget:,} pixels "
                 f"(DEFAULT_MAX_PATCH_PIXELS; this layout: {h}x{w} = {h * w:,} pixels at f'={shape.focal:.1f}, where "
                 f"patches of up to {max(over):,} pixels were possible): pass max_patch_pixels=None to lift the bound, "
                 "a pixel count to set it, patch_size, or constraints with a pixel_budget",)
    # every pixel up to about 1 Mpx, a regular sample of them above (a full-resolution mask of an 8000x8000
    # image took over a minute and 1.5 GB)
    cov_step = max(1, int(math.sqrt(image_size[0] * image_size[1] / 1e6)))
    return PatchLayout(image_size, K_image, patches, method, rotation, float(padding),
                       patches_coverage(image_size, patches, cov_step), notes=notes)


def _candidate_shapes(
    K_image: np.ndarray, image_size: tuple[int, int], c: InputConstraints, method: Method,
    patch_size: Optional[tuple[int, int]], focal: Optional[float], rotation: Rotation, rows: int = 1,
    budget: Optional[int] = None, over: Optional[list[int]] = None, budget_focals: str = "free",
) -> list[PatchShape]:
    """The (size, focal) pairs the planner scores. ``budget``: at most that many pixels per patch (sizes
    above it are left out, their pixel counts appended to ``over``; sizes at the budget are added), with f'
    searched too where nothing fixes it (``budget_focals``: "free", "lower" only f' <= f, "none" f' = f)."""
    f_img = float(K_image[1, 1])
    H_img, W_img = image_size
    if method == "crop":
        focals = [f_img]
    elif focal is not None:
        focals = [float(focal)]
    elif c.render_focal is not None:
        focals = [c.render_focal]
    elif c.pixel_range is not None or c.input_size is not None or (budget is not None and budget_focals != "none"):
        scales = {0.625, 0.8, 1.0, 1.25, 1.6}
        if budget is not None and budget_focals == "lower" and c.pixel_range is None and c.input_size is None:
            scales = {0.625, 0.8, 1.0}
        if budget is not None:
            # the focals at which one to three patches of the budget hold as many pixels as the image
            scales |= {min(1.6, max(0.05, round(math.sqrt(k * budget / (H_img * W_img)), 3))) for k in (1, 2, 3)}
        focals = [f_img * s for s in sorted(scales) if budget_focals != "lower" or s <= 1.0]
    else:
        focals = [f_img]
    if patch_size is None and c.input_size is not None and c.render_focal is not None and method == "warp":
        patch_size = c.input_size  # any other size would be resized and change the focal the model sees
    if patch_size is not None:
        return [PatchShape(method, patch_size, f, rotation) for f in focals]
    fy, fx = float(K_image[1, 1]), float(K_image[0, 0])
    cy, cx = float(K_image[1, 2]), float(K_image[0, 2])
    vfov = math.atan((cy + 0.5) / fy) + math.atan((H_img - 0.5 - cy) / fy)
    hfov = math.atan((cx + 0.5) / fx) + math.atan((W_img - 0.5 - cx) / fx)
    if c.input_size is not None:
        aspects = [c.input_size[1] / c.input_size[0]]
    elif c.aspect_range is not None:
        lo, hi = c.aspect_range
        aspects = sorted({min(max(a, lo), hi) for a in DEFAULT_ASPECTS} | ({lo} if hi < 1 else set()))
    else:
        aspects = list(DEFAULT_ASPECTS)
    shapes = []
    stride = 1 if c.input_size is not None else c.stride
    for f in focals:
        if method == "crop":
            h_max, w_max = H_img, W_img
        else:
            h_max = int(2 * f * math.tan(min(vfov, math.pi * 0.95) / 2))
            w_max = int(2 * f * math.tan(min(hfov, math.pi * 0.95) / 2))
        h_max = (h_max // stride) * stride
        if h_max < stride:
            continue
        hs = sorted({_round_to(h_max * t, stride) for t in np.linspace(0.4 / rows, 1.0, 13)})
        sizes = [(h, _round_to(h * a, stride)) for h in hs if h <= h_max for a in aspects]
        if budget is not None:
            for a in aspects:  # the largest patch of each aspect under the budget
                h = int(math.sqrt(budget / a)) // stride * stride
                w = int(budget / h) // stride * stride if h >= stride else 0
                w = min(w, _round_to(h * a, stride))
                if stride <= h <= h_max and w >= stride:
                    sizes.append((h, w))
        if c.input_size is not None and c.input_size[0] <= h_max:
            sizes.append(tuple(c.input_size))  # rendered at the input size: no resize
        for h, w in dict.fromkeys(sizes):
            if w <= w_max and not c.size_violations((h, w)):
                if budget is not None and h * w > budget:
                    if over is not None:
                        over.append(h * w)
                    continue
                shapes.append(PatchShape(method, (h, w), f, rotation))
    return shapes


def _round_to(v: float, stride: int) -> int:
    return max(stride, int(round(v / stride)) * stride)


def _place_many(K_image, image_size, padding, rows: int, num_patches: Optional[int],
                requests: Sequence[tuple[PatchShape, Optional[float], float]]) -> list[Optional[np.ndarray]]:
    """Centres (n, 2) of each of many (shape, row_y, spread) requests, or None where a row has no admissible
    centre: one row at ``row_y`` (default the middle of the admissible column), or ``rows`` rows over ``spread``
    of the admissible column; their intervals and rows solved together."""
    cols = line_intervals(K_image, image_size, padding,
                      [(sh, "y", _principal_column(K_image, image_size)) for sh, _, _ in dict.fromkeys(
                          (sh, None, 0.0) for sh, _, _ in requests)])
    col_of = dict(zip(dict.fromkeys(sh for sh, _, _ in requests), cols))
    row_ys: list[Optional[list[float]]] = []
    for sh, row_y, spread in requests:
        col = col_of[sh]
        if col is None:
            row_ys.append(None)
        elif rows == 1:
            row_ys.append([min(max((col[0] + col[1]) / 2 if row_y is None else row_y, col[0]), col[1])])
        else:
            mid, half = (col[0] + col[1]) / 2, spread * (col[1] - col[0]) / 2
            row_ys.append(list(np.linspace(mid - half, mid + half, rows)))
    flat = [(sh, y) for (sh, _, _), ys in zip(requests, row_ys) if ys is not None for y in ys]
    ivs = iter(line_intervals(K_image, image_size, padding, [(sh, "x", y) for sh, y in flat]))
    per_request = []
    for ys in row_ys:
        got = None if ys is None else [next(ivs) for _ in ys]
        per_request.append(None if got is None or any(iv is None for iv in got) else got)
    items = [(sh, iv, y) for (sh, _, _), ys, got in zip(requests, row_ys, per_request) if got is not None
             for y, iv in zip(ys, got)]
    rows_out = iter(_row_centers_many(K_image, items, num_patches))
    return [None if got is None else np.concatenate([next(rows_out) for _ in got]) for got in per_request]


def _principal_column(K_image, image_size) -> float:
    return min(max(float(K_image[0, 2]), 0.0), image_size[1] - 1.0)


def _row_centers_many(K_image, items: Sequence[tuple[PatchShape, tuple[float, float], float]], n: Optional[int]
                      ) -> list[np.ndarray]:
    """Centres (n, 2) of each of many (shape, interval, y) rows: ``n`` per row, or where ``n`` is None one where
    the interval is under a pixel long, else the smallest count from 2 up to ``_MAX_PATCHES_PER_ROW`` whose
    adjacent footprints overlap along the row (``_first_overlapping``), spaced evenly over the interval."""
    counts = [1 if n is None and hi - lo < 1.0 else (n if n is not None else 0) for _, (lo, hi), _ in items]
    todo = [i for i, c in enumerate(counts) if c == 0]
    first = 2
    while todo and first <= _MAX_PATCHES_PER_ROW:
        last = min(_MAX_PATCHES_PER_ROW, first + 14 if first == 2 else 2 * first)
        ns = np.arange(first, last + 1)
        found = _first_overlapping(K_image, [items[i] for i in todo], ns)
        for i, k in zip(todo, found):
            if k >= 0:
                counts[i] = int(ns[k])
        todo = [i for i in todo if counts[i] == 0]
        first = last + 1
    for i in todo:
        counts[i] = _MAX_PATCHES_PER_ROW
    if not items:
        return []
    cnt = np.array(counts)
    lo = np.array([iv[0] for _, iv, _ in items])
    hi = np.array([iv[1] for _, iv, _ in items])
    ys = np.repeat(np.array([y for _, _, y in items], np.float64), cnt)
    xs = _linspaces(lo, hi, cnt)
    one = np.repeat(cnt == 1, cnt)
    xs[one] = ((lo + hi) / 2)[cnt == 1]
    centers = np.stack([xs, ys], 1)
    return np.split(centers, np.cumsum(cnt)[:-1])


def _linspaces(lo: np.ndarray, hi: np.ndarray, n: np.ndarray) -> np.ndarray:
    """``np.linspace(lo[i], hi[i], n[i])`` for every i, concatenated: the same floats (n >= 1)."""
    k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    div = np.maximum(n - 1, 1).astype(np.float64)
    delta = hi - lo
    step = delta / div
    kf = k.astype(np.float64)
    zero = np.repeat(step == 0, n)
    out = np.where(zero, kf / np.repeat(div, n) * np.repeat(delta, n), kf * np.repeat(step, n))
    out = out + np.repeat(lo, n)
    last = np.cumsum(n) - 1
    out[last[n > 1]] = hi[n > 1]
    return out


def _first_overlapping(K_image, items: Sequence[tuple[PatchShape, tuple[float, float], float]], ns: np.ndarray
                       ) -> list[int]:
    """Per row, the index into ``ns`` of the first patch count whose adjacent footprints overlap along the row
    (the right end of each footprint's crossing of the row beyond the left end of the next one's), or -1: decided
    in closed form, and by ``_row_extent`` where that leaves one undecided."""
    seg = np.concatenate([[0], np.cumsum(ns)])
    pair = np.concatenate([np.arange(seg[k], seg[k + 1] - 1) for k in range(len(ns))])
    found = [-1] * len(items)
    groups: dict[tuple, list[int]] = {}
    for i, (sh, _, _) in enumerate(items):
        groups.setdefault((sh.method, sh.rotation), []).append(i)
    for (method, rotation), idx in groups.items():
        t = np.concatenate([np.arange(k) / (k - 1) for k in ns])
        lo = np.array([items[i][1][0] for i in idx])
        hi = np.array([items[i][1][1] for i in idx])
        xs = lo[:, None] + t * (hi - lo)[:, None]
        ys = np.array([items[i][2] for i in idx])
        centers = np.stack([xs, np.broadcast_to(ys[:, None], xs.shape)], -1)
        size = np.array([items[i][0].size for i in idx], np.float64)
        focal = np.array([items[i][0].focal for i in idx], np.float64)
        h, w = size[:, 0], size[:, 1]
        corners = np.stack([np.stack([-0.5 + 0 * w, w - 0.5, w - 0.5, -0.5 + 0 * w], 1),
                            np.stack([-0.5 + 0 * h, -0.5 + 0 * h, h - 0.5, h - 0.5], 1)], -1)[:, None]
        x, y, _ = footprint_points(K_image, centers, corners, focal[:, None], size[:, None], method, rotation)
        left, right = _crossings(x, y, ys[:, None, None])
        gap = right[:, pair] - left[:, pair + 1]
        low = np.minimum.reduceat(gap, seg[:-1] - np.arange(len(ns)), axis=1)
        sure, unsure = low > 1e-6, (low >= -1e-6) & (low <= 1e-6)
        cand = sure | unsure
        kfirst = np.argmax(cand, axis=1)
        direct = cand.any(axis=1) & sure[np.arange(len(idx)), kfirst]
        for j in np.flatnonzero(direct):
            found[idx[j]] = int(kfirst[j])
        for j in np.flatnonzero(cand.any(axis=1) & ~direct):
            i = idx[j]
            for k in np.flatnonzero(cand[j]):
                if sure[j, k]:
                    found[i] = int(k)
                    break
                sh, (lo, hi), yy = items[i]
                le, ri = _row_extent(K_image, np.stack([np.linspace(lo, hi, ns[k]), np.full(ns[k], yy)], 1), sh, yy)
                if np.all(ri[:-1] > le[1:]):
                    found[i] = int(k)
                    break
    return found


def _row_extent(K_image, centers: np.ndarray, shape: PatchShape, y: float) -> tuple[np.ndarray, np.ndarray]:
    """Left and right x where each footprint's quadrilateral crosses the image row y."""
    M = patch_to_image(K_image, centers, shape)
    c = np.concatenate([patch_corners(shape.size), np.ones((4, 1))], axis=1)
    xy, _ = map_points(M, c)
    a, b = xy, np.roll(xy, -1, axis=1)
    dy = b[..., 1] - a[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (y - a[..., 1]) / dy
    hit = (t >= 0) & (t <= 1) & (dy != 0)
    x = a[..., 0] + t * (b[..., 0] - a[..., 0])
    left = np.where(hit, x, np.inf).min(axis=1)
    right = np.where(hit, x, -np.inf).max(axis=1)
    return left, right


def _crossings(x: np.ndarray, y: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left and right x where quadrilaterals (corners x, y (..., 4)) cross the image row ``row``, as ``_row_extent``
    (the same floats)."""
    ax, ay = x, y
    bx, by = np.roll(x, -1, axis=-1), np.roll(y, -1, axis=-1)
    dy = by - ay
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (row - ay) / dy
    hit = (t >= 0) & (t <= 1) & (dy != 0)
    xc = ax + t * (bx - ax)
    return np.where(hit, xc, np.inf).min(axis=-1), np.where(hit, xc, -np.inf).max(axis=-1)


def _preference(shape: PatchShape, c: InputConstraints, f_img: float) -> tuple:
    """How layouts of equal coverage are ranked: no resize before the network, f' nearest f, aspect
    nearest 1.5, taller patches."""
    h, w = shape.size
    resize = not plan_model_input(shape.size, c).is_identity
    return resize, abs(math.log(shape.focal / f_img)), abs(w / h - PREFERRED_ASPECT), -h


def _best_spreads(K_image, image_size, padding, num_patches, top, step: int, rows: int) -> list[tuple]:
    """(coverage, shape, centres) per ranked (coverage, shape, centres) of several rows: the best spacing of the
    rows whose layout has no enclosed hole (on the grid of every second pixel), coverage -1 when none has."""
    requests = [(sh, None, spread) for _, sh, _ in top for spread in _SPREADS]
    placed = _place_many(K_image, image_size, padding, rows, num_patches, requests)
    kept = [(req[0], cand) for req, cand in zip(requests, placed) if cand is not None]
    covs = iter(coverages(K_image, image_size, step, kept))
    out = []
    for k, (_, shape, centers) in enumerate(top):
        options = [(next(covs), cand) for cand in placed[k * len(_SPREADS): (k + 1) * len(_SPREADS)]
                   if cand is not None]
        for cov, cand in sorted(options, key=lambda o: -o[0])[:3]:
            if not enclosed_holes(seen_map(K_image, image_size, 2, shape, cand)):
                out.append((cov, shape, cand))
                break
        else:
            out.append((-1.0, shape, centers))
    return out


def _best_rows(K_image, image_size, padding, num_patches, top, step: int, rows: int = 1) -> list[tuple]:
    """(coverage, shape, centres) per ranked (coverage, shape, centres) of one row: the best row, a coarse then a
    fine scan of 9 rows over the admissible centre rows (a row wins when it adds more than 1e-4)."""
    best = list(top)
    cols = line_intervals(K_image, image_size, padding, [(sh, "y", _principal_column(K_image, image_size))
                                                     for _, sh, _ in top])
    live = [k for k, col in enumerate(cols) if col is not None and col[1] - col[0] >= 1]
    bounds = {k: cols[k] for k in live}
    for _ in range(2):
        ys = {k: np.linspace(bounds[k][0], bounds[k][1], 9) for k in live}
        requests = [(top[k][1], float(y), 0.7) for k in live for y in ys[k]]
        placed = _place_many(K_image, image_size, padding, 1, num_patches, requests)
        kept = [(req[0], cand) for req, cand in zip(requests, placed) if cand is not None]
        covs = iter(coverages(K_image, image_size, step, kept))
        placed_it = iter(placed)
        for k in live:
            shape = top[k][1]
            for cand in (next(placed_it) for _ in ys[k]):
                if cand is None:
                    continue
                cov = next(covs)
                if cov > best[k][0] + 1e-4:
                    best[k] = (cov, shape, cand)
            lo, hi = bounds[k]
            y0, dy = best[k][2][0, 1], (hi - lo) / 8
            bounds[k] = (max(cols[k][0], y0 - dy), min(cols[k][1], y0 + dy))
    return best


def _no_footprint_message(image_size, K_image, shapes: Sequence[PatchShape], padding: float, method: Method) -> str:
    H_img, W_img = image_size
    if not shapes:
        return (f"no admissible footprint: no patch size satisfies the constraints for the {H_img}x{W_img} "
                f"image (fy={K_image[1, 1]:.1f})")
    tried = ", ".join(f"{s.size[0]}x{s.size[1]} at f'={s.focal:.1f}" for s in shapes[:4])
    more = f" and {len(shapes) - 4} more" if len(shapes) > 4 else ""
    return (f"no admissible footprint: no {method} patch ({tried}{more}) fits inside the {H_img}x{W_img} image "
            f"(fy={K_image[1, 1]:.1f}, padding={padding}); a patch of height h at f' fits only if "
            f"h / f' <= about {H_img / K_image[1, 1]:.3f}: use a smaller patch, a larger focal or padding > 0")
