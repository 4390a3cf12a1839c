"""Planning over the field of view: warp patch cameras for any source camera (DESIGN.md "Any camera").

A patch of a non-pinhole source is a pinhole camera K' = ``patch_intrinsics((h, w), f')`` looking along a
source ray d, upright about the "down" direction g (``geometry.rotation_toward_ray``). The planner places
patches greedily: candidate directions cover the camera's field of view evenly (a Fibonacci lattice
within ``max_angle``); a candidate is admissible when at most ``padding`` of its pixels land outside the
source's valid pixels; each step takes the admissible patch that sees the most valid pixels no earlier
patch sees, until ``target`` of them are seen. Shapes (h, w) are scored by the pixels the model must read
to reach that coverage. Everything is deterministic.

Convention: source pixels with integer centres; rays are unit vectors of the source frame (x right, y down,
z forward); R = R_patch_from_source; patch sizes (h, w); f' in patch pixels per radian on the patch axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .cameras import Camera
from .constraints import InputConstraints
from .geometry import DEFAULT_DOWN, patch_border_points, patch_intrinsics, rotations_toward_rays, rotations_z
from .patch_camera import PatchCamera, PatchLayout

__all__ = ["plan_fov_layout", "make_ray_patch", "admissible_directions", "fov_coverage",
           "candidate_directions", "DEFAULT_FOV_TARGET",
           "DEFAULT_UNDISTORT_FOV", "DEFAULT_FOV_PADDING"]

#: ``padding=None`` of a non-pinhole source: a patch may reach this far past the image circle (at padding 0 the
#: rectangles cannot follow a fisheye's round edge: 94% of the KITTI-360 frame's valid pixels, 99% at 0.25).
DEFAULT_FOV_PADDING = 0.25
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
#: ``method="undistort"``: the field of view of the one rectified view (the usual workaround).
DEFAULT_UNDISTORT_FOV = 120.0


@dataclass(frozen=True)
class _Samples:
    """Valid source pixels seen by the planner: rays (S, 3), solid angle per sample (S,)."""

    rays: np.ndarray
    solid_angle: np.ndarray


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
    xi = np.clip(np.floor(np.nan_to_num(xy[..., 0]) + 0.5), 0, W - 1).astype(np.int64)
    yi = np.clip(np.floor(np.nan_to_num(xy[..., 1]) + 0.5), 0, H - 1).astype(np.int64)
    if camera.wraps:
        xi = np.mod(np.floor(np.nan_to_num(xy[..., 0]) + 0.5).astype(np.int64), W)
    return ok & mask[yi, xi]


def candidate_directions(camera: Camera, mask: Optional[np.ndarray] = None, count: int = _SPHERE_CANDIDATES) -> np.ndarray:
    """Patch directions the planner may choose, (M, 3) unit rays: a Fibonacci lattice of ``count`` points over
    the sphere, kept where the camera sees them (within ``max_angle``, on a valid pixel), the optical axis first."""
    mask = camera.valid_mask() if mask is None else mask
    d = _fibonacci(count)
    d = d[np.arccos(np.clip(d[:, 2], -1.0, 1.0)) <= camera.max_angle]
    d = np.concatenate([np.array([[0.0, 0.0, 1.0]]), d])
    return d[_sees(camera, mask, d)]


def _samples(camera: Camera, mask: np.ndarray, count: int = _SAMPLES) -> _Samples:
    """A regular subsample of the valid source pixels, with each sample's solid angle (finite differences of
    the rays half a pixel apart, times the subsampling step squared)."""
    H, W = mask.shape
    n_valid = int(mask.sum())
    if n_valid == 0:
        raise ValueError("the camera has no valid pixels (check max_angle and the mask)")
    step = max(1, int(math.sqrt(n_valid / count)))
    ys, xs = np.nonzero(mask[::step, ::step])
    xy = np.stack([xs * step, ys * step], axis=1).astype(np.float64)
    rays, ok = camera.unproject(xy)
    h = 0.5
    rx0, _ = camera.unproject(xy - [h, 0.0])
    rx1, _ = camera.unproject(xy + [h, 0.0])
    ry0, _ = camera.unproject(xy - [0.0, h])
    ry1, _ = camera.unproject(xy + [0.0, h])
    omega = np.linalg.norm(np.cross(rx1 - rx0, ry1 - ry0), axis=1) * step * step
    keep = ok & np.isfinite(omega)
    return _Samples(rays[keep], np.where(keep, omega, 0.0)[keep])


def _project_to_patch(R: np.ndarray, K_patch: np.ndarray, size: tuple[int, int], rays: np.ndarray) -> np.ndarray:
    """(M, S) bool: which rays (S, 3) fall inside each of M patches (R (M, 3, 3), one K_patch).

    u = f q_x / q_z + c_u lies in [-0.5, w - 0.5) iff f q_x is in [(-0.5 - c_u) q_z, (w - 0.5 - c_u) q_z) for
    q_z > 0 (likewise v): one float32 matrix product, no division.
    """
    h, w = size
    f, cu, cv = K_patch[0, 0], K_patch[0, 2], K_patch[1, 2]
    q = rays.astype(np.float32) @ R.reshape(-1, 3).T.astype(np.float32)
    qx, qy, qz = (q[:, k::3].T for k in range(3))
    return ((qz > 0) & (f * qx >= (-0.5 - cu) * qz) & (f * qx < (w - 0.5 - cu) * qz)
            & (f * qy >= (-0.5 - cv) * qz) & (f * qy < (h - 0.5 - cv) * qz))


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
    src = np.einsum("mji,pj->mpi", R, r)
    inside = _sees(camera, mask, src)
    if padding <= 0:
        return inside.all(axis=1)
    grid = inside[:, : _ADMIT * _ADMIT]
    return 1.0 - grid.mean(axis=1) <= padding + 1e-9


def make_ray_patch(camera: Camera, direction, size: tuple[int, int], focal: float, *, down=DEFAULT_DOWN,
                   roll: float = 0.0):
    """The ``PatchCamera`` of an (h, w) patch at f' looking along the source ray ``direction``, upright about
    ``down`` then turned by ``roll`` radians about its axis (as ``layout.make_patch``); ``H`` is None."""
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
    return _admissible(camera, camera.valid_mask(), R, patch_intrinsics(size, focal), size, padding)


def _greedy(inside: np.ndarray, weights: np.ndarray, target: float, count: Optional[int]) -> tuple[list[int], float]:
    """Indices of greedily chosen candidates and the share of ``weights`` they cover."""
    total = float(weights.sum())
    covered = np.zeros(inside.shape[1], dtype=bool)
    gains = inside.astype(np.float64) @ weights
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
        new = inside[k] & ~covered
        covered |= new
        share = float(weights[covered].sum() / total)
        gains -= inside[:, new].astype(np.float64) @ weights[new]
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
    """(share of the valid source pixels, share of their solid angle) that some patch sees."""
    mask = camera.valid_mask() if mask is None else mask
    s = _samples(camera, mask, _COVERAGE_SAMPLES)
    seen = np.zeros(len(s.rays), dtype=bool)
    for p in patches:
        seen |= _project_to_patch(p.R[None], p.K, p.size, s.rays)[0]
    return float(seen.mean()), float(s.solid_angle[seen].sum() / s.solid_angle.sum())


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
    mask = camera.valid_mask()
    padding = DEFAULT_FOV_PADDING if padding is None else float(padding)
    notes: tuple[str, ...] = ()
    if method == "undistort":
        f, size, notes = _undistort_shape(c, f, patch_size, budget, undistort_fov, focal is not None)
        R = rotations_toward_rays(np.array([[0.0, 0.0, 1.0]]), down)
        chosen_R, chosen_size = R, size
    else:
        samples = _samples(camera, mask)
        weights = np.ones(len(samples.rays))
        directions = candidate_directions(camera, mask)
        azimuths = np.arctan2(directions[:, 0], directions[:, 2])
        Rs = rotations_toward_rays(directions, down, azimuths)
        best = None
        focal_free = focal is None and c.render_focal is None
        for size, fs in _shapes(camera, c, f, patch_size, budget, focal_free):
            K_patch = patch_intrinsics(size, fs)
            ok = _admissible(camera, mask, Rs, K_patch, size, padding)
            if not ok.any():
                continue
            inside = _project_to_patch(Rs[ok], K_patch, size, samples.rays)
            picks, share = _greedy(inside, weights, target, num_patches)
            reached = min(share, target) >= target - 1e-9
            # the tallest patch that reaches the target (vertical context matters most, and fewer patches),
            # else the best coverage
            key = (not reached, 0.0 if reached else -share, -size[0], len(picks))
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
