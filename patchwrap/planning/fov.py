"""Planning over the field of view: warp patch cameras for any source camera.

A patch of a non-pinhole source is a pinhole camera K' = ``patch_intrinsics((h, w), f')`` looking along a
source ray d, upright about the "down" direction g (``geometry.rotations_toward_rays``). The planner places
patches greedily: candidate directions cover the camera's field of view evenly (a Fibonacci lattice
within ``max_angle``); a candidate is admissible when at most ``padding`` of its pixels land outside the
source's valid pixels; each step takes the admissible patch that sees the most valid pixels no earlier
patch sees, until ``target`` of them are seen. Shapes (h, w) are scored by the pixels the model must read
to reach that coverage. Everything is deterministic.

Planning takes milliseconds, with no per-pixel work beyond the valid mask's border: the mask comes from a
quadtree that solves block corners and only the blocks across the image circle's edge (``_planning_mask``);
the planner's samples are unprojected once, without solid angles (every sample weighs 1); samples are
grouped in tiles, and a tile whose cone of rays misses a patch, or lies inside it, is decided as a whole, so
only the tiles across a patch's border are tested sample by sample (``_inside``), with the same float32
products as one dense product of every sample and every patch; the greedy runs on integer counts by tile;
shapes are tried tallest first and the search stops once one reaches the target (no shorter one can win). The
coverage figures use the tiles too, and each sample's solid angle from its grid neighbours' rays (the
half-pixel differences only near the border of the valid pixels, ``_samples``).

Convention: source pixels with integer centres; rays are unit vectors of the source frame (x right, y down,
z forward); R = R_patch_from_source; patch sizes (h, w); f' in patch pixels per radian on the patch axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..cameras import Camera
from ..model.constraints import InputConstraints
from ..options import DEFAULT_DOWN, DEFAULT_FOV_PADDING, DEFAULT_UNDISTORT_FOV
from .geometry import patch_border_points, patch_intrinsics, rotations_toward_rays, rotations_z
from .patch import PatchCamera, PatchLayout

__all__ = ["plan_fov_layout", "make_ray_patch", "admissible_directions", "fov_coverage",
           "candidate_directions", "DEFAULT_FOV_TARGET"]

#: The greedy placement stops once this share of the valid source pixels is seen.
DEFAULT_FOV_TARGET = 0.995
#: ... or once the best patch adds less than this share.
_MIN_GAIN = 0.0005
_MAX_PATCHES = 64
#: Candidate directions over the whole sphere (fewer within a fisheye's cap).
_SPHERE_CANDIDATES = 1200
_SAMPLES = 8000
_COVERAGE_SAMPLES = 60000
_ADMIT = 12
#: Vertical fields of view (degrees) of the patch heights tried when the constraints leave the size free.
_PATCH_VFOVS = (36.0, 46.0, 56.0, 64.0)
#: ``_planning_mask``: side (pixels, a power of 2) of the coarsest blocks whose corners are solved.
_MASK_BLOCK = 32
#: Side (radians, about) of the planner's tiles of samples, tested against a patch as a whole (``_inside``) ...
_TILE_ANGLE = 0.35
#: ... and side (samples of the subsample grid) of the coverage's tiles.
_TILE = 8
#: Matrix products up to this many multiply-adds, which OpenBLAS runs on one thread (threads only cost here).
_BLAS_SERIAL = 65536 * 4
#: Slack of the tile test (unit-vector units): above float32's rounding of the exact test.
_TILE_SLACK = 1e-5


@dataclass(frozen=True)
class _Samples:
    """Valid source pixels seen by the planner: rays (S, 3), solid angle per sample (S,), position on the
    subsample grid (S, 2) int (column, row), the subsampling step (pixels)."""

    rays: np.ndarray
    solid_angle: np.ndarray
    grid: np.ndarray
    step: int


@dataclass(frozen=True)
class _Tiles:
    """Samples grouped in square blocks of the subsample grid: sample indices in tile order (S,),
    tile t holding order[bounds[t]:bounds[t + 1]]; each tile's unit centre ray (T, 3) and the sine of the angle
    within which it holds every sample (T,) (>= 1 where that angle reaches 90 degrees)."""

    order: np.ndarray
    bounds: np.ndarray
    centre: np.ndarray
    sin_radius: np.ndarray


def _fibonacci(n: int) -> np.ndarray:
    """n near-uniform unit vectors, (n, 3), the first one closest to +z."""
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _sees(camera: Camera, mask: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Whether source rays (..., 3) land on valid source pixels: the model's domain, the image, the mask."""
    xy, ok = camera.project(rays)
    ok = ok & camera.in_image(xy)
    H, W = mask.shape
    fx = np.floor(np.nan_to_num(xy[..., 0]) + 0.5)
    xi = np.mod(fx.astype(np.int64), W) if camera.wraps else np.clip(fx, 0, W - 1).astype(np.int64)
    yi = np.clip(np.floor(np.nan_to_num(xy[..., 1]) + 0.5), 0, H - 1).astype(np.int64)
    return ok & mask[yi, xi]


