"""Patch cameras and the layout planner (seed paper section 4.1, docs/conventions.md "Layout planning").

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

from ..cameras import Camera, as_camera
from ..cameras.intrinsics import Intrinsics
from ..model.constraints import InputConstraints
from ..model.model_input import plan_model_input
from .footprints import (
    corner_margins,
    footprint_columns,
    footprint_points,
    line_admissible,
    pair_union_mask,
    spans_at,
    union_sizes,
)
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
from .patch import Method, PatchCamera, PatchLayout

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
#: Steps of the bracketing root search of an interval end (``_refined_ends``).
_ROOT_ITERATIONS = 8


def make_patch(
    K_image: np.ndarray, center: tuple[float, float], size: tuple[int, int], *, method: Method = "warp",
    focal: Optional[float] = None, rotation: Rotation = "upright", roll: float = 0.0,
) -> PatchCamera:
    """The patch camera of one patch centred at image point ``center``.

    Convention: warp patches get K_patch = [[f', 0, (w-1)/2], [0, f', (h-1)/2], [0, 0, 1]] (focal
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

    Convention: the layout's rule (docs/conventions.md "Layout planning"): with ``padding`` 0 the footprint (the four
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


def _intervals(K_image, image_size, padding, queries: Sequence[tuple[_Shape, str, float]]
               ) -> list[Optional[tuple[float, float]]]:
    """``_interval`` of many (shape, along, at) queries, the missing ones solved together."""
    K_image = np.asarray(K_image, np.float64)
    kb, size = K_image.tobytes(), tuple(image_size)
    keys = [(kb, size, shape, float(padding), along, float(at)) for shape, along, at in queries]
    out: list = [None] * len(keys)
    todo: dict[tuple, list[int]] = {}
    with _INTERVALS_LOCK:
        for i, key in enumerate(keys):
            if key in _INTERVALS:
                _INTERVALS.move_to_end(key)
                out[i] = _INTERVALS[key]
            else:
                todo.setdefault(key, []).append(i)
    if todo:
        missing = list(todo)
        values = _solve_intervals(K_image, image_size, padding, [(k[2], k[4], k[5]) for k in missing])
        with _INTERVALS_LOCK:
            for key, value in zip(missing, values):
                for i in todo[key]:
                    out[i] = value
                _INTERVALS[key] = value
            while len(_INTERVALS) > _INTERVALS_SIZE:
                _INTERVALS.popitem(last=False)
    return out


def _solve_interval(K_image, image_size, shape, padding, *, along: Literal["x", "y"], at: float
                    ) -> Optional[tuple[float, float]]:
    """The reference solver of ``_interval``: a scan of ``_ROW_SAMPLES`` centres, then ``_REFINE_STEPS`` scans of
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


def _chosen_run(s: np.ndarray, ok: np.ndarray, mid: float) -> tuple[float, float, float, float]:
    """(lo_in, lo_out, hi_in, hi_out): the run of admissible samples closest to ``mid`` and its neighbours
    (an end of the range is its own neighbour)."""
    idx = np.flatnonzero(ok)
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    run = min(runs, key=lambda r: 0.0 if s[r[0]] <= mid <= s[r[-1]] else min(abs(s[r[0]] - mid), abs(s[r[-1]] - mid)))
    lo_in, hi_in = s[run[0]], s[run[-1]]
    lo_out = s[run[0] - 1] if run[0] > 0 else lo_in
    hi_out = s[run[-1] + 1] if run[-1] + 1 < len(s) else hi_in
    return lo_in, lo_out, hi_in, hi_out


def _line_centers(along: np.ndarray, at: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Centres (L, S, 2) at positions v (L, S) along L lines: rows (along True, y = at) or columns (x = at)."""
    other = np.broadcast_to(at[:, None], v.shape)
    return np.where(along[:, None, None], np.stack([v, other], -1), np.stack([other, v], -1))


def _lines_admissible(K_image, image_size, shapes: Sequence[_Shape], centers: np.ndarray, padding: float) -> np.ndarray:
    """(L, S) bool: ``_admissible`` of centres (L, S, 2), line l of shape l; decided in closed form
    (``footprints.line_admissible``) and by ``_admissible`` where that leaves a centre undecided."""
    ok = np.zeros(centers.shape[:2], dtype=bool)
    groups: dict[tuple, list[int]] = {}
    for i, sh in enumerate(shapes):
        groups.setdefault((sh.method, sh.rotation), []).append(i)
    for (method, rotation), idx in groups.items():
        ids = np.asarray(idx)
        focal = np.array([shapes[i].focal for i in idx], np.float64)
        size = np.array([shapes[i].size for i in idx], np.float64)
        g_ok, unsure = line_admissible(K_image, image_size, centers[ids], focal, size, method, rotation, padding)
        for j in np.flatnonzero(unsure.any(axis=1)):
            cols = np.flatnonzero(unsure[j])
            g_ok[j, cols] = _admissible(K_image, image_size, centers[ids[j], cols], shapes[ids[j]], padding)
        ok[ids] = g_ok
    return ok


def _solve_intervals(K_image, image_size, padding, queries: Sequence[tuple[_Shape, str, float]]
                     ) -> list[Optional[tuple[float, float]]]:
    """``_solve_interval`` of many queries at once (every scan of every line in one closed-form evaluation)."""
    H_img, W_img = image_size
    shapes = [q[0] for q in queries]
    along = np.array([q[1] == "x" for q in queries])
    at = np.array([float(q[2]) for q in queries])
    s_x = np.linspace(-0.5, W_img - 0.5, _ROW_SAMPLES)
    s_y = np.linspace(-0.5, H_img - 0.5, _ROW_SAMPLES)
    s = np.where(along[:, None], s_x, s_y)
    ok = _lines_admissible(K_image, image_size, shapes, _line_centers(along, at, s), padding)
    out: list[Optional[tuple[float, float]]] = [None] * len(queries)
    live = np.flatnonzero(ok.any(axis=1))
    if not len(live):
        return out
    ends = np.empty((len(live), 2, 2))
    okl, sl = ok[live], s[live]
    first = np.argmax(okl, axis=1)
    last = _ROW_SAMPLES - 1 - np.argmax(okl[:, ::-1], axis=1)
    single = okl.sum(axis=1) == last - first + 1
    rows_ = np.arange(len(live))
    ends[:, 0, 0], ends[:, 1, 0] = sl[rows_, first], sl[rows_, last]
    ends[:, 0, 1] = sl[rows_, np.maximum(first - 1, 0)]
    ends[:, 1, 1] = sl[rows_, np.minimum(last + 1, _ROW_SAMPLES - 1)]
    for j in np.flatnonzero(~single):
        i = live[j]
        extent = W_img if along[i] else H_img
        lo_in, lo_out, hi_in, hi_out = _chosen_run(s[i], ok[i], (extent - 1) / 2)
        ends[j] = [[lo_in, lo_out], [hi_in, hi_out]]
    sub = [shapes[i] for i in live]
    final = np.empty((len(live), 2))
    scan = np.ones(len(live), dtype=bool)
    if padding <= 0:
        fast = np.array([sh.method == "warp" for sh in sub])
        if fast.any():
            j = np.flatnonzero(fast)
            got, failed = _refined_ends(K_image, image_size, [sub[k] for k in j], along[live][j], at[live][j], ends[j])
            final[j] = got
            scan[j] = failed
    if scan.any():
        j = np.flatnonzero(scan)
        final[j] = _scanned_ends(K_image, image_size, [sub[k] for k in j], along[live][j], at[live][j], ends[j],
                                 padding)
    for j, i in enumerate(live):
        out[i] = (float(final[j, 0]), float(final[j, 1]))
    return out


def _scanned_ends(K_image, image_size, shapes: Sequence[_Shape], along: np.ndarray, at: np.ndarray, ends: np.ndarray,
                  padding: float) -> np.ndarray:
    """The refined interval ends (L, 2) of L lines from their (last admissible, first inadmissible) scan samples
    ``ends`` (L, 2, 2): ``_REFINE_STEPS`` scans of ``_REFINE_SAMPLES`` each (``_solve_interval``)."""
    t = np.linspace(0.0, 1.0, _REFINE_SAMPLES)
    for _ in range(_REFINE_STEPS):
        pts = ends[:, :, :1] + t * (ends[:, :, 1:] - ends[:, :, :1])
        ok_r = _lines_admissible(K_image, image_size, shapes, _line_centers(along, at, pts.reshape(len(shapes), -1)),
                                 padding).reshape(len(shapes), 2, -1)
        bad = ~ok_r
        last = np.where(bad.any(axis=2), np.argmax(bad, axis=2) - 1, _REFINE_SAMPLES - 1)
        nxt = np.minimum(last + 1, _REFINE_SAMPLES - 1)
        ends = np.stack([np.take_along_axis(pts, (last % _REFINE_SAMPLES)[..., None], 2)[..., 0],
                         np.take_along_axis(pts, nxt[..., None], 2)[..., 0]], 2)
    return ends[:, :, 0]


def _refined_ends(K_image, image_size, shapes: Sequence[_Shape], along: np.ndarray, at: np.ndarray, ends: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """``_scanned_ends`` of warp patches with padding 0, without the scans: (ends (L, 2), failed (L,) bool).

    Each end's border c between its two samples is found by a bracketing root search on the corner margin
    (``footprints.corner_margins``); the scans' samples are the same floats as ``_scanned_ends``', and each
    scan's last admissible sample is the last one before c, checked with ``_lines_admissible`` on it and on
    its neighbour. A line where c is not bracketed or a check disagrees is ``failed``: its ends are the scans'.
    """
    L_ = len(shapes)
    a = ends[:, :, 0].ravel()
    b = ends[:, :, 1].ravel()
    idx = np.repeat(np.arange(L_), 2)
    focal = np.array([sh.focal for sh in shapes], np.float64)[idx]
    size = np.array([sh.size for sh in shapes], np.float64)[idx]
    rotation = np.array([sh.rotation for sh in shapes])[idx]
    al, at2 = along[idx], at[idx]
    groups = [(rot, np.flatnonzero(rotation == rot)) for rot in np.unique(rotation)]

    def margin(v: np.ndarray, sel: np.ndarray) -> np.ndarray:
        centers = np.stack([np.where(al[sel], v, at2[sel]), np.where(al[sel], at2[sel], v)], 1)
        if len(groups) == 1:
            return corner_margins(K_image, image_size, centers, focal[sel], size[sel], str(groups[0][0]))
        out = np.empty(len(v))
        for rot, _ in groups:
            r = rotation[sel] == rot
            out[r] = corner_margins(K_image, image_size, centers[r], focal[sel][r], size[sel][r], str(rot))
        return out

    moving = a != b
    failed = np.zeros(len(a), dtype=bool)
    c = a.copy()
    if moving.any():
        sel = np.flatnonzero(moving)
        both = margin(np.concatenate([a[sel], b[sel]]), np.concatenate([sel, sel]))
        lo, hi, m_lo, m_hi = a[sel].copy(), b[sel].copy(), both[:len(sel)], both[len(sel):]
        failed[sel] = ~((m_lo >= 0) & (m_hi < 0))
        x0, f0, x1, f1 = lo.copy(), m_lo.copy(), hi.copy(), m_hi.copy()
        tol = 1e-9 * np.abs(hi - lo)
        done = failed[sel].copy()
        for _ in range(_ROOT_ITERATIONS):
            act = np.flatnonzero(~done)
            if not len(act):
                break
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                x = x1[act] - f1[act] * (x1[act] - x0[act]) / (f1[act] - f0[act])
            l_, h_ = lo[act], hi[act]
            x = np.where(np.isfinite(x) & ((x - l_) * (h_ - x) > 0), x, (l_ + h_) / 2)
            fx = margin(x, sel[act])
            inside = fx >= 0
            lo[act], hi[act] = np.where(inside, x, l_), np.where(inside, h_, x)
            m_lo[act], m_hi[act] = np.where(inside, fx, m_lo[act]), np.where(inside, m_hi[act], fx)
            step = np.abs(x - x1[act])
            x0[act], f0[act], x1[act], f1[act] = x1[act], f1[act], x, fx
            done[act] = (step <= tol[act]) | (np.abs(hi[act] - lo[act]) <= tol[act])
        c[sel] = np.where(done, x1, (lo + hi) / 2)
    t = np.linspace(0.0, 1.0, _REFINE_SAMPLES)
    cur_in, cur_out = a.copy(), b.copy()
    checks, expect = [], []
    for _ in range(_REFINE_STEPS):
        pts = cur_in[:, None] + t * (cur_out - cur_in)[:, None]
        move = cur_in != cur_out
        before = (pts - c[:, None]) * (cur_out - cur_in)[:, None] < 0
        k = np.where(move, before.sum(axis=1) - 1, _REFINE_SAMPLES - 1)
        failed |= k < 0
        k = np.maximum(k, 0)
        nxt = np.minimum(k + 1, _REFINE_SAMPLES - 1)
        rows_ = np.arange(len(a))
        cur_in, cur_out = pts[rows_, k], pts[rows_, nxt]
        checks += [cur_in, cur_out]
        expect += [np.ones(len(a), bool), ~move | (k == _REFINE_SAMPLES - 1)]
    chk = np.stack(checks, 1).reshape(L_, 2 * len(checks))
    want = np.stack(expect, 1).reshape(L_, 2 * len(expect))
    got = _lines_admissible(K_image, image_size, shapes, _line_centers(along, at, chk), 0.0)
    bad = failed.reshape(L_, 2).any(axis=1) | (got != want).any(axis=1)
    return cur_in.reshape(L_, 2), bad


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


def _row_centers_many(K_image, items: Sequence[tuple[_Shape, tuple[float, float], float]], n: Optional[int]
                      ) -> list[np.ndarray]:
    """``_row_centers`` of many (shape, interval, y) rows: the patch counts of the rows searched together,
    overlaps decided in closed form and by ``_row_extent`` where that leaves one undecided."""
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


def _first_overlapping(K_image, items: Sequence[tuple[_Shape, tuple[float, float], float]], ns: np.ndarray
                       ) -> list[int]:
    """Per row, the index into ``ns`` of the first patch count whose adjacent footprints overlap along the row
    (``_row_centers``' rule), or -1."""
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


def _crossings(x: np.ndarray, y: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left and right x where quadrilaterals (corners x, y (..., 4)) cross the image row ``row``, as ``_row_extent``."""
    ax, ay = x, y
    bx, by = np.roll(x, -1, axis=-1), np.roll(y, -1, axis=-1)
    dy = by - ay
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (row - ay) / dy
    hit = (t >= 0) & (t <= 1) & (dy != 0)
    xc = ax + t * (bx - ax)
    return np.where(hit, xc, np.inf).min(axis=-1), np.where(hit, xc, -np.inf).max(axis=-1)


def _place_many(K_image, image_size, padding, rows: int, num_patches: Optional[int],
                requests: Sequence[tuple[_Shape, Optional[float], float]]) -> list[Optional[np.ndarray]]:
    """``_place`` of many (shape, row_y, spread) requests, their intervals and rows solved together."""
    cols = _intervals(K_image, image_size, padding,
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
    ivs = iter(_intervals(K_image, image_size, padding, [(sh, "x", y) for sh, y in flat]))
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


def _spans(image_size: tuple[int, int], step: int, corners: np.ndarray, homographies, sizes: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rows lo..hi of the ``step`` grid inside each of N footprints (corners (N, 4, 2), patch sizes (N, 2)), per
    (footprint p, column c) pair of ``footprints.footprint_columns`` (the other columns are empty): (p, c, lo,
    hi), each (P,), exactly as ``_inside_patch`` decides them; ``homographies(p)`` gives the image-to-patch H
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
        inside[sel] = _inside_patch(pts[sel] @ homographies(np.array([k]))[0].T, (int(sizes[k, 0]), int(sizes[k, 1])))
    lo, hi = lo.copy(), hi.copy()
    np.minimum.at(lo, q, np.where(inside, r, rows))
    np.maximum.at(hi, q, np.where(inside, r, -1))
    return p, c, np.where(hi >= lo, lo, rows), hi


def _spans_reference(image_size: tuple[int, int], step: int, Hs: np.ndarray, sizes: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The reference of ``_spans``: rows lo..hi (N, C) of the rasterised ``_inside_patch`` map of each patch."""
    H_img, W_img = image_size
    rows, cols = len(range(0, H_img, step)), len(range(0, W_img, step))
    grid = _grid(image_size, step)
    lo = np.full((len(Hs), cols), rows, np.int64)
    hi = np.full((len(Hs), cols), -1, np.int64)
    r = np.arange(rows)[:, None]
    for k, Hm in enumerate(Hs):
        seen = _inside_patch(grid @ Hm.T, (int(sizes[k, 0]), int(sizes[k, 1]))).reshape(rows, cols)
        lo[k] = np.where(seen, r, rows).min(axis=0)
        hi[k] = np.where(seen, r, -1).max(axis=0)
    return lo, hi


def _layouts_spans(K_image, image_size, step: int, layouts: Sequence[tuple[_Shape, np.ndarray]]
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``_spans`` of the footprints of many planned layouts (``_seen``'s homographies): (layout, column, lo, hi)
    per pair of a patch and a column it reaches."""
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
                inverses[k] = np.linalg.inv(_patch_to_image(K_image, layouts[k][1], layouts[k][0]))
            out.append(inverses[k][local[g]])
        return np.stack(out)

    p, c, lo, hi = _spans(image_size, step, corners, homographies, size)
    return owner[p], c, lo, hi


def _coverages(K_image, image_size, step: int, layouts: Sequence[tuple[_Shape, np.ndarray]]) -> list[float]:
    """``_coverage`` of many layouts on the ``step`` grid, counted per column (``footprints``), not rasterised."""
    if not layouts:
        return []
    owner, c, lo, hi = _layouts_spans(K_image, image_size, step, layouts)
    rows, cols = len(range(0, image_size[0], step)), len(range(0, image_size[1], step))
    counts = union_sizes(owner * cols + c, lo, hi, len(layouts) * cols, rows).reshape(len(layouts), cols).sum(axis=1)
    return [float(v / (rows * cols)) for v in counts]


def _coverage_fast(K_image, image_size, step: int, shape: _Shape, centers: np.ndarray) -> float:
    """``_coverage`` of one layout on the ``step`` grid (``_coverages``)."""
    return _coverages(K_image, image_size, step, [(shape, centers)])[0]


def _seen_fast(K_image, image_size, step: int, shape: _Shape, centers: np.ndarray) -> np.ndarray:
    """``_seen`` on the ``step`` grid as a (rows, cols) map, from the per-column spans."""
    _, c, lo, hi = _layouts_spans(K_image, image_size, step, [(shape, centers)])
    return pair_union_mask(c, lo, hi, len(range(0, image_size[0], step)), len(range(0, image_size[1], step)))


def layout_coverage(layout: PatchLayout, step: int = 1) -> float:
    """``coverage_mask(layout, step).mean()`` of a homography layout, counted per column instead of rasterised."""
    size = np.array([p.size for p in layout.patches], np.float64)
    Hs = np.stack([p.H for p in layout.patches])
    corners = []
    for p, Hm in zip(layout.patches, Hs):
        c = np.concatenate([patch_corners(p.size), np.ones((4, 1))], 1)
        q = c @ np.linalg.inv(Hm).T
        corners.append(q[:, :2] / q[:, 2:3])
    _, col, lo, hi = _spans(layout.image_size, step, np.stack(corners), lambda p: Hs[p], size)
    rows, cols = len(range(0, layout.image_size[0], step)), len(range(0, layout.image_size[1], step))
    return float(union_sizes(col, lo, hi, cols, rows).sum() / (rows * cols))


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
    on_border = np.zeros(n, dtype=bool)
    on_border[np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])] = True
    return int((~on_border[labels] & ~seen).sum())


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
    their field of view (``patchwrap.planning.fov``: greedy placement of upright patches about ``down``, the source's +y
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
    from ..validation import check_intrinsics, check_intrinsics_fit, check_layout_args, check_max_patch_pixels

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
                budget = None  # one view at the camera's on-axis resolution (docs/cameras.md), not the many-patch bound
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
    f_img = float(K_image[1, 1])
    placed = _place_many(K_image, image_size, padding, rows, num_patches, [(sh, None, 0.7) for sh in shapes])
    kept = [(sh, cs) for sh, cs in zip(shapes, placed) if cs is not None]
    scored = [(cov, sh, cs) for cov, (sh, cs) in zip(_coverages(K_image, image_size, step, kept), kept)]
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
    layout = PatchLayout(image_size, K_image, patches, method, rotation, float(padding), notes=notes)
    # every pixel up to about 1 Mpx, a regular sample of them above (a full-resolution mask of an 8000x8000
    # image took over a minute and 1.5 GB)
    cov_step = max(1, int(math.sqrt(image_size[0] * image_size[1] / 1e6)))
    object.__setattr__(layout, "coverage", layout_coverage(layout, cov_step))
    object.__setattr__(layout, "model_view", _model_view(layout, c))
    return layout


def _preference(shape: _Shape, c: InputConstraints, f_img: float) -> tuple:
    """How layouts of equal coverage are ranked: no resize before the network, f' nearest f, aspect
    nearest 1.5, taller patches."""
    h, w = shape.size
    resize = not plan_model_input(shape.size, c).is_identity
    return resize, abs(math.log(shape.focal / f_img)), abs(w / h - PREFERRED_ASPECT), -h


#: The row spreads (share of the admissible centre rows) that layouts of several rows try.
_SPREADS = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def _best_spreads(K_image, image_size, padding, num_patches, top, step: int, rows: int) -> list[tuple]:
    """(coverage, shape, centres) per ranked (coverage, shape, centres) of several rows: the best spacing of the
    rows whose layout has no enclosed hole (on the grid of every second pixel), coverage -1 when none has."""
    requests = [(sh, None, spread) for _, sh, _ in top for spread in _SPREADS]
    placed = _place_many(K_image, image_size, padding, rows, num_patches, requests)
    kept = [(req[0], cand) for req, cand in zip(requests, placed) if cand is not None]
    covs = iter(_coverages(K_image, image_size, step, kept))
    out = []
    for k, (_, shape, centers) in enumerate(top):
        options = [(next(covs), cand) for cand in placed[k * len(_SPREADS): (k + 1) * len(_SPREADS)]
                   if cand is not None]
        for cov, cand in sorted(options, key=lambda o: -o[0])[:3]:
            if not enclosed_holes(_seen_fast(K_image, image_size, 2, shape, cand)):
                out.append((cov, shape, cand))
                break
        else:
            out.append((-1.0, shape, centers))
    return out


def _best_rows(K_image, image_size, padding, num_patches, top, step: int, rows: int = 1) -> list[tuple]:
    """(coverage, shape, centres) per ranked (coverage, shape, centres) of one row: the best row, a coarse then a
    fine scan of 9 rows over the admissible centre rows (a row wins when it adds more than 1e-4)."""
    best = list(top)
    cols = _intervals(K_image, image_size, padding, [(sh, "y", _principal_column(K_image, image_size))
                                                     for _, sh, _ in top])
    live = [k for k, col in enumerate(cols) if col is not None and col[1] - col[0] >= 1]
    bounds = {k: cols[k] for k in live}
    for _ in range(2):
        ys = {k: np.linspace(bounds[k][0], bounds[k][1], 9) for k in live}
        requests = [(top[k][1], float(y), 0.7) for k in live for y in ys[k]]
        placed = _place_many(K_image, image_size, padding, 1, num_patches, requests)
        kept = [(req[0], cand) for req, cand in zip(requests, placed) if cand is not None]
        covs = iter(_coverages(K_image, image_size, step, kept))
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
