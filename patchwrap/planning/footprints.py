"""Footprints of pinhole patch cameras for many patch centres at once, for the pinhole planner.

The footprint of a warp patch in the image is the image of its corners under H^-1 = K_image R^T K_patch^-1,
a convex quadrilateral in front of the camera; a crop's is an axis-aligned box. ``patch_to_image`` gives those
maps as matrices; ``footprint_points`` evaluates them in closed form (no rotation matrices, no trigonometry),
and the pixels a set of patches sees are counted per image column as unions of intervals (``spans_at``,
``union_sizes``) instead of being rasterised.

Every decision is returned with an ``unsure`` flag: a value within ``EPS`` of its threshold is not decided
here, and the caller decides it with the rasterising rule, so the results equal the rasterised ones.

Convention: image pixels with integer centres (an image of width W spans x in [-0.5, W - 0.5]); K_image
float64 3x3; centres (..., 2) image pixels (x, y); a patch of size (h, w) at focal f' has the principal
point ((w - 1) / 2, (h - 1) / 2) (``geometry.patch_intrinsics``) and R = R_patch_from_image of
``geometry.rotations_toward``; patch points are patch pixels (u, v).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

import numpy as np

from ..options import Method, Rotation
from .geometry import patch_intrinsics, rotations_toward, rotations_z

__all__ = ["EPS", "PatchShape", "patch_to_image", "map_points", "footprint_points", "corner_margins", "admit_points",
           "line_admissible", "footprint_columns", "spans_at", "union_sizes", "pair_union_mask"]

#: Distance (pixels) to a threshold below which a float decision is left to the rasterising rule.
EPS = 1e-7
_EPS_Z = 1e-9
_TOL = 1e-6
_ADMIT = 12


@dataclass(frozen=True)
class PatchShape:
    """What the pinhole planner varies: the method, the patch size (h, w), the focal f' and the rotation rule."""

    method: Method
    size: tuple[int, int]
    focal: float
    rotation: Rotation


