"""Where the pinhole planner may centre a patch: the layout's rule and the admissible intervals of centres.

A patch centre is admissible when the patch's footprint lies inside the image and in front of the camera
(``padding`` 0) or at most ``padding`` of the patch falls outside (``admissible``). The planner places centres
on lines (image rows, or the principal column), so it asks for the interval of admissible centres along a line
(``line_intervals``): a scan of ``_ROW_SAMPLES`` centres, the run of admissible ones nearest the middle, then
``_REFINE_STEPS`` scans of ``_REFINE_SAMPLES`` centres between each end's last admissible and first inadmissible
one. Every scan of every line is evaluated together in closed form (``footprints.line_admissible``), and the
refinement of warp patches at padding 0 is a root search on the corner margin that lands on the scans' samples.

Convention: image pixels with integer centres (an image of width W spans x in [-0.5, W - 0.5]); K_image
float64 3x3; centres (M, 2) image pixels (x, y); sizes (h, w); a line is (along, at): along "x" the row
y = at, along "y" the column x = at.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence
from typing import Optional

import numpy as np

from ..options import Method, Rotation
from .footprints import PatchShape, corner_margins, line_admissible, map_points, patch_to_image
from .geometry import patch_corners

__all__ = ["admissible", "line_intervals"]

_ROW_SAMPLES = 129
_REFINE_STEPS = 3
_REFINE_SAMPLES = 33
#: Steps of the bracketing root search of an interval end (``_refined_ends``).
_ROOT_ITERATIONS = 8


def admissible(
    K_image: np.ndarray, image_size: tuple[int, int], centers: np.ndarray, size: tuple[int, int], *,
    method: Method = "warp", focal: Optional[float] = None, rotation: Rotation = "upright", padding: float = 0.0,
    roll: Optional[np.ndarray] = None,
) -> np.ndarray:
    """Which of M patch centres (M, 2) (image pixels) are admissible for patches of ``size`` = (h, w): (M,) bool.

    Convention: the layout's rule: with ``padding`` 0 the footprint (the four patch corners mapped into the
    image) lies inside [-0.5, W - 0.5] x [-0.5, H - 0.5] and in front of the camera; with ``padding`` > 0 at
    most that fraction of the patch (a 12 x 12 grid of patch points) falls outside. ``focal`` defaults to the
    image fy; ``roll`` (M,) radians as in ``make_patch``.
    """
    centers = np.asarray(centers, np.float64).reshape(-1, 2)
    f = float(np.asarray(K_image)[1, 1]) if focal is None or method == "crop" else float(focal)
    if roll is not None:
        roll = np.broadcast_to(np.asarray(roll, np.float64), (len(centers),))
        if method == "crop" and np.any(roll != 0):
            raise ValueError("roll needs method='warp' (a crop has R = I)")
    return _admissible(np.asarray(K_image, np.float64), image_size, centers,
                       PatchShape(method, (int(size[0]), int(size[1])), f, rotation), padding, roll)


def _admissible(K_image: np.ndarray, image_size: tuple[int, int], centers: np.ndarray, shape: PatchShape,
                padding: float, roll: Optional[np.ndarray] = None) -> np.ndarray:
    H_img, W_img = image_size
    M = patch_to_image(K_image, centers, shape, roll if shape.method == "warp" else None)
    if padding <= 0:
        c = np.concatenate([patch_corners(shape.size), np.ones((4, 1))], axis=1)
        xy, z = map_points(M, c)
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
    xy, z = map_points(M, g)
    inside = (z > 0) & (xy[..., 0] >= -0.5) & (xy[..., 0] <= W_img - 0.5) & (xy[..., 1] >= -0.5) & (xy[..., 1] <= H_img - 0.5)
    return 1.0 - inside.mean(axis=1) <= padding + 1e-9


#: ``line_intervals`` results by (K, image size, shape, padding, line): a plan asks for the same column and rows many
#: times (the row search, every spread of several rows), and the answer depends on nothing else.
_INTERVALS: OrderedDict[tuple, Optional[tuple[float, float]]] = OrderedDict()
_INTERVALS_LOCK = threading.Lock()
_INTERVALS_SIZE = 4096


def line_intervals(K_image, image_size, padding, queries: Sequence[tuple[PatchShape, str, float]]
                   ) -> list[Optional[tuple[float, float]]]:
    """The admissible interval (lo, hi) of centres along each of many lines (shape, along, at), or None where no
    centre is: from the memo ``_INTERVALS``, the missing ones solved together (``_solve_intervals``)."""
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


def _lines_admissible(K_image, image_size, shapes: Sequence[PatchShape], centers: np.ndarray, padding: float
                      ) -> np.ndarray:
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


def _solve_intervals(K_image, image_size, padding, queries: Sequence[tuple[PatchShape, str, float]]
                     ) -> list[Optional[tuple[float, float]]]:
    """The intervals of many lines (module docstring), every scan of every line in one closed-form evaluation."""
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


def _scanned_ends(K_image, image_size, shapes: Sequence[PatchShape], along: np.ndarray, at: np.ndarray, ends: np.ndarray,
                  padding: float) -> np.ndarray:
    """The refined interval ends (L, 2) of L lines from their (last admissible, first inadmissible) scan samples
    ``ends`` (L, 2, 2): ``_REFINE_STEPS`` scans of ``_REFINE_SAMPLES`` each."""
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


def _refined_ends(K_image, image_size, shapes: Sequence[PatchShape], along: np.ndarray, at: np.ndarray, ends: np.ndarray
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

