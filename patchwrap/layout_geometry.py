"""Per-layout geometry on a device: everything extraction and merging read that does not depend on pixels.

A layout fixes, for every patch pixel, the source point it samples and, for every source pixel a patch reaches,
the patch pixel it reads back, its Gaussian weight and the factor from patch z-depth to the output depth. None
of it depends on the image or the predicted depths, so it is built once per (layout, device, dtype) (and weight
and depth kind for the merge), in float64, stored in the working dtype and kept in a bounded
``ToleranceCache`` under the layout's content: a second ``predict`` with the same camera does one
``grid_sample`` per batch and one accumulation pass, nothing else (MONAI's cached importance map, extended
to geometry).

Convention: source and patch pixels with integer centres; ``grid_sample`` with ``align_corners=False`` reads
x_n = (2x + 1) / W - 1. Homography layouts: q = H p for source pixel p, u = (q_x, q_y) / q_z, r_z = q_z
(DESIGN.md "Depth between frames"); ray layouts: q = R rhat with rhat the unit ray of p (``ray_maps``). Patch
coordinates and weights are computed in float64 and stored in the working dtype (float32 unless the data are
float64).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any, Optional, Union

import numpy as np
import torch

from .cache import ToleranceCache
from .depth_kinds import DepthKind, camera_cache_key, depth_kind_factor
from .geometry import footprint, pixel_grid
from .patch_camera import PatchCamera, PatchLayout
from .ray_maps import patch_boxes, patch_source_points, source_rays

__all__ = ["SamplingGeometry", "MergeGeometry", "PatchFootprint", "sampling_geometry", "merge_geometry",
           "layout_cache_key", "footprint_box", "dominant_patch", "GEOMETRY_CACHE", "LOG_WEIGHT_FLOOR"]

#: Weights below exp(LOG_WEIGHT_FLOOR) of the strongest patch at a pixel are raised to it: far below float32's
#: resolution of the sum when that patch predicts the pixel, and still a proper (uniform) weight when it does not.
LOG_WEIGHT_FLOOR = -60.0

#: Geometry of recently used layouts, at most 16 entries and 2 GiB (the newest entry always stays).
GEOMETRY_CACHE: ToleranceCache[Any] = ToleranceCache(16, max_bytes=2 << 30)


def footprint_box(H: np.ndarray, size: tuple[int, int], image_size: tuple[int, int]) -> tuple[int, int, int, int]:
    """Integer pixel box (x0, x1, y0, y1), half-open, of the image pixels a patch can reach."""
    H_img, W_img = image_size
    corners, in_front = footprint(H, size)
    if not in_front:
        return 0, W_img, 0, H_img
    x, y = corners[:, 0], corners[:, 1]
    x0 = int(np.clip(math.floor(x.min()), 0, W_img))
    x1 = int(np.clip(math.ceil(x.max()) + 1, 0, W_img))
    y0 = int(np.clip(math.floor(y.min()), 0, H_img))
    y1 = int(np.clip(math.ceil(y.max()) + 1, 0, H_img))
    return x0, x1, y0, y1


def layout_cache_key(layout: PatchLayout) -> tuple[Hashable, tuple[np.ndarray, ...]]:
    """(exact part, float arrays) of a layout's content for ``ToleranceCache``: sizes, method, patch count, crop
    offsets and the camera model are exact; K, the patch intrinsics and rotations and the camera's parameters are
    compared within the cache's relative tolerance. Kept on the layout (it never changes)."""
    key = layout.__dict__.get("_content_key")
    if key is None:
        cam_exact, cam_arrays = camera_cache_key(layout.camera) if layout.camera is not None else (None, ())
        crops = tuple(p.crop_offset for p in layout.patches) if layout.patches[0].is_crop else None
        exact = (tuple(layout.image_size), tuple(layout.patch_size), layout.method, len(layout), crops, cam_exact)
        arrays = (np.asarray(layout.K, np.float64), np.stack([p.K for p in layout.patches]),
                  np.stack([p.R for p in layout.patches]), *cam_arrays)
        key = (exact, arrays)
        object.__setattr__(layout, "_content_key", key)
    return key