def _corner_state(camera: Camera, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(valid (n,), off-axis angle (n,), NaN where not valid for the model) of the pixels (xs, ys), solved as
    ``valid_mask`` does (the model's domain, the re-projection check, max_angle; no mask)."""
    xy = np.stack([xs, ys], axis=-1).astype(np.float64)
    with np.errstate(all="ignore"):
        _, ok, angle = camera._solve_flat(xy)
    return ok & (angle <= camera.max_angle), np.where(ok, angle, np.nan)


def _planning_mask(camera: Camera) -> np.ndarray:
    """``camera.valid_mask()`` (H, W) bool without solving every pixel: a quadtree over the pixel grid.

    Convention: pixel centres at integer coordinates. The corners of ``_MASK_BLOCK``-pixel blocks are solved;
    a block of side s whose corners all lie within the image circle (and the model's fold) by more than
    s / 2f radians (f = ``focal_per_radian``), or all outside it by as much, is filled from them; any other
    block is split into four, down to single pixels, which are solved. Exact where the valid region is
    smooth on the scale of a block (every model here: a disk-like domain); a camera whose per-pixel rays
    are already computed returns its own mask.
    """
    if "geometry" in camera._geometry_cell:
        return camera.valid_mask()
    H, W = camera.image_size
    s = _MASK_BLOCK
    ny, nx = -(-H // s), -(-W // s)
    gh, gw = ny * s + 1, nx * s + 1
    known = np.zeros(gh * gw, dtype=bool)
    valid = np.empty(gh * gw, dtype=bool)
    angle = np.empty(gh * gw)
    limit = min(camera.max_angle, float(getattr(camera, "fold_angle", math.pi)))
    f = float(camera.focal_per_radian)
    out = np.zeros((ny * s, nx * s), dtype=bool)
    by, bx = np.meshgrid(np.arange(ny) * s, np.arange(nx) * s, indexing="ij")
    by, bx = by.ravel(), bx.ravel()
    top = True
    while by.size:
        corners = np.stack([by * gw + bx, by * gw + bx + s, (by + s) * gw + bx, (by + s) * gw + bx + s], axis=1)
        flat = np.sort(corners.ravel())
        flat = flat[np.concatenate([[True], flat[1:] != flat[:-1]])]
        flat = flat[~known[flat]]
        if flat.size:
            yy, xx = np.divmod(flat, gw)
            known[flat] = True
            valid[flat], angle[flat] = _corner_state(camera, xx, yy)
        if s == 1:
            out[by, bx] = valid[corners[:, 0]]
            break
        v, a = valid[corners], angle[corners]
        margin = 0.5 * s / f
        with np.errstate(invalid="ignore"):
            inside = (v & (a <= limit - margin)).all(axis=1)
            outside = (~v & ~(a <= camera.max_angle + margin)).all(axis=1)
        if top:
            out.reshape(ny, s, nx, s)[...] = inside.reshape(ny, 1, nx, 1)
            top = False
        elif inside.any():
            d = np.arange(s)
            out[by[inside][:, None, None] + d[None, :, None], bx[inside][:, None, None] + d[None, None, :]] = True
        split = ~(inside | outside)
        by, bx, s = by[split], bx[split], s // 2
        by = np.concatenate([by, by, by + s, by + s])
        bx = np.concatenate([bx, bx + s, bx, bx + s])
    mask = out[:H, :W]
    return mask if camera.mask is None else mask & camera.mask


def candidate_directions(camera: Camera, mask: Optional[np.ndarray] = None, count: int = _SPHERE_CANDIDATES) -> np.ndarray:
    """Patch directions the planner may choose, (M, 3) unit rays: a Fibonacci lattice of ``count`` points over
    the sphere, kept where the camera sees them (within ``max_angle``, on a valid pixel), the optical axis first."""
    mask = _planning_mask(camera) if mask is None else mask
    d = _fibonacci(count)
    d = d[np.arccos(np.clip(d[:, 2], -1.0, 1.0)) <= camera.max_angle]
    d = np.concatenate([np.array([[0.0, 0.0, 1.0]]), d])
    return d[_sees(camera, mask, d)]


def _offset_solid_angle(camera: Camera, xy: np.ndarray, step: int) -> np.ndarray:
    """(n,) solid angle of the samples at pixels xy (n, 2): the cross product of the ray differences half a pixel
    either side in x and in y, times the subsampling step squared (four unprojections in one call)."""
    h = 0.5
    offsets = np.array([[-h, 0.0], [h, 0.0], [0.0, -h], [0.0, h]])
    rays, _ = camera.unproject((xy[None] + offsets[:, None]).reshape(-1, 2))
    rx0, rx1, ry0, ry1 = rays.reshape(4, -1, 3)
    return np.linalg.norm(np.cross(rx1 - rx0, ry1 - ry0), axis=1) * step * step


def _grid_interior(mask: np.ndarray, step: int, shape: tuple[int, int]) -> np.ndarray:
    """(shape) bool on the subsample grid mask[::step, ::step]: the pixel and its 3 x 3 neighbours all in mask
    (False where one falls outside the image)."""
    H, W = mask.shape
    out = np.ones(shape, dtype=bool)
    rows = np.arange(shape[0]) * step
    cols = np.arange(shape[1]) * step
    for d in (-1, 1):
        out &= ((rows + d >= 0) & (rows + d < H))[:, None]
        out &= ((cols + d >= 0) & (cols + d < W))[None, :]
    if bool(mask.all()):
        return out
    r = [np.clip(rows + d, 0, H - 1) for d in (-1, 0, 1)]
    c = [np.clip(cols + d, 0, W - 1) for d in (-1, 0, 1)]
    for ri in r:
        band = mask[ri]
        for ci in c:
            out &= band[:, ci]
    return out


def _samples(camera: Camera, mask: np.ndarray, count: int = _SAMPLES, solid: Optional[str] = "grid") -> _Samples:
    """A regular subsample of the valid source pixels, with each sample's solid angle.

    Convention: source pixels with integer centres. ``solid="exact"``: finite differences of the rays half a
    pixel apart, times the subsampling step squared (``_offset_solid_angle``); ``"grid"``: the same where a
    sample or one of its 3 x 3 pixels or 4 grid neighbours is not valid, elsewhere the cross product of the
    differences of the grid neighbours' rays over 4 (the same derivative at the step's scale, no solve);
    None: zeros (the planner weighs every sample 1). Samples are where the unprojection is valid (a valid
    unprojection is finite, so is every solid angle).
    """
    n_valid = int(np.count_nonzero(mask))
    if n_valid == 0:
        raise ValueError("the camera has no valid pixels (check max_angle and the mask)")
    step = max(1, int(math.sqrt(n_valid / count)))
    sub = mask[::step, ::step]
    ys, xs = np.nonzero(sub)
    xy = np.stack([xs * step, ys * step], axis=1).astype(np.float64)
    rays, ok = camera.unproject(xy)
    omega = np.zeros(len(xy))
    if solid == "exact":
        omega = _offset_solid_angle(camera, xy, step)
    elif solid == "grid":
        gh, gw = sub.shape
        whole = len(xy) == gh * gw and bool(ok.all())  # every grid position a sample (a full panorama)
        if whole:
            comps, grid_ok = np.ascontiguousarray(rays.T).reshape(3, gh, gw), sub
        else:
            comps = np.zeros((3, gh, gw))
            comps[:, ys, xs] = rays.T
            grid_ok = np.zeros((gh, gw), dtype=bool)
            grid_ok[ys, xs] = ok
        inner = np.zeros((gh, gw), dtype=bool)
        inner[1:-1, 1:-1] = (_grid_interior(mask, step, sub.shape)[1:-1, 1:-1] & grid_ok[1:-1, 1:-1]
                             & grid_ok[1:-1, :-2] & grid_ok[1:-1, 2:] & grid_ok[:-2, 1:-1] & grid_ok[2:, 1:-1])
        dx = comps[:, 1:-1, 2:] - comps[:, 1:-1, :-2]
        dy = comps[:, 2:, 1:-1] - comps[:, :-2, 1:-1]
        cx = dx[1] * dy[2] - dx[2] * dy[1]
        cy = dx[2] * dy[0] - dx[0] * dy[2]
        cz = dx[0] * dy[1] - dx[1] * dy[0]
        cell = np.zeros((gh, gw))
        cell[1:-1, 1:-1] = np.sqrt(cx * cx + cy * cy + cz * cz) / 4.0
        at = inner.ravel() if whole else inner[ys, xs]
        omega = np.where(at, cell.ravel() if whole else cell[ys, xs], 0.0)
        rim = np.flatnonzero(ok & ~at)
        if rim.size:
            omega[rim] = _offset_solid_angle(camera, xy[rim], step)
    grid_xy = np.stack([xs, ys], axis=1)
    if bool(ok.all()):
        return _Samples(rays, omega, grid_xy, step)
    return _Samples(rays[ok], omega[ok], grid_xy[ok], step)


def _tiles(samples: _Samples, side: int = _TILE) -> _Tiles:
    """``_Tiles`` of the samples (blocks of ``side`` x ``side`` positions of their subsample grid)."""
    gx, gy = samples.grid[:, 0] // side, samples.grid[:, 1] // side
    key = gy * (int(gx.max(initial=0)) + 1) + gx
    order = np.argsort(key, kind="stable")
    key = key[order]
    starts = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]])) if len(key) else np.zeros(0, np.int64)
    bounds = np.append(starts, len(key))
    rays = samples.rays[order]
    sums = np.add.reduceat(rays, starts, axis=0) if len(key) else np.zeros((0, 3))
    norm = np.linalg.norm(sums, axis=1, keepdims=True)
    centre = np.where(norm > 1e-12, sums / np.where(norm > 1e-12, norm, 1.0), [0.0, 0.0, 1.0])
    tile = np.repeat(np.arange(len(starts)), np.diff(bounds))
    cos_r = np.minimum.reduceat(np.einsum("ij,ij->i", rays, centre[tile]), starts) if len(key) else np.zeros(0)
    cos_r = np.clip(cos_r, -1.0, 1.0)
    sin_r = np.where(cos_r > 0, np.sqrt(np.maximum(0.0, 1.0 - cos_r * cos_r)), 1.0)
    return _Tiles(order, bounds, centre, sin_r)


