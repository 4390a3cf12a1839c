"""Per-layout sampling geometry on a device: which source point every patch pixel reads, built once per layout.

A layout fixes, for every patch pixel, the source point it samples and whether it sees the source. None of it
depends on the image, so it is built once per (layout, device, dtype), in float64, stored in the working dtype
and kept in ``GEOMETRY_CACHE``, a bounded ``ToleranceCache`` under the layout's content, with the merge's
geometry (``patchwrap.merging.geometry``): a second ``predict`` with the same camera does one ``grid_sample``
per batch and one accumulation pass, nothing else (MONAI's cached importance map, extended to geometry).

Convention: source and patch pixels with integer centres; ``grid_sample`` with ``align_corners=False`` reads
x_n = (2x + 1) / W - 1. Homography layouts read the image at H^-1 p' for patch pixel p'; ray layouts through
the source camera (``patchwrap.sampling.rays``).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any, Optional

import numpy as np
import torch

from ..cache import ToleranceCache
from ..cameras import camera_cache_key
from ..planning.geometry import pixel_grid
from ..planning.patch import PatchCamera, PatchLayout
from .rays import patch_source_points

__all__ = ["SamplingGeometry", "sampling_geometry", "sample_points", "layout_cache_key", "cached_geometry",
           "GEOMETRY_CACHE"]

#: Geometry of recently used layouts (sampling and merge), at most 16 entries and 2 GiB (the newest entry always
#: stays).
GEOMETRY_CACHE: ToleranceCache[Any] = ToleranceCache(16, max_bytes=2 << 30)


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


def cached_geometry(layout: PatchLayout, what: Hashable, build: Callable[[], Any], cache: bool) -> Any:
    if not cache:
        return build()
    exact, arrays = layout_cache_key(layout)
    return GEOMETRY_CACHE.get((what, exact), arrays, build)


def tensor_bytes(*tensors: Optional[torch.Tensor]) -> int:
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
        return tensor_bytes(self.valid, self.valid_count, self.K_patches, self.grid)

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
    ray layouts (``patchwrap.sampling.rays.patch_source_points``)."""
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
    return cached_geometry(layout, ("sampling", str(device), dtype), lambda: _build_sampling(layout, device, dtype), cache)