def _cached(layout: PatchLayout, what: Hashable, build: Callable[[], Any], cache: bool) -> Any:
    if not cache:
        return build()
    exact, arrays = layout_cache_key(layout)
    return GEOMETRY_CACHE.get((what, exact), arrays, build)


def _nbytes(*tensors: Optional[torch.Tensor]) -> int:
    return sum(t.numel() * t.element_size() for t in tensors if t is not None)


def _crop_overlap(p: PatchCamera, image_size: tuple[int, int]) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    """Slices of the image and of the crop patch that overlap."""
    H_img, W_img = image_size
    h, w = p.size
    x0, y0 = p.crop_offset
    xa, xb = max(x0, 0), min(x0 + w, W_img)
    ya, yb = max(y0, 0), min(y0 + h, H_img)
    xb, yb = max(xa, xb), max(ya, yb)
    return (slice(ya, yb), slice(xa, xb)), (slice(ya - y0, yb - y0), slice(xa - x0, xb - x0))


@dataclass(frozen=True, eq=False)
class SamplingGeometry:
    """How the patches of one layout read the source, on one device.

    ``valid`` (N, h, w) bool: the patch pixel sees the source (inside the image, in front, all 2 x 2 pixels of its
    bilinear read valid for ray layouts); ``valid_count`` (N,) of them; ``all_valid`` (N,) numpy bool, whether
    every pixel of the patch is; ``K_patches`` (N, 3, 3) float32.
    Warps: ``grid`` (N, h, w, 2) normalised coordinates in the working dtype, clamped to the outer pixel centres
    where valid (``grid_sample``'s border padding) and far outside where not, so zeros padding returns 0 there;
    ``wrap``: a full panorama, sampled with one wrapped column on each side. Crops: ``crops`` per patch the
    (image, patch) slices that overlap, ``grid`` None.
    """

    image_size: tuple[int, int]
    patch_size: tuple[int, int]
    valid: torch.Tensor
    valid_count: torch.Tensor
    all_valid: np.ndarray
    K_patches: torch.Tensor
    grid: Optional[torch.Tensor]
    wrap: bool
    crops: Optional[tuple[tuple[tuple[slice, slice], tuple[slice, slice]], ...]]

    @property
    def nbytes(self) -> int:
        return _nbytes(self.valid, self.valid_count, self.K_patches, self.grid)

    def __len__(self) -> int:
        return self.valid.shape[0]


def _homography_points(layout: PatchLayout, device) -> tuple[torch.Tensor, torch.Tensor]:
    """Image points read by every patch pixel, (N, h, w, 2) float64, and their homogeneous scale (N, h, w)."""
    g = pixel_grid(layout.patch_size, dtype=torch.float64, device=device)
    Hinv = torch.as_tensor(np.stack([np.linalg.inv(p.H) for p in layout.patches]), dtype=torch.float64, device=device)
    q = torch.einsum("nij,hwj->nhwi", Hinv[:, :, :2], g) + Hinv[:, None, None, :, 2]
    s = q[..., 2]
    return q[..., :2] / s.unsqueeze(-1), s


