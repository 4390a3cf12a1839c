"""Patch cameras and the layout planner (seed paper section 4.1, DESIGN.md "Layout").

Convention: image pixels with integer centres; patch centres (x, y) in image pixels; sizes (h, w);
K, R, H float64 3x3 with R = R_patch_from_image and H = K_patch R K_image^-1 (image to patch).
"""

from __future__ import annotations

import math
import threading
import warnings
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Optional, Union

import cv2
import numpy as np

from .camera import Intrinsics
from .cameras import Camera, as_camera
from .constraints import InputConstraints
from .fov import DEFAULT_UNDISTORT_FOV, plan_fov_layout
from .geometry import (
    DEFAULT_DOWN,
    Rotation,
    homography_image_to_patch,
    patch_corners,
    patch_intrinsics,
    rotation_toward,
    rotations_toward,
    rotations_z,
)
from .model_input import plan_model_input
from .patch_camera import Method, PatchCamera, PatchLayout

__all__ = ["Method", "PatchCamera", "PatchLayout", "plan_layout", "make_patch", "admissible", "coverage_mask",
           "enclosed_holes", "input_scale", "DEFAULT_MAX_PATCH_PIXELS"]


#: Patch aspect ratios W/H tried when the constraints leave the aspect free (the paper's 5.5: about 1.5).
DEFAULT_ASPECTS = (1.0, 1.25, 1.5, 1.75, 2.0)
PREFERRED_ASPECT = 1.5
#: Layouts whose coverage is within this of the best are equivalent; ties go to f' = f, then aspect 1.5.
COVERAGE_TOLERANCE = 0.005
#: Pixels per patch when nothing else bounds the patch (no ``pixel_budget``, ``pixel_range`` or ``input_size``
#: in the constraints, no ``patch_size``): ``max_patch_pixels="auto"`` plans under it and warns when it binds.
DEFAULT_MAX_PATCH_PIXELS = 500_000
_ROW_SAMPLES = 129
_MAX_PATCHES_PER_ROW = 256
#: Shapes whose row is searched after ranking at the default row.
_REFINED = 6
_REFINE_STEPS = 3
_REFINE_SAMPLES = 33


def make_patch(
    K_image: np.ndarray, center: tuple[float, float], size: tuple[int, int], *, method: Method = "warp",
    focal: Optional[float] = None, rotation: Rotation = "upright", roll: float = 0.0,
) -> PatchCamera:
    """The patch camera of one patch centred at image point ``center``.

    Convention: warp patches get K_patch of DESIGN.md (principal point ((w-1)/2, (h-1)/2), focal
    f', default the image fy) and R = R_z(roll) R_toward: ``roll`` (radians) turns the patch about its
    optical axis after it is aimed at the centre (R_z(a) = [[cos a, -sin a, 0], [sin a, cos a, 0],
    [0, 0, 1]]; with y down a positive roll turns the content clockwise on screen), a training
    augmentation that keeps one resampling. Crop patches snap the centre so that the patch's top-left
    pixel is the integer image pixel (x0, y0), with K_patch = K.cropped(x0, y0), R = I (no roll).
    """
    K_image = np.asarray(K_image, np.float64)
    h, w = size
    if method == "warp":
        f = float(K_image[1, 1]) if focal is None else float(focal)
        K_patch = patch_intrinsics(size, f)
        R = rotations_z(np.array([float(roll)]))[0] @ rotation_toward(K_image, center, rotation)
        return PatchCamera((float(center[0]), float(center[1])), (h, w), K_patch, R,
                           homography_image_to_patch(K_patch, R, K_image))
    if roll != 0.0:
        raise ValueError(f"roll needs method='warp' (a crop has R = I), got roll={roll!r} with method={method!r}")
    x0 = int(math.floor(center[0] - (w - 1) / 2 + 0.5))
    y0 = int(math.floor(center[1] - (h - 1) / 2 + 0.5))
    K_patch = Intrinsics.from_matrix(K_image).cropped(x0, y0).numpy()
    H = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])  # = K_patch K_image^-1, exactly
    return PatchCamera((x0 + (w - 1) / 2, y0 + (h - 1) / 2), (h, w), K_patch, np.eye(3), H, crop_offset=(x0, y0))