def patch_to_image(K_image: np.ndarray, centers: np.ndarray, shape: PatchShape,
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


def map_points(M: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Homogeneous points (P, 3) mapped by M (M, 3, 3): pixels (M, P, 2) and their homogeneous scale z (M, P)."""
    q = np.einsum("mij,pj->mpi", M, pts)
    z = q[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[..., :2] / z[..., None], z


def footprint_points(K_image: np.ndarray, centers: np.ndarray, points: np.ndarray, focal: np.ndarray,
                     size: np.ndarray, method: Literal["warp", "crop"], rotation: str
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image positions of patch points for many patches: (x, y, z) each of shape (..., P).

    Convention: ``centers`` (..., 2) image pixels; ``points`` (..., P, 2) patch pixels (u, v); ``focal``
    (...,) f' and ``size`` (..., 2) (h, w), broadcast against the centres' leading dimensions; z > 0 means in
    front of the image camera (x and y are then pixels; z is the homogeneous scale, K_image's last row
    (0, 0, 1) times the ray). ``rotation`` "upright" or "paper" as ``geometry.rotations_toward``; a crop's
    patch pixel (u, v) is the image pixel (x0 + u, y0 + v).
    """
    u, v = points[..., 0], points[..., 1]
    h, w = size[..., 0], size[..., 1]
    if method == "crop":
        x0 = np.floor(centers[..., 0] - (w - 1) / 2 + 0.5)
        y0 = np.floor(centers[..., 1] - (h - 1) / 2 + 0.5)
        x = u + x0[..., None]
        y = v + y0[..., None]
        return x, y, np.ones_like(x)
    K = K_image
    dx = (centers[..., 0] - K[0, 2]) / K[0, 0]
    dy = (centers[..., 1] - K[1, 2]) / K[1, 1]
    m = np.sqrt(1.0 + dx * dx + dy * dy)
    if rotation == "upright":
        n = np.sqrt(1.0 + dx * dx)
        mn = m * n
        r0 = (1.0 / n, 0.0, -dx / n)
        r1 = (-dx * dy / mn, n / m, -dy / mn)
    elif rotation == "paper":
        k = np.sqrt(1.0 + dy * dy)
        sx, cx = dx / m, k / m
        r0 = (cx, -sx * dy / k, -sx / k)
        r1 = (0.0, 1.0 / k, -dy / k)
    else:
        raise ValueError(f"rotation must be 'upright' or 'paper', got {rotation!r}")
    r2 = (dx / m, dy / m, 1.0 / m)
    a = (u - ((w - 1) / 2)[..., None]) / focal[..., None]
    b = (v - ((h - 1) / 2)[..., None]) / focal[..., None]

    def comp(i: int) -> np.ndarray:
        terms = [c * np.asarray(r[i])[..., None] for c, r in ((a, r0), (b, r1))
                 if not (isinstance(r[i], float) and r[i] == 0.0)]
        out = terms[0] if len(terms) == 1 else terms[0] + terms[1]
        return out + np.asarray(r2[i])[..., None]

    q = (comp(0), comp(1), comp(2))
    X, Y, Z = (_dot(K[i], q) for i in range(3))
    with np.errstate(divide="ignore", invalid="ignore"):
        return X / Z, Y / Z, Z


def _dot(k: np.ndarray, q: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """k[0] q[0] + k[1] q[1] + k[2] q[2], leaving out terms of a zero k and the product of a unit one (the
    same floats as the full sum)."""
    out = None
    for kj, qj in zip(k, q):
        if kj == 0.0:
            continue
        term = qj if kj == 1.0 else kj * qj
        out = term if out is None else out + term
    return np.zeros_like(q[0]) if out is None else out


def corner_margins(K_image: np.ndarray, image_size: tuple[int, int], centers: np.ndarray, focal: np.ndarray,
                   size: np.ndarray, rotation: str) -> np.ndarray:
    """(...) signed distance (pixels) of warp patches' corners to the admissibility border with padding 0.

    Convention: as ``line_admissible`` with ``method="warp"`` and ``padding`` 0; ``centers`` (..., 2),
    ``focal`` (...) and ``size`` (..., 2) broadcast together; the smallest over the four corners of the
    distance inside [-0.5 - tol, W - 0.5 + tol] x [-0.5 - tol, H - 0.5 + tol], -inf where a corner is not
    in front of the camera. A continuous function of the centre: the patch is admissible where it is >= 0.
    """
    H_img, W_img = image_size
    pts = admit_points(np.atleast_2d(size).reshape(-1, 2), 0.0).reshape(np.shape(size)[:-1] + (4, 2))
    x, y, z = footprint_points(K_image, centers, pts, focal, size, "warp", rotation)
    with np.errstate(invalid="ignore"):
        margin = np.minimum(np.minimum(x + 0.5 + _TOL, W_img - 0.5 + _TOL - x),
                            np.minimum(y + 0.5 + _TOL, H_img - 0.5 + _TOL - y))
    margin = np.where(z > _EPS_Z, margin, -np.inf).min(axis=-1)
    return np.where(np.isnan(margin), -np.inf, margin)


def admit_points(size: np.ndarray, padding: float) -> np.ndarray:
    """Patch points (L, P, 2) the admissibility rule tests for L sizes (L, 2): the four outer corners with
    ``padding`` 0, else an ``_ADMIT`` x ``_ADMIT`` grid of cell centres (``intervals.admissible``)."""
    h, w = size[:, 0].astype(np.float64), size[:, 1].astype(np.float64)
    if padding <= 0:
        xs = np.stack([-0.5 + 0 * w, w - 0.5, w - 0.5, -0.5 + 0 * w], 1)
        ys = np.stack([-0.5 + 0 * h, -0.5 + 0 * h, h - 0.5, h - 0.5], 1)
        return np.stack([xs, ys], -1)
    t = (np.arange(_ADMIT) + 0.5) / _ADMIT
    gx = t[None, :] * w[:, None] - 0.5
    gy = t[None, :] * h[:, None] - 0.5
    X = np.broadcast_to(gx[:, None, :], (len(w), _ADMIT, _ADMIT))
    Y = np.broadcast_to(gy[:, :, None], (len(h), _ADMIT, _ADMIT))
    return np.stack([X.reshape(len(w), -1), Y.reshape(len(h), -1)], -1)


def line_admissible(K_image: np.ndarray, image_size: tuple[int, int], centers: np.ndarray, focal: np.ndarray,
                    size: np.ndarray, method: Literal["warp", "crop"], rotation: str, padding: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(ok, unsure), each (L, S) bool: whether centres (L, S, 2) of L patch shapes (``focal`` (L,), ``size``
    (L, 2)) are admissible under ``intervals.admissible``'s rule, and where that is left undecided (a tested
    point within ``EPS`` of the image border or of the camera plane)."""
    H_img, W_img = image_size
    pts = admit_points(size, padding)[:, None]
    x, y, z = footprint_points(K_image, centers, pts, focal[:, None], size[:, None], method, rotation)
    front = z > _EPS_Z
    behind = z <= -_EPS_Z
    tol = _TOL if padding <= 0 else 0.0
    with np.errstate(invalid="ignore"):
        margin = np.minimum(np.minimum(x + 0.5 + tol, W_img - 0.5 + tol - x),
                            np.minimum(y + 0.5 + tol, H_img - 0.5 + tol - y))
    inside = front & (margin >= EPS)
    outside = behind | (front & (margin <= -EPS))
    undecided = ~(inside | outside)
    if padding <= 0:
        ok = inside.all(axis=-1)
        unsure = ~ok & ~outside.any(axis=-1)
        return ok, unsure
    n = pts.shape[-2]
    sure = inside.sum(axis=-1)
    maybe = sure + undecided.sum(axis=-1)
    ok_lo = 1.0 - sure / n <= padding + 1e-9
    ok_hi = 1.0 - maybe / n <= padding + 1e-9
    return ok_lo, ok_lo != ok_hi


def footprint_columns(corners: np.ndarray, step: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """(p, c), each (P,) int: every pair of a footprint p and a grid column c its x range reaches.

    Convention: ``corners`` (N, 4, 2) image pixels; grid columns at x = c * ``step`` for c < ``cols``. A
    column outside the pairs is more than ``EPS`` beside every corner of p, so ``spans_at`` finds it empty;
    a footprint with a non-finite corner reaches every column.
    """
    xs = corners[..., 0]
    with np.errstate(invalid="ignore"):
        c0 = np.ceil((xs.min(axis=1) - 2 * EPS) / step)
        c1 = np.floor((xs.max(axis=1) + 2 * EPS) / step)
    bad = ~np.isfinite(xs).all(axis=1)
    c0 = np.where(bad, 0, np.clip(np.nan_to_num(c0), 0, cols)).astype(np.int64)
    c1 = np.where(bad, cols - 1, np.clip(np.nan_to_num(c1), -1, cols - 1)).astype(np.int64)
    count = np.maximum(c1 - c0 + 1, 0)
    p = np.repeat(np.arange(len(corners)), count)
    start = np.cumsum(count) - count
    return p, np.repeat(c0 - start, count) + np.arange(int(count.sum()))


def spans_at(corners: np.ndarray, x: np.ndarray, ys_step: int, rows: int, which: Optional[np.ndarray] = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per image column x, the grid rows inside each convex footprint.

    Convention: ``corners`` (..., 4, 2) image pixels, in order around the quadrilateral, and columns ``x`` (...),
    broadcast together (with ``which`` (...) int, the footprints are ``corners[which]``); grid rows at y = i *
    ``ys_step`` for i < ``rows``. Returns (lo, hi, cand_lo, cand_hi), each int: rows lo..hi are inside for sure,
    rows cand_lo..cand_hi may be (the others are outside for sure); an empty range has lo > hi. The rows of
    cand_lo..cand_hi outside lo..hi are left to the caller.
    """
    xe = np.asarray(x)[..., None]
    bc = np.roll(corners, -1, axis=-2)
    ax, ay = corners[..., 0], corners[..., 1]
    dxe, dye = bc[..., 0] - ax, bc[..., 1] - ay
    ymin, ymax = ay.min(axis=-1), ay.max(axis=-1)
    if which is not None:
        ax, ay, dxe, dye, ymin, ymax = ax[which], ay[which], dxe[which], dye[which], ymin[which], ymax[which]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (xe - ax) / dxe
        yc = ay + t * dye
    hit = (t >= 0) & (t <= 1)
    lo_y = np.where(hit, yc, np.inf).min(axis=-1)
    hi_y = np.where(hit, yc, -np.inf).max(axis=-1)
    near_vertex = (np.abs(xe - ax) < EPS).any(axis=-1)
    lo_y = np.where(near_vertex, np.minimum(lo_y, ymin), lo_y)
    hi_y = np.where(near_vertex, np.maximum(hi_y, ymax), hi_y)
    s = float(ys_step)
    with np.errstate(invalid="ignore"):
        cand_lo = np.ceil((lo_y - EPS) / s)
        cand_hi = np.floor((hi_y + EPS) / s)
        sure_lo = np.ceil((lo_y + EPS) / s)
        sure_hi = np.floor((hi_y - EPS) / s)
    empty = ~np.isfinite(lo_y) | ~np.isfinite(hi_y) | (lo_y > hi_y + EPS)
    sure_lo = np.where(near_vertex | empty, rows, sure_lo)
    sure_hi = np.where(near_vertex | empty, -1, sure_hi)
    cand_lo = np.where(empty, rows, cand_lo)
    cand_hi = np.where(empty, -1, cand_hi)

    def clip(v: np.ndarray, lo: int, hi: int) -> np.ndarray:
        return np.clip(np.nan_to_num(v, nan=-1.0, posinf=rows, neginf=-1.0), lo, hi).astype(np.int64)

    return clip(sure_lo, 0, rows), clip(sure_hi, -1, rows - 1), clip(cand_lo, 0, rows), clip(cand_hi, -1, rows - 1)


def union_sizes(key: np.ndarray, lo: np.ndarray, hi: np.ndarray, keys: int, rows: int) -> np.ndarray:
    """(keys,) sizes of the unions of the integer ranges lo..hi (P,) (inclusive, empty when lo > hi) that share
    a ``key`` (P,) in [0, keys), ranges within [0, rows); by OR-ing them as bit masks."""
    words = max(1, -(-rows // 64))
    acc = np.zeros((words, keys), np.uint64)
    full = np.uint64(0xFFFFFFFFFFFFFFFF)
    for k in range(words):
        a = np.clip(lo - 64 * k, 0, 64)
        n = np.clip(hi - 64 * k + 1, 0, 64) - a
        keep = n > 0
        a, n = a[keep].astype(np.uint64), n[keep].astype(np.uint64)
        np.bitwise_or.at(acc[k], key[keep], (full >> (np.uint64(64) - n)) << a)
    return np.bitwise_count(acc).sum(axis=0, dtype=np.int64)


def pair_union_mask(c: np.ndarray, lo: np.ndarray, hi: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """(rows, cols) bool: grid rows inside any range lo..hi (P,) of column c (P,)."""
    diff = np.zeros((cols, rows + 1), np.int32)
    keep = hi >= lo
    np.add.at(diff, (c[keep], lo[keep]), 1)
    np.add.at(diff, (c[keep], hi[keep] + 1), -1)
    return (np.cumsum(diff, axis=1)[:, :rows] > 0).T