def sample_points(layout: PatchLayout, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Source pixels read by every patch pixel (N, h, w, 2) float64 and whether each sees the source (N, h, w):
    through H^-1 for homography layouts (inside [-0.5, W - 0.5] x [-0.5, H - 0.5], in front), through rays for
    ray layouts (``ray_maps.patch_source_points``)."""
    if layout.is_ray:
        return patch_source_points(layout, device)
    H_img, W_img = layout.image_size
    xy, s = _homography_points(layout, device)
    x, y = xy[..., 0], xy[..., 1]
    return xy, (s > 0) & (x >= -0.5) & (x <= W_img - 0.5) & (y >= -0.5) & (y <= H_img - 0.5)


def _build_sampling(layout: PatchLayout, device: torch.device, dtype: torch.dtype) -> SamplingGeometry:
    H_img, W_img = layout.image_size
    h, w = layout.patch_size
    K_patches = layout.K_patches(dtype=torch.float32, device=device)
    if layout.patches[0].is_crop:
        crops = tuple(_crop_overlap(p, layout.image_size) for p in layout.patches)
        valid = torch.zeros((len(layout), h, w), dtype=torch.bool, device=device)
        for i, (_, (pys, pxs)) in enumerate(crops):
            valid[i, pys, pxs] = True
        return _sampling(layout, valid, K_patches, None, False, crops)
    xy, ok = sample_points(layout, device)
    wrap = layout.is_ray and layout.source_camera.wraps
    shift, W_src = (1, W_img + 2) if wrap else (0, W_img)
    x = xy[..., 0].clamp(0, W_img - 1) + shift
    y = xy[..., 1].clamp(0, H_img - 1)
    outside = torch.tensor(-4.0, dtype=torch.float64, device=device)
    grid = torch.stack((torch.where(ok, (2 * x + 1) / W_src - 1, outside),
                        torch.where(ok, (2 * y + 1) / H_img - 1, outside)), -1).to(dtype)
    return _sampling(layout, ok, K_patches, grid.contiguous(), wrap, None)


def _sampling(layout: PatchLayout, valid: torch.Tensor, K_patches, grid, wrap, crops) -> SamplingGeometry:
    count = valid.flatten(1).sum(1)
    all_valid = (count == valid[0].numel()).cpu().numpy()
    return SamplingGeometry(layout.image_size, layout.patch_size, valid, count, all_valid, K_patches, grid, wrap, crops)


def sampling_geometry(layout: PatchLayout, device=None, dtype: torch.dtype = torch.float32, *,
                      cache: bool = True) -> SamplingGeometry:
    """The ``SamplingGeometry`` of ``layout`` on ``device`` with grids in ``dtype`` (float32 or float64), from
    ``GEOMETRY_CACHE`` (``cache=False``: built afresh and not stored, e.g. for one-off random layouts)."""
    device = torch.device(device) if device is not None else torch.device("cpu")
    return _cached(layout, ("sampling", str(device), dtype), lambda: _build_sampling(layout, device, dtype), cache)


@dataclass(frozen=True, eq=False)
class PatchFootprint:
    """What one patch adds to the merge, over the box ``box`` (rows, cols) of source pixels it reaches.

    ``weight`` (bh, bw): exp(log c - m), c the patch's weight at the pixel and m the largest log-weight of any patch
    there (so the dominant patch weighs 1), floored at exp(``LOG_WEIGHT_FLOOR``), 0 where the patch does not see
    the pixel. ``index`` (bh, bw) int32: the patch pixel (flat, nearest) each source pixel reads, or None for a
    crop, whose patch pixels ``patch_box`` align with the box. ``factor`` (bh, bw): output depth = patch z-depth
    times it (1 / r_z, or 1 / q_z times the depth-kind conversion), None where it is 1.
    """

    box: tuple[slice, slice]
    weight: torch.Tensor
    index: Optional[torch.Tensor]
    patch_box: Optional[tuple[slice, slice]]
    factor: Optional[torch.Tensor]


@dataclass(frozen=True, eq=False)
class MergeGeometry:
    """Per patch its ``PatchFootprint`` (None where it reaches no source pixel), for one layout, device, dtype,
    weight and output ``depth_kind``; ``coverage`` (H, W) int32: how many patches see each source pixel, and ``seen``
    (H, W) bool: whether any does (what a merge with no missing depth returns)."""

    image_size: tuple[int, int]
    patch_size: tuple[int, int]
    depth_kind: DepthKind
    dtype: torch.dtype
    footprints: tuple[Optional[PatchFootprint], ...]
    coverage: torch.Tensor
    seen: torch.Tensor

    @property
    def nbytes(self) -> int:
        patches = sum(_nbytes(f.weight, f.index, f.factor) for f in self.footprints if f is not None)
        return _nbytes(self.coverage, self.seen) + patches

    def __len__(self) -> int:
        return len(self.footprints)


def patch_coordinates(layout: PatchLayout, device):
    """Per patch: (box of image slices or None, u, v, 1 / q_z, in front) over the box's pixels, float64.

    Homography layouts: q = H p, so u = q_x / q_z and z = z' / q_z is the image z-depth. Ray layouts: q = R rhat
    for each source pixel's unit ray rhat, u = pi(K' q), and z' / q_z is the distance along rhat. Patch
    coordinates are float64: at the far edges of wide patches the log-weight is about -200 and float32
    coordinates would shift the weights between patches by 1e-4.
    """
    h, w = layout.patch_size
    H_img, W_img = layout.image_size
    if layout.is_ray:
        rays, valid = source_rays(layout, device)
        for p, (x0, x1, y0, y1) in zip(layout.patches, patch_boxes(layout)):
            if x1 <= x0 or y1 <= y0:
                yield None, None, None, None, None
                continue
            box = (slice(y0, y1), slice(x0, x1))
            q = rays[box] @ torch.as_tensor(p.R, dtype=torch.float64, device=device).T
            qz = q[..., 2]
            front = valid[box] & (qz > 0)
            inv = 1.0 / torch.where(front, qz, torch.ones_like(qz))
            u = p.K[0, 0] * q[..., 0] * inv + p.K[0, 2]
            v = p.K[1, 1] * q[..., 1] * inv + p.K[1, 2]
            yield box, u, v, inv, front
        return
    for p in layout.patches:
        x0, x1, y0, y1 = footprint_box(p.H, (h, w), (H_img, W_img))
        if x1 <= x0 or y1 <= y0:
            yield None, None, None, None, None
            continue
        xs = torch.arange(x0, x1, dtype=torch.float64, device=device)
        ys = torch.arange(y0, y1, dtype=torch.float64, device=device)[:, None]
        Hm = p.H
        r_z = Hm[2, 0] * xs + (Hm[2, 1] * ys + Hm[2, 2])
        inv = 1.0 / r_z
        u = (Hm[0, 0] * xs + (Hm[0, 1] * ys + Hm[0, 2])) * inv
        v = (Hm[1, 0] * xs + (Hm[1, 1] * ys + Hm[1, 2])) * inv
        yield (slice(y0, y1), slice(x0, x1)), u, v, inv, r_z > 0


def log_weight(weight: Union[str, Callable], u: torch.Tensor, v: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Log of the merge weight at continuous patch coordinates (u, v): the seed paper's Gaussian (eq. 14),
    uniform, or a callable ``(u, v, h, w) -> log-weight``."""
    if weight == "gaussian":
        return ((u - (w - 1) / 2) ** 2 + (v - (h - 1) / 2) ** 2) * (-1.0 / (w + h))
    if weight == "uniform":
        return torch.zeros_like(u)
    return torch.as_tensor(weight(u, v, h, w), dtype=u.dtype, device=u.device).expand_as(u)