def _frustum_planes(K_patch: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(5, 3) unit inward normals n (patch frame) of a patch's pyramid of rays q: inside iff n . q >= 0 for all
    five (the four sides of ``_inside_block``'s test and q_z > 0)."""
    h, w = size
    f, cu, cv = K_patch[0, 0], K_patch[0, 2], K_patch[1, 2]
    n = np.array([[f, 0.0, 0.5 + cu], [-f, 0.0, w - 0.5 - cu], [0.0, f, 0.5 + cv], [0.0, -f, h - 0.5 - cv],
                  [0.0, 0.0, 1.0]])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _tile_hits(R: np.ndarray, K_patch: np.ndarray, size: tuple[int, int], tiles: _Tiles
               ) -> tuple[np.ndarray, np.ndarray]:
    """(meets, within), each (M, T) bool, for M patches (R (M, 3, 3)) and the tiles' cones (centre c, radius r):
    a cone meets a half-space n . q >= 0 only if n . R c >= -sin(r), and lies in it if n . R c >= sin(r) (r < 90
    degrees); ``_TILE_SLACK`` above float32's rounding, so ``within`` tiles pass ``_inside_block`` everywhere and
    tiles not ``meets`` nowhere."""
    normals = (_frustum_planes(K_patch, size) @ R).reshape(-1, 3)  # (5M, 3): the planes in the source frame
    c = tiles.centre.T
    rows = max(5, _BLAS_SERIAL // (3 * max(1, c.shape[1])) // 5 * 5)
    dots = np.concatenate([normals[i : i + rows] @ c for i in range(0, len(normals), rows)])
    nearest = dots.reshape(len(R), 5, -1).min(axis=1)  # (M, T): the plane the centre is least inside
    meets = nearest >= -(tiles.sin_radius + _TILE_SLACK)
    within = (nearest >= tiles.sin_radius + _TILE_SLACK) & (tiles.sin_radius < 1.0)
    return meets, within


def _inside_block(rays32: np.ndarray, R: np.ndarray, K_patch: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(n, M) bool: which float32 rays (n, 3) fall inside each of M patches (R (M, 3, 3), one K_patch).

    Convention: u = f q_x / q_z + c_u lies in [-0.5, w - 0.5) iff f q_x is in [(-0.5 - c_u) q_z, (w - 0.5 - c_u)
    q_z) for q_z > 0 (likewise v), q = R ray one float32 matrix product (each entry the same, bit for bit, as in
    the product of all rays and patches), no division.
    """
    h, w = size
    f, cu, cv = K_patch[0, 0], K_patch[0, 2], K_patch[1, 2]
    m = len(R)
    n = len(rays32)
    Rt = R.transpose(1, 0, 2).reshape(-1, 3).T.astype(np.float32)
    if n == 1:  # a (1, 3) product would be a matrix-vector product: keep it a matrix one
        q = (np.concatenate([rays32, rays32]) @ Rt)[:1]
    else:  # pieces of at most _BLAS_SERIAL multiply-adds (OpenBLAS's single-thread size), none of one row
        rows = max(3, _BLAS_SERIAL // (9 * m))
        starts = list(range(0, n, rows))
        if n - starts[-1] == 1:
            starts[-1] -= 1
        q = np.concatenate([rays32[a:b] @ Rt for a, b in zip(starts, starts[1:] + [n])])
    qz = q[:, 2 * m :].astype(np.float64)  # the float64 values the mixed-type products promote to
    out = qz > 0
    fx = f * q[:, :m]
    out &= fx >= (-0.5 - cu) * qz
    out &= fx < (w - 0.5 - cu) * qz
    fy = f * q[:, m : 2 * m]
    out &= fy >= (-0.5 - cv) * qz
    out &= fy < (h - 0.5 - cv) * qz
    return out


@dataclass(frozen=True)
class _Incidence:
    """Which samples lie in which of M patches, by tile (``_Tiles``): patch m holds every sample of the tiles
    ``full[:, t]``; of the tiles ``part[:, t]``, the rows of ``blocks[t]`` ((n_t, P_t) float32 0/1, columns the
    patches ``members[t]`` = ``np.flatnonzero(part[:, t])`` in order; None where P_t = 0); ``owners[t]`` =
    ``np.flatnonzero(full[:, t])``."""

    tiles: _Tiles
    full: np.ndarray
    part: np.ndarray
    blocks: list
    members: list
    owners: list

    def counts(self) -> np.ndarray:
        """(M,) int64: the samples in each patch."""
        n = np.diff(self.tiles.bounds)
        out = self.full.astype(np.int64) @ n
        for block, members in zip(self.blocks, self.members):
            if block is not None:
                out[members] += block.sum(axis=0).astype(np.int64)
        return out


def _inside(R: np.ndarray, K_patch: np.ndarray, size: tuple[int, int], samples: _Samples, tiles: _Tiles
            ) -> _Incidence:
    """Which samples fall inside each of M patches (R (M, 3, 3), one K_patch), as ``_Incidence``: the values of
    the dense float32 product of every sample and patch (``_inside_block``); a tile is tested sample by sample
    only against the patches whose pyramid its cone meets but does not lie in (``_tile_hits``)."""
    rays32 = samples.rays[tiles.order].astype(np.float32)
    meets, full = _tile_hits(R, K_patch, size, tiles)
    part = meets & ~full
    blocks: list = []
    members: list = []
    owners: list = []
    part_t, full_t = np.ascontiguousarray(part.T), np.ascontiguousarray(full.T)
    for t in range(len(tiles.bounds) - 1):
        cand = np.flatnonzero(part_t[t])
        block = None
        if cand.size:
            block = _inside_block(rays32[tiles.bounds[t] : tiles.bounds[t + 1]], R[cand], K_patch, size
                                  ).astype(np.float32)
        blocks.append(block)
        members.append(cand)
        owners.append(np.flatnonzero(full_t[t]))
    return _Incidence(tiles, full, part, blocks, members, owners)


def _admissible(camera: Camera, mask: np.ndarray, R: np.ndarray, K_patch: np.ndarray, size: tuple[int, int],
                padding: float) -> np.ndarray:
    """(M,) bool: at most ``padding`` of each patch (an _ADMIT x _ADMIT grid of its pixels; with padding 0 also
    its border) lands outside the valid source pixels."""
    h, w = size
    gy = (np.arange(_ADMIT) + 0.5) / _ADMIT * h - 0.5
    gx = (np.arange(_ADMIT) + 0.5) / _ADMIT * w - 0.5
    X, Y = np.meshgrid(gx, gy)
    pts = np.stack([X.ravel(), Y.ravel()], 1)
    if padding <= 0:
        pts = np.concatenate([pts, patch_border_points(size, 12)])
    Kinv = np.linalg.inv(K_patch)
    r = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ Kinv.T
    src = np.empty((len(R), len(r), 3))
    for i in range(3):  # sum_j R[m, j, i] r[p, j] in the order of j: the values of the einsum "mji,pj->mpi"
        out = src[..., i]
        np.multiply(R[:, None, 0, i], r[None, :, 0], out=out)
        out += R[:, None, 1, i] * r[None, :, 1]
        out += R[:, None, 2, i] * r[None, :, 2]
    inside = _sees(camera, mask, src)
    if padding <= 0:
        return inside.all(axis=1)
    grid = inside[:, : _ADMIT * _ADMIT]
    return 1.0 - grid.mean(axis=1) <= padding + 1e-9


def make_ray_patch(camera: Camera, direction, size: tuple[int, int], focal: float, *, down=DEFAULT_DOWN,
                   roll: float = 0.0):
    """The ``PatchCamera`` of an (h, w) patch at f' looking along the source ray ``direction``, upright about
    ``down`` then turned by ``roll`` radians about its axis (as ``patch.make_patch``); ``H`` is None."""
    d = np.asarray(direction, np.float64).reshape(3)
    R = rotations_z(np.array([float(roll)]))[0] @ rotations_toward_rays(d[None], down,
                                                                         np.array([math.atan2(d[0], d[2])]))[0]
    xy, _ = camera.project(R[2][None])
    h, w = size
    return PatchCamera((float(xy[0, 0]), float(xy[0, 1])), (int(h), int(w)), patch_intrinsics((h, w), focal), R, None)


def admissible_directions(camera: Camera, directions: np.ndarray, size: tuple[int, int], focal: float, *,
                          padding: float = DEFAULT_FOV_PADDING, down=DEFAULT_DOWN,
                          roll: Optional[np.ndarray] = None) -> np.ndarray:
    """(M,) bool: which patches along M source rays (M, 3) keep at most ``padding`` of their pixels outside the
    camera's valid pixels (the planner's rule; ``roll`` (M,) radians as in ``make_ray_patch``)."""
    d = np.asarray(directions, np.float64).reshape(-1, 3)
    R = rotations_toward_rays(d, down, np.arctan2(d[:, 0], d[:, 2]))
    if roll is not None:
        R = rotations_z(np.broadcast_to(np.asarray(roll, np.float64), (len(d),))) @ R
    return _admissible(camera, _planning_mask(camera), R, patch_intrinsics(size, focal), size, padding)


def _greedy(inside: _Incidence, target: float, count: Optional[int]) -> tuple[list[int], float]:
    """Indices of greedily chosen patches of ``inside`` (every sample weighing 1) and the share of the samples
    they cover: each step takes the patch that sees the most samples no earlier patch sees, until ``target`` of
    them are seen or the best adds under ``_MIN_GAIN`` (or ``count`` patches); integer counts by tile."""
    tiles = inside.tiles
    total = float(len(tiles.order))
    covered = np.zeros(len(tiles.order), dtype=bool)
    n_covered = 0
    gains = inside.counts().astype(np.float64)
    chosen: list[int] = []
    limit = _MAX_PATCHES if count is None else count
    share = 0.0
    while len(chosen) < limit:
        k = int(np.argmax(gains))
        if count is None and (gains[k] / total < _MIN_GAIN or share >= target):
            break
        if gains[k] <= 0 and count is None:
            break
        chosen.append(k)
        for t in np.flatnonzero(inside.full[k] | inside.part[k]):
            lo, hi = tiles.bounds[t], tiles.bounds[t + 1]
            block = inside.blocks[t]
            if inside.part[k, t]:
                new = (block[:, np.searchsorted(inside.members[t], k)] > 0) & ~covered[lo:hi]
            else:
                new = ~covered[lo:hi]
            n_new = int(np.count_nonzero(new))
            if n_new == 0:
                continue
            covered[lo:hi] |= new
            n_covered += n_new
            gains[inside.owners[t]] -= n_new
            if block is not None:
                gains[inside.members[t]] -= block[new].sum(axis=0)  # exact: integer counts below 2**24
        share = float(n_covered / total)
        gains[k] = -1.0
    return chosen, share


def _shapes(camera: Camera, c: InputConstraints, f: float, patch_size: Optional[tuple[int, int]],
            budget: Optional[int], focal_free: bool) -> list[tuple[tuple[int, int], float]]:
    """(size (h, w), f') pairs to score: the given or fixed size at f', else heights of ``_PATCH_VFOVS`` at f' with
    the constraints' aspect (1.5 when free), rounded to the stride and kept under the pixel budget. A size below the
    constraints' pixel range is rendered at a larger f' (same field of view) where nothing fixes f'."""
    if patch_size is not None:
        return [(tuple(patch_size), f)]
    if c.input_size is not None:
        return [(tuple(c.input_size), f)]
    stride = c.stride
    lo, hi = c.aspect_range if c.aspect_range is not None else (1.5, 1.5)
    aspect = min(max(1.5, lo), hi)
    bound = budget
    if c.pixel_range is not None:
        bound = c.pixel_range[1] if bound is None else min(bound, c.pixel_range[1])
    out = []
    for vfov in _PATCH_VFOVS:
        t = math.tan(math.radians(vfov) / 2)
        fs = f
        if focal_free and c.pixel_range is not None and (2 * f * t) ** 2 * aspect < c.pixel_range[0]:
            fs = math.sqrt(c.pixel_range[0] / aspect) / (2 * t) * 1.02
        h = max(stride, int(round(2 * fs * t / stride)) * stride)
        w = max(stride, int(round(h * aspect / stride)) * stride)
        if bound is not None and h * w > bound:
            h = max(stride, int(math.sqrt(bound / aspect)) // stride * stride)
            w = max(stride, min(int(bound / h), int(round(h * aspect))) // stride * stride)
        if not c.size_violations((h, w)):
            out.append(((h, w), fs))
    return list(dict.fromkeys(out))


def fov_coverage(camera: Camera, patches, mask: Optional[np.ndarray] = None) -> tuple[float, float]:
    """(share of the valid source pixels, share of their solid angle) that some patch sees, over a subsample of
    about ``_COVERAGE_SAMPLES`` valid pixels (solid angles: ``_samples(solid="grid")``)."""
    mask = _planning_mask(camera) if mask is None else mask
    s = _samples(camera, mask, _COVERAGE_SAMPLES, solid="grid")
    tiles = _tiles(s)
    rays32 = s.rays[tiles.order].astype(np.float32)
    counts = np.diff(tiles.bounds)
    seen = np.zeros(len(rays32), dtype=bool)
    for p in patches:
        meets, full = _tile_hits(p.R[None], p.K, p.size, tiles)
        seen |= np.repeat(full[0], counts)
        idx = np.flatnonzero(np.repeat(meets[0] & ~full[0], counts) & ~seen)
        if idx.size:
            seen[idx] |= _inside_block(rays32[idx], p.R[None], p.K, p.size)[:, 0]
    seen_at = np.empty_like(seen)
    seen_at[tiles.order] = seen  # the samples' own order: the same sums as testing them one by one
    return float(seen_at.mean()), float(s.solid_angle[seen_at].sum() / s.solid_angle.sum())


def plan_fov_layout(
    camera: Camera, *, constraints: Optional[InputConstraints] = None, method: str = "warp",
    patch_size: Optional[tuple[int, int]] = None, num_patches: Optional[int] = None, focal: Optional[float] = None,
    padding: Optional[float] = None, down=DEFAULT_DOWN, budget: Optional[int] = None, target: float = DEFAULT_FOV_TARGET,
    undistort_fov: float = DEFAULT_UNDISTORT_FOV,
):
    """The patch cameras of a source ``camera`` (module docstring): a ``PatchLayout`` whose patches have
    ``H = None`` (ray layouts). ``method="undistort"`` is one square patch along the optical axis covering
    ``undistort_fov`` degrees. ``focal`` defaults to the constraints' ``render_focal``, else the camera's
    ``focal_per_radian``; ``budget`` bounds the pixels of a planned patch; ``padding`` None is
    ``DEFAULT_FOV_PADDING``."""
    c = constraints if constraints is not None else InputConstraints()
    f = float(focal if focal is not None else c.render_focal if c.render_focal is not None else camera.focal_per_radian)
    mask = _planning_mask(camera)
    padding = DEFAULT_FOV_PADDING if padding is None else float(padding)
    notes: tuple[str, ...] = ()
    if method == "undistort":
        f, size, notes = _undistort_shape(c, f, patch_size, budget, undistort_fov, focal is not None)
        R = rotations_toward_rays(np.array([[0.0, 0.0, 1.0]]), down)
        chosen_R, chosen_size = R, size
    else:
        samples = _samples(camera, mask, solid=None)
        tiles = _tiles(samples, max(2, round(_TILE_ANGLE * camera.focal_per_radian / samples.step)))
        directions = candidate_directions(camera, mask)
        azimuths = np.arctan2(directions[:, 0], directions[:, 2])
        Rs = rotations_toward_rays(directions, down, azimuths)
        best = None
        focal_free = focal is None and c.render_focal is None
        shapes = _shapes(camera, c, f, patch_size, budget, focal_free)
        # tallest first: once a shape reaches the target, no shorter one can win (the key below)
        for index in sorted(range(len(shapes)), key=lambda i: -shapes[i][0][0]):
            size, fs = shapes[index]
            if best is not None and not best[0][0] and size[0] < -best[0][2]:
                break
            K_patch = patch_intrinsics(size, fs)
            ok = _admissible(camera, mask, Rs, K_patch, size, padding)
            if not ok.any():
                continue
            inside = _inside(Rs[ok], K_patch, size, samples, tiles)
            picks, share = _greedy(inside, target, num_patches)
            reached = min(share, target) >= target - 1e-9
            # the tallest patch that reaches the target (vertical context matters most, and fewer patches),
            # else the best coverage; ties go to the earlier shape
            key = (not reached, 0.0 if reached else -share, -size[0], len(picks), index)
            if best is None or key < best[0]:
                best = (key, size, fs, Rs[ok][picks])
        if best is None:
            tried = ", ".join(f"{h}x{w} at f'={g:.1f}" for (h, w), g in _shapes(camera, c, f, patch_size, budget,
                                                                                 focal_free))
            if not tried:
                raise ValueError(f"no patch size satisfies the constraints at f'={f:.1f} for the {camera.model} camera "
                                 f"(stride {c.stride}, pixel range {c.pixel_range}, aspect range {c.aspect_range}): "
                                 "give patch_size or focal")
            raise ValueError(f"no admissible patch: no patch of {tried} keeps at most padding={padding} of its "
                             "pixels outside the camera's valid pixels: use a smaller patch_size or focal, or a "
                             "larger padding")
        _, chosen_size, f, chosen_R = best
    K_patch = patch_intrinsics(chosen_size, f)
    patches = []
    for R in chosen_R:
        xy, _ = camera.project(R[2][None])
        patches.append(PatchCamera((float(xy[0, 0]), float(xy[0, 1])), chosen_size, K_patch.copy(), R, None))
    cov, solid = fov_coverage(camera, patches, mask)
    return PatchLayout(camera.image_size, camera.pinhole_K(), tuple(patches), method, "upright", float(padding),
                       cov, None, notes, camera, tuple(float(v) for v in np.asarray(down, np.float64)), solid)


def _undistort_shape(c: InputConstraints, f: float, patch_size, budget: Optional[int], fov_deg: float,
                     focal_given: bool) -> tuple[float, tuple[int, int], tuple[str, ...]]:
    """(f', (s, s), notes) of the one rectified square view of ``fov_deg`` degrees."""
    if not 1.0 <= fov_deg < 179.0:
        raise ValueError(f"undistort_fov must be in [1, 179) degrees, got {fov_deg!r}")
    if patch_size is not None:
        h, w = patch_size
        return f, (int(h), int(w)), ()
    t = math.tan(math.radians(fov_deg) / 2)
    stride = c.stride
    s = max(stride, int(round(2 * f * t / stride)) * stride)
    notes: tuple[str, ...] = ()
    if budget is not None and s * s > budget and c.render_focal is None and not focal_given:
        s_new = max(stride, int(math.sqrt(budget)) // stride * stride)
        notes = (f"the {fov_deg:g}-degree undistorted view at f'={f:.1f} would be {s}x{s} pixels, over the bound of "
                 f"{budget:,}: rendered at {s_new}x{s_new} (f'={s_new / (2 * t):.1f}) instead",)
        s, f = s_new, s_new / (2 * t)
    return f, (s, s), notes