def coverage_mask(layout: PatchLayout, step: int = 1) -> np.ndarray:
    """Boolean map of the image pixels (every ``step``-th) that some patch sees, (H // step, W // step)."""
    H_img, W_img = layout.image_size
    ys = np.arange(0, H_img, step, dtype=np.float64)
    xs = np.arange(0, W_img, step, dtype=np.float64)
    X, Y = np.meshgrid(xs, ys)
    pts = np.stack([X, Y, np.ones_like(X)], axis=-1)
    seen = np.zeros(X.shape, dtype=bool)
    for p in layout.patches:
        seen |= _inside_patch(pts @ p.H.T, p.size)
    return seen


def _inside_patch(q: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    h, w = size
    z = q[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = q[..., 0] / z
        v = q[..., 1] / z
    return (z > 0) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)


# ---------------------------------------------------------------------------------------------
# Vectorised footprints for the planner: many centres of one (size, focal) at once.


@dataclass(frozen=True)
class _Shape:
    method: Method
    size: tuple[int, int]
    focal: float
    rotation: Rotation


def _patch_to_image(K_image: np.ndarray, centers: np.ndarray, shape: _Shape,
                    roll: Optional[np.ndarray] = None) -> np.ndarray:
    """(M, 3, 3) maps patch pixels -> image pixels (H^-1) for M centres (and M rolls, radians)."""
    h, w = shape.size
    if shape.method == "crop":
        x0 = np.floor(centers[:, 0] - (w - 1) / 2 + 0.5)
        y0 = np.floor(centers[:, 1] - (h - 1) / 2 + 0.5)
        M = np.tile(np.eye(3), (len(centers), 1, 1))
        M[:, 0, 2], M[:, 1, 2] = x0, y0
        return M
    Kp_inv = np.linalg.inv(patch_intrinsics(shape.size, shape.focal))
    R = rotations_toward(K_image, centers, shape.rotation)
    if roll is not None:
        R = rotations_z(np.asarray(roll, np.float64)) @ R
    return K_image @ np.transpose(R, (0, 2, 1)) @ Kp_inv


def _map(M: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q = np.einsum("mij,pj->mpi", M, pts)
    z = q[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[..., :2] / z[..., None], z


def admissible(
    K_image: np.ndarray, image_size: tuple[int, int], centers: np.ndarray, size: tuple[int, int], *,
    method: Method = "warp", focal: Optional[float] = None, rotation: Rotation = "upright", padding: float = 0.0,
    roll: Optional[np.ndarray] = None,
) -> np.ndarray:
    """Which of M patch centres (M, 2) (image pixels) are admissible for patches of ``size`` = (h, w): (M,) bool.

    Convention: the layout's rule (DESIGN.md "Layout"): with ``padding`` 0 the footprint (the four
    patch corners mapped into the image) lies inside [-0.5, W - 0.5] x [-0.5, H - 0.5] and in front of
    the camera; with ``padding`` > 0 at most that fraction of the patch (a 12 x 12 grid of patch
    points) falls outside. ``focal`` defaults to the image fy; ``roll`` (M,) radians as in ``make_patch``.
    """
    centers = np.asarray(centers, np.float64).reshape(-1, 2)
    f = float(np.asarray(K_image)[1, 1]) if focal is None or method == "crop" else float(focal)
    if roll is not None:
        roll = np.broadcast_to(np.asarray(roll, np.float64), (len(centers),))
        if method == "crop" and np.any(roll != 0):
            raise ValueError("roll needs method='warp' (a crop has R = I)")
    return _admissible(np.asarray(K_image, np.float64), image_size, centers,
                       _Shape(method, (int(size[0]), int(size[1])), f, rotation), padding, roll)


def _admissible(K_image: np.ndarray, image_size: tuple[int, int], centers: np.ndarray, shape: _Shape,
                padding: float, roll: Optional[np.ndarray] = None) -> np.ndarray:
    H_img, W_img = image_size
    M = _patch_to_image(K_image, centers, shape, roll if shape.method == "warp" else None)
    if padding <= 0:
        c = np.concatenate([patch_corners(shape.size), np.ones((4, 1))], axis=1)
        xy, z = _map(M, c)
        tol = 1e-6
        ok = np.all(z > 0, axis=1)
        ok &= np.all((xy[..., 0] >= -0.5 - tol) & (xy[..., 0] <= W_img - 0.5 + tol), axis=1)
        ok &= np.all((xy[..., 1] >= -0.5 - tol) & (xy[..., 1] <= H_img - 0.5 + tol), axis=1)
        return ok
    h, w = shape.size
    n = 12
    gy = (np.arange(n) + 0.5) / n * h - 0.5
    gx = (np.arange(n) + 0.5) / n * w - 0.5
    X, Y = np.meshgrid(gx, gy)
    g = np.stack([X.ravel(), Y.ravel(), np.ones(X.size)], axis=1)
    xy, z = _map(M, g)
    inside = (z > 0) & (xy[..., 0] >= -0.5) & (xy[..., 0] <= W_img - 0.5) & (xy[..., 1] >= -0.5) & (xy[..., 1] <= H_img - 0.5)
    return 1.0 - inside.mean(axis=1) <= padding + 1e-9


#: ``_interval`` results by (K, image size, shape, padding, line): a plan asks for the same column and rows many
#: times (the row search, every spread of several rows), and the answer depends on nothing else.
_INTERVALS: OrderedDict[tuple, Optional[tuple[float, float]]] = OrderedDict()
_INTERVALS_LOCK = threading.Lock()
_INTERVALS_SIZE = 4096


def _interval(K_image, image_size, shape, padding, *, along: Literal["x", "y"], at: float) -> Optional[tuple[float, float]]:
    """The admissible range of centres along a row (along="x", y = at) or a column (x = at), memoised."""
    key = (np.asarray(K_image, np.float64).tobytes(), tuple(image_size), shape, float(padding), along, float(at))
    with _INTERVALS_LOCK:
        if key in _INTERVALS:
            _INTERVALS.move_to_end(key)
            return _INTERVALS[key]
    value = _solve_interval(K_image, image_size, shape, padding, along=along, at=at)
    with _INTERVALS_LOCK:
        _INTERVALS[key] = value
        while len(_INTERVALS) > _INTERVALS_SIZE:
            _INTERVALS.popitem(last=False)
    return value


def _solve_interval(K_image, image_size, shape, padding, *, along: Literal["x", "y"], at: float
                    ) -> Optional[tuple[float, float]]:
    H_img, W_img = image_size
    extent = W_img if along == "x" else H_img
    s = np.linspace(-0.5, extent - 0.5, _ROW_SAMPLES)

    def centers(v: np.ndarray) -> np.ndarray:
        other = np.full_like(v, at)
        return np.stack([v, other], 1) if along == "x" else np.stack([other, v], 1)

    ok = _admissible(K_image, image_size, centers(s), shape, padding)
    if not ok.any():
        return None
    idx = np.flatnonzero(ok)
    mid = (extent - 1) / 2
    # the run of admissible samples closest to the middle of the image
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    run = min(runs, key=lambda r: 0.0 if s[r[0]] <= mid <= s[r[-1]] else min(abs(s[r[0]] - mid), abs(s[r[-1]] - mid)))
    lo_in, hi_in = s[run[0]], s[run[-1]]
    lo_out = s[run[0] - 1] if run[0] > 0 else None
    hi_out = s[run[-1] + 1] if run[-1] + 1 < len(s) else None
    ends = np.array([[lo_in, lo_in if lo_out is None else lo_out], [hi_in, hi_in if hi_out is None else hi_out]])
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


def _row_extent(K_image, centers: np.ndarray, shape: _Shape, y: float) -> tuple[np.ndarray, np.ndarray]:
    """Left and right x where each footprint's quadrilateral crosses the image row y."""
    M = _patch_to_image(K_image, centers, shape)
    c = np.concatenate([patch_corners(shape.size), np.ones((4, 1))], axis=1)
    xy, _ = _map(M, c)
    a, b = xy, np.roll(xy, -1, axis=1)
    dy = b[..., 1] - a[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (y - a[..., 1]) / dy
    hit = (t >= 0) & (t <= 1) & (dy != 0)
    x = a[..., 0] + t * (b[..., 0] - a[..., 0])
    left = np.where(hit, x, np.inf).min(axis=1)
    right = np.where(hit, x, -np.inf).max(axis=1)
    return left, right


def _row_centers(K_image, shape: _Shape, interval: tuple[float, float], y: float, n: Optional[int]) -> np.ndarray:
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


def _grid(image_size: tuple[int, int], step: int) -> np.ndarray:
    H_img, W_img = image_size
    X, Y = np.meshgrid(np.arange(0, W_img, step, dtype=np.float64), np.arange(0, H_img, step, dtype=np.float64))
    return np.stack([X.ravel(), Y.ravel(), np.ones(X.size)], axis=1)


def _seen(K_image, shape: _Shape, centers: np.ndarray, grid: np.ndarray) -> np.ndarray:
    H = np.linalg.inv(_patch_to_image(K_image, centers, shape))
    seen = np.zeros(len(grid), dtype=bool)
    for Hi in H:
        seen |= _inside_patch(grid @ Hi.T, shape.size)
    return seen


def _coverage(K_image, shape: _Shape, centers: np.ndarray, grid: np.ndarray) -> float:
    return float(_seen(K_image, shape, centers, grid).mean())


def enclosed_holes(seen: np.ndarray) -> int:
    """Pixels of a (H, W) coverage map that no patch sees yet are enclosed by seen pixels."""
    n, labels = cv2.connectedComponents((~seen).astype(np.uint8), connectivity=4)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    inner = np.isin(labels, border, invert=True) & ~seen
    return int(inner.sum())


def _place(K_image, image_size, shape, padding, rows: int, num_patches: Optional[int],
           row_y: Optional[float], spread: float = 0.7) -> Optional[np.ndarray]:
    """Centres of a layout of this shape, or None when no centre is admissible.

    One row sits at ``row_y``, by default the middle of the admissible centre rows on the
    principal column (where the keystones of the side patches have the most room). Several
    rows are spaced uniformly over ``spread`` of that admissible range, around its middle.
    """
    col = _column_interval(K_image, image_size, shape, padding)
    if col is None:
        return None
    if rows == 1:
        ys = [min(max((col[0] + col[1]) / 2 if row_y is None else row_y, col[0]), col[1])]
    else:
        mid, half = (col[0] + col[1]) / 2, spread * (col[1] - col[0]) / 2
        ys = list(np.linspace(mid - half, mid + half, rows))
    out = []
    for y in ys:
        iv = _interval(K_image, image_size, shape, padding, along="x", at=y)
        if iv is None:
            return None
        out.append(_row_centers(K_image, shape, iv, y, num_patches))
    return np.concatenate(out)


def _column_interval(K_image, image_size, shape, padding) -> Optional[tuple[float, float]]:
    cx = min(max(float(K_image[0, 2]), 0.0), image_size[1] - 1.0)
    return _interval(K_image, image_size, shape, padding, along="y", at=cx)


def _round_to(v: float, stride: int) -> int:
    return max(stride, int(round(v / stride)) * stride)


def _candidate_shapes(
    K_image: np.ndarray, image_size: tuple[int, int], c: InputConstraints, method: Method,
    patch_size: Optional[tuple[int, int]], focal: Optional[float], rotation: Rotation, rows: int = 1,
    budget: Optional[int] = None, over: Optional[list[int]] = None, budget_focals: str = "free",
) -> list[_Shape]:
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
        return [_Shape(method, patch_size, f, rotation) for f in focals]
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
                shapes.append(_Shape(method, (h, w), f, rotation))
    return shapes


def plan_layout(
    image_size: tuple[int, int],
    K,
    *,
    constraints: Optional[InputConstraints] = None,
    method: Method = "warp",
    patch_size: Optional[tuple[int, int]] = None,
    num_patches: Optional[int] = None,
    focal: Optional[float] = None,
    rows: int = 1,
    padding: Optional[float] = None,
    rotation: Rotation = "upright",
    max_patch_pixels: Union[int, Literal["auto"], None] = "auto",
    down=DEFAULT_DOWN,
    undistort_fov: float = DEFAULT_UNDISTORT_FOV,
) -> PatchLayout:
    """Plan the patch cameras for an image of ``image_size`` = (H, W) seen by ``K``.

    ``K`` is a pinhole 3x3 matrix / ``Intrinsics``, or any camera of ``patchwrap.cameras`` (its size must be
    ``image_size``). Pinhole sources (and OpenCV without distortion) are planned as below; other cameras over
    their field of view (``patchwrap.fov``: greedy placement of upright patches about ``down``, the source's +y
    unless gravity is known). ``method="undistort"`` is one rectified square view of ``undistort_fov`` degrees
    along the optical axis; ``"crop"`` and ``"full"`` of a non-pinhole source see it as the pinhole of its
    on-axis resolution (``camera.pinhole_K()``), as users do without patchwrap.

    Centres lie on ``rows`` horizontal lines, uniformly spaced from the leftmost to the rightmost
    admissible centre (the footprint inside the image, or at most ``padding`` of the patch
    outside). What the arguments leave free (f' unless fixed by ``focal`` or the constraints'
    ``render_focal``; h and w within the constraints; the row; n) is searched for the largest
    covered area; n is the smallest count whose adjacent footprints overlap along the row.
    ``method="full"`` is one patch, the whole image.

    ``max_patch_pixels`` bounds the pixels of a planned patch when ``patch_size`` is None: ``"auto"`` uses
    the constraints' ``pixel_budget``; with none, and no ``pixel_range`` or ``input_size`` either, it uses
    ``DEFAULT_MAX_PATCH_PIXELS`` (0.5 Mpx) and warns when that bound changed the layout. A number sets the
    bound; None lifts it. Under a bound and with f' free the planner may lower f' to cover the image.
    """
    layout = _plan_layout(image_size, K, constraints=constraints, method=method, patch_size=patch_size,
                          num_patches=num_patches, focal=focal, rows=rows, padding=padding, rotation=rotation,
                          max_patch_pixels=max_patch_pixels, down=down, undistort_fov=undistort_fov)
    for note in layout.notes:
        warnings.warn(note, UserWarning, stacklevel=2)
    return layout


def input_scale(method: Method, K_image: np.ndarray, constraints: InputConstraints) -> float:
    """Resize factor before the network: warp patches are rendered at the render focal already; the
    whole image (``method="full"``) is resized so that its focal becomes the render focal."""
    if method == "full" and constraints.render_focal is not None:
        return constraints.render_focal / float(K_image[1, 1])
    return 1.0


def _model_view(layout: PatchLayout, c: InputConstraints) -> Optional[tuple[tuple[int, int], tuple[int, int], float]]:
    tf = plan_model_input(layout.patch_size, c, input_scale(layout.method, layout.K, c))
    if tf.is_identity:
        return None
    return tf.resized, tf.input_size, tf.scale[0] * layout.patches[0].focal


def _budget(c: InputConstraints, max_patch_pixels, patch_size, method: Method) -> tuple[Optional[int], bool]:
    """(pixel bound of a planned patch or None, whether it is the default one that warns when it binds)."""
    if patch_size is not None or method == "full" or max_patch_pixels is None:
        return None, False
    if max_patch_pixels != "auto":
        return int(max_patch_pixels), False
    if c.pixel_budget is not None:
        return c.pixel_budget, False
    if c.pixel_range is not None or c.input_size is not None:
        return None, False
    return DEFAULT_MAX_PATCH_PIXELS, True


def _plan_layout(
    image_size, K, *, constraints=None, method: Method = "warp", patch_size=None, num_patches=None, focal=None,
    rows: int = 1, padding: Optional[float] = None, rotation: Rotation = "upright", max_patch_pixels="auto",
    down=DEFAULT_DOWN, undistort_fov: float = DEFAULT_UNDISTORT_FOV,
) -> PatchLayout:
    """plan_layout without warnings: what it would warn about is in the layout's ``notes``."""
    from .validation import check_intrinsics, check_intrinsics_fit, check_layout_args, check_max_patch_pixels

    c = constraints if constraints is not None else InputConstraints()
    image_size, patch_size = check_layout_args(
        image_size=image_size, method=method, patch_size=patch_size, num_patches=num_patches, focal=focal,
        rows=rows, padding=padding, rotation=rotation, constraints=c,
    )
    max_patch_pixels = check_max_patch_pixels(max_patch_pixels)
    camera = None
    if isinstance(K, Camera):
        camera = as_camera(K, image_size, "camera")
        if method == "undistort" or (not camera.is_pinhole and method == "warp"):
            budget, default_budget = _budget(c, max_patch_pixels, patch_size, "warp")
            if method == "undistort" and default_budget:
                budget = None  # one view at the camera's own resolution (DESIGN.md), not the many-patch bound
            layout = plan_fov_layout(camera, constraints=c, method=method, patch_size=patch_size,
                                     num_patches=num_patches, focal=focal, padding=padding, down=down, budget=budget,
                                     undistort_fov=undistort_fov)
            object.__setattr__(layout, "model_view", _model_view(layout, c))
            return layout
        K = camera.pinhole_K()
    elif method == "undistort":
        camera = as_camera(K, image_size, "K")
        return _plan_layout(image_size, camera, constraints=c, method=method, patch_size=patch_size,
                            num_patches=num_patches, focal=focal, padding=padding, max_patch_pixels=max_patch_pixels,
                            down=down, undistort_fov=undistort_fov)
    K_image = check_intrinsics(K, "K")
    check_intrinsics_fit(K_image, image_size, "K")
    padding = 0.0 if padding is None else padding
    layout = _plan_homography_layout(image_size, K_image, c, method, patch_size, num_patches, focal, rows, padding,
                                     rotation, max_patch_pixels)
    if camera is not None:
        object.__setattr__(layout, "camera", camera)
    return layout


def _plan_homography_layout(image_size, K_image, c: InputConstraints, method: Method, patch_size, num_patches,
                            focal, rows: int, padding: float, rotation: Rotation, max_patch_pixels) -> PatchLayout:
    """The planner of pinhole sources (module docstring of ``plan_layout``)."""
    if method == "full":
        H_img, W_img = image_size
        patch = make_patch(K_image, ((W_img - 1) / 2, (H_img - 1) / 2), image_size, method="crop")
        layout = PatchLayout(image_size, K_image, (patch,), "full", rotation, 0.0, 1.0)
        object.__setattr__(layout, "model_view", _model_view(layout, c))
        return layout

    budget, default_budget = _budget(c, max_patch_pixels, patch_size, method)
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
    grid = _grid(image_size, step)
    f_img = float(K_image[1, 1])
    scored = []
    for shape in shapes:
        centers = _place(K_image, image_size, shape, padding, rows, num_patches, None)
        if centers is None:
            continue
        cov = _coverage(K_image, shape, centers, grid)
        scored.append((cov, shape, centers))
    if not scored:
        raise ValueError(_no_footprint_message(image_size, K_image, shapes, padding, method))
    scored.sort(key=lambda s: -s[0])
    refine = _best_row if rows == 1 else _best_spread
    scored = [(refine(K_image, image_size, s[1], padding, num_patches, s[2], grid, rows),) for s in scored[:_REFINED]]
    scored = [(cov, _preference(sh, c, f_img), sh, cs) for (cov, sh, cs), in scored]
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
    layout = PatchLayout(image_size, K_image, patches, method, rotation, float(padding), notes=notes)
    # every pixel up to about 1 Mpx, a regular sample of them above (a full-resolution mask of an 8000x8000
    # image took over a minute and 1.5 GB)
    cov_step = max(1, int(math.sqrt(image_size[0] * image_size[1] / 1e6)))
    object.__setattr__(layout, "coverage", float(coverage_mask(layout, cov_step).mean()))
    object.__setattr__(layout, "model_view", _model_view(layout, c))
    return layout


def _preference(shape: _Shape, c: InputConstraints, f_img: float) -> tuple:
    """How layouts of equal coverage are ranked: no resize before the network, f' nearest f, aspect
    nearest 1.5, taller patches."""
    h, w = shape.size
    resize = not plan_model_input(shape.size, c).is_identity
    return resize, abs(math.log(shape.focal / f_img)), abs(w / h - PREFERRED_ASPECT), -h


def _best_spread(K_image, image_size, shape, padding, num_patches, centers, grid, rows):
    """(coverage, shape, centres) of the best spacing of several rows for this shape."""
    options = []
    for spread in (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0):
        cand = _place(K_image, image_size, shape, padding, rows, num_patches, None, spread)
        if cand is not None:
            options.append((_coverage(K_image, shape, cand, grid), cand))
    fine = _grid(image_size, 2)
    fine_shape = ((image_size[0] + 1) // 2, (image_size[1] + 1) // 2)
    for cov, cand in sorted(options, key=lambda o: -o[0])[:3]:
        if not enclosed_holes(_seen(K_image, shape, cand, fine).reshape(fine_shape)):
            return cov, shape, cand
    return -1.0, shape, centers


def _best_row(K_image, image_size, shape, padding, num_patches, centers, grid, rows=1):
    """(coverage, shape, centres) of the best single row for this shape: a coarse then a fine scan."""
    best = (_coverage(K_image, shape, centers, grid), shape, centers)
    col = _column_interval(K_image, image_size, shape, padding)
    if col is None or col[1] - col[0] < 1:
        return best
    lo, hi = col
    for _ in range(2):
        for y in np.linspace(lo, hi, 9):
            cand = _place(K_image, image_size, shape, padding, 1, num_patches, float(y))
            if cand is None:
                continue
            cov = _coverage(K_image, shape, cand, grid)
            if cov > best[0] + 1e-4:
                best = (cov, shape, cand)
        y0, step = best[2][0, 1], (hi - lo) / 8
        lo, hi = max(col[0], y0 - step), min(col[1], y0 + step)
    return best


def _no_footprint_message(image_size, K_image, shapes: Sequence[_Shape], padding: float, method: Method) -> str:
    H_img, W_img = image_size
    if not shapes:
        return (f"no admissible footprint: no patch size satisfies the constraints for the {H_img}x{W_img} "
                f"image (fy={K_image[1, 1]:.1f})")
    tried = ", ".join(f"{s.size[0]}x{s.size[1]} at f'={s.focal:.1f}" for s in shapes[:4])
    more = f" and {len(shapes) - 4} more" if len(shapes) > 4 else ""
    return (f"no admissible footprint: no {method} patch ({tried}{more}) fits inside the {H_img}x{W_img} image "
            f"(fy={K_image[1, 1]:.1f}, padding={padding}); a patch of height h at f' fits only if "
            f"h / f' <= about {H_img / K_image[1, 1]:.3f}: use a smaller patch, a larger focal or padding > 0")