def _tight(ok: torch.Tensor) -> Optional[tuple[slice, slice]]:
    """The bounding box of the True entries of ``ok`` (rows, cols), or None."""
    rows, cols = ok.any(1), ok.any(0)
    if not bool(rows.any()):
        return None
    r = torch.nonzero(rows)[:, 0]
    c = torch.nonzero(cols)[:, 0]
    return slice(int(r[0]), int(r[-1]) + 1), slice(int(c[0]), int(c[-1]) + 1)


def _build_merge(layout: PatchLayout, device: torch.device, dtype: torch.dtype, weight, kind: DepthKind
                 ) -> MergeGeometry:
    h, w = layout.patch_size
    H_img, W_img = layout.image_size
    factor_img, seen = depth_kind_factor(layout, kind, device)
    crop = layout.patches[0].is_crop
    parts = []
    m = torch.full((H_img, W_img), -math.inf, dtype=dtype, device=device)
    for p, (box, u, v, inv, front) in zip(layout.patches, patch_coordinates(layout, device)):
        if box is None:
            parts.append(None)
            continue
        ok = front & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
        if seen is not None:
            ok &= seen[box]
        lw = log_weight(weight, u, v, h, w).to(dtype)
        ok &= torch.isfinite(lw)
        tight = _tight(ok)
        if tight is None:
            parts.append(None)
            continue
        box = tuple(slice(b.start + t.start, b.start + t.stop) for b, t in zip(box, tight))
        ok, u, v, inv, lw = ok[tight], u[tight], v[tight], inv[tight], lw[tight]
        lw = lw.masked_fill(~ok, -math.inf)
        m[box] = torch.maximum(m[box], lw)
        factor = None if crop else inv
        if factor_img is not None:
            factor = factor_img[box] if factor is None else factor * factor_img[box]
        if factor is not None:
            factor = torch.where(ok, factor, torch.zeros_like(factor)).to(dtype)
        if crop:
            x0, y0 = p.crop_offset
            index, patch_box = None, (slice(box[0].start - y0, box[0].stop - y0),
                                      slice(box[1].start - x0, box[1].stop - x0))
        else:
            flat = torch.floor(v + 0.5).clamp_(0, h - 1) * w + torch.floor(u + 0.5).clamp_(0, w - 1)
            index, patch_box = flat.to(torch.int32), None
        parts.append((box, ok, lw, index, patch_box, factor))
    footprints = []
    count = torch.zeros((H_img, W_img), dtype=torch.int32, device=device)
    for part in parts:
        if part is None:
            footprints.append(None)
            continue
        box, ok, lw, index, patch_box, factor = part
        rel = (lw.double() - m[box].double()).clamp_min(LOG_WEIGHT_FLOOR)
        wgt = torch.where(ok, torch.exp(rel), torch.zeros_like(rel)).to(dtype)
        count[box] += ok.to(torch.int32)
        footprints.append(PatchFootprint(box, wgt, index, patch_box, factor))
    return MergeGeometry(layout.image_size, layout.patch_size, kind, dtype, tuple(footprints), count, count > 0)


def merge_geometry(layout: PatchLayout, device=None, dtype: torch.dtype = torch.float32, *,
                   weight: Union[str, Callable] = "gaussian", depth_kind: Optional[DepthKind] = None,
                   cache: bool = True) -> MergeGeometry:
    """The ``MergeGeometry`` of ``layout`` on ``device`` in ``dtype`` for ``weight`` and output ``depth_kind``
    (default ``layout.depth_kind``: no conversion), from ``GEOMETRY_CACHE`` unless ``cache=False``."""
    device = torch.device(device) if device is not None else torch.device("cpu")
    kind = depth_kind or layout.depth_kind
    return _cached(layout, ("merge", str(device), dtype, weight, kind),
                   lambda: _build_merge(layout, device, dtype, weight, kind), cache)


def dominant_patch(layout: PatchLayout, device=None, *, weight: Union[str, Callable] = "gaussian") -> torch.Tensor:
    """(H, W) int64: per source pixel the patch whose merge weight is the largest there (the first such, in layout
    order), -1 where no patch sees the pixel. Its changes are the seams of a merge."""
    geometry = merge_geometry(layout, device, weight=weight)
    dominant = torch.full(layout.image_size, -1, dtype=torch.int64, device=geometry.coverage.device)
    for i, fp in enumerate(geometry.footprints):
        if fp is None:
            continue
        view = dominant[fp.box]
        view[(fp.weight == 1) & (view < 0)] = i
    return dominant
