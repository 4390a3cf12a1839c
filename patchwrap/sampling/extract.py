"""Patch extraction: colour by warp (bilinear ``grid_sample``) or crop (slices), ground-truth depth by splat or nearest.

Convention: pixel centres at integer coordinates; ``grid_sample`` with ``align_corners=False`` reads
x_n = (2x + 1) / W - 1. A patch pixel p' reads the image at H^-1 p'; it is valid when that point
lies inside [-0.5, W - 0.5] x [-0.5, H - 0.5] and in front of the image camera.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import NamedTuple, Optional, Union

import numpy as np
import torch
import torch.nn.functional as F

from ..options import DEPTH_KINDS
from ..planning.geometry import pixel_grid, pixel_rays
from ..planning.patch import PatchLayout
from .geometry import SamplingGeometry, _crop_overlap, _homography_points, sampling_geometry
from .rays import patch_source_points, source_rays

__all__ = [
    "extract_patches",
    "extract_patch_batch",
    "PatchBatch",
    "extract_depth",
    "patch_valid_mask",
    "DepthPatches",
    "SPARSE_DENSITY",
]

#: ``sparse="auto"`` treats a depth map with fewer valid pixels than this fraction as sparse (LiDAR).
SPARSE_DENSITY = 0.5


def patch_valid_mask(layout: PatchLayout, device=None) -> torch.Tensor:
    """Which patch pixels see the image, (N, h, w) bool (False where the patch leaves the image)."""
    return sampling_geometry(layout, device).valid.clone()


def _check_layouts(images: torch.Tensor, layouts: Sequence[PatchLayout]) -> None:
    if not isinstance(images, torch.Tensor) or images.ndim != 4:
        raise ValueError("images must be a (3, H, W) tensor with one layout, or (B, 3, H, W) with a list of B layouts")
    if len(layouts) != images.shape[0]:
        raise ValueError(f"got {images.shape[0]} images but {len(layouts)} layouts")
    sizes = {lay.patch_size for lay in layouts}
    if len(sizes) != 1:
        raise ValueError(f"all layouts of one call must share a patch size, got {sorted(sizes)}")
    for i, lay in enumerate(layouts):
        if not isinstance(lay, PatchLayout):
            raise TypeError(f"layout[{i}] must be a PatchLayout, got {type(lay).__name__}")
        if tuple(images.shape[-2:]) != tuple(lay.image_size):
            raise ValueError(f"image {i} is {tuple(images.shape[-2:])} but its layout was planned for {lay.image_size}")


def _wraps(layouts: Sequence[PatchLayout]) -> bool:
    wraps = {lay.is_ray and lay.source_camera.wraps for lay in layouts}
    if len(wraps) > 1:
        raise ValueError("one call cannot mix full panoramas with other cameras: extract them in separate calls")
    return wraps.pop()


class PatchBatch(NamedTuple):
    """Patches of several images: ``patches`` (sum N, C, h, w), ``image_index`` (sum N,) and
    ``valid`` (sum N, h, w), False where a patch pixel lies outside its image."""

    patches: torch.Tensor
    image_index: torch.Tensor
    valid: torch.Tensor


def extract_patches(
    images: torch.Tensor, layout: Union[PatchLayout, Sequence[PatchLayout]], *, fill: Union[float, Sequence[float]] = 0.0,
) -> Union[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """Extract the patches of a layout: (3, H, W) -> (N, 3, h, w).

    For a batch (B, 3, H, W) with a list of B layouts (K and N may differ per image) returns the flat
    (sum N, 3, h, w) tensor and the (sum N,) index of each patch's image. Warp patches are sampled
    bilinearly in one ``grid_sample`` call for the whole batch; crop patches are plain slices
    (bit-exact). Patch pixels outside the image are set to ``fill`` (a value or RGB). Warps sample in
    float32 (float64 for float64 images) whatever the input dtype, and return the input's dtype:
    float16 and bfloat16 patches are the float32 warp rounded once. uint8 images give uint8 patches
    (warps rounded).
    """
    single = isinstance(layout, PatchLayout)
    if single:
        if not isinstance(images, torch.Tensor) or images.ndim != 3:
            raise ValueError("images must be a (3, H, W) tensor when one PatchLayout is given")
        batch = extract_patch_batch(images.unsqueeze(0), [layout], fill=fill)
        return batch.patches
    batch = extract_patch_batch(images, list(layout), fill=fill)
    return batch.patches, batch.image_index


def extract_patch_batch(
    images: torch.Tensor, layouts: Sequence[PatchLayout], *, fill: Union[float, Sequence[float]] = 0.0,
    cache: bool = True,
) -> PatchBatch:
    """``extract_patches`` for (B, 3, H, W) and B layouts, with the validity of every patch pixel. The sampling
    geometry comes from ``GEOMETRY_CACHE`` (``cache=False``: built for this call only)."""
    _check_layouts(images, layouts)
    B, C, H_img, W_img = images.shape
    counts = [len(lay) for lay in layouts]
    device = images.device
    index = torch.repeat_interleave(torch.arange(B, device=device), torch.tensor(counts, device=device))
    # sample in float32 at least: a half-precision grid cannot address a wide image (float16's spacing
    # is 1 px beyond x = 1024, bfloat16's 8 px), and grid_sample's float16/bfloat16 CPU kernel returns
    # NaN and values up to 3e38 even on an in-range grid; patches go back to the input dtype at the end
    work = torch.float64 if images.dtype == torch.float64 else torch.float32
    crop = all(lay.patches[0].is_crop for lay in layouts)
    out_dtype = images.dtype if images.is_floating_point() else work
    fill_t = fill_values(fill, C, images.dtype if crop else work, device)
    geometries = [sampling_geometry(lay, device, work, cache=cache) for lay in layouts]
    source = images if crop else source_for_sampling(images, work, _wraps(layouts))
    patches = torch.cat([sample_patches(source[b], g, 0, len(g), fill_t) for b, g in enumerate(geometries)])
    valid = torch.cat([g.valid for g in geometries])
    if crop:
        return PatchBatch(patches, index, valid)
    patches = patches.to(out_dtype)
    if images.dtype == torch.uint8:
        patches = patches.round().clamp(0, 255).to(torch.uint8)
    return PatchBatch(patches, index, valid)


def fill_values(fill: Union[float, Sequence[float]], channels: int, dtype: torch.dtype, device) -> Optional[torch.Tensor]:
    """``fill`` as a (C,) tensor, or None when it is 0 everywhere (warps then need no fill pass); kept per value,
    dtype and device, so a prediction copies nothing to the device for it."""
    values = tuple(float(v) for v in np.atleast_1d(np.asarray(fill, dtype=np.float64)))
    if len(values) not in (1, channels):
        raise ValueError(f"fill must be a value or one per channel ({channels}), got {fill!r}")
    if not any(values):
        return None
    return _fill_tensor(values * (channels if len(values) == 1 else 1), dtype, str(torch.device(device or "cpu")))


@functools.lru_cache(maxsize=64)
def _fill_tensor(values: tuple[float, ...], dtype: torch.dtype, device: str) -> torch.Tensor:
    return torch.tensor(values, dtype=dtype, device=device)


def source_for_sampling(images: torch.Tensor, dtype: torch.dtype, wrap: bool) -> torch.Tensor:
    """(B, C, H, W) images in the sampling dtype; a full panorama (``wrap``) gets one wrapped column on each side,
    so bilinear reads continue across its longitude seam."""
    source = images.to(dtype)
    if wrap:
        source = torch.cat([source[..., -1:], source, source[..., :1]], dim=-1)
    return source


def sample_patches(source: torch.Tensor, geometry: SamplingGeometry, start: int, stop: int,
                   fill: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Patches ``start:stop`` of one image, (n, C, h, w): one bilinear ``grid_sample`` over the cached grid of a
    warp (``source`` from ``source_for_sampling``), slices of a crop; pixels outside the image are ``fill`` (C,)
    (None: 0)."""
    C = source.shape[0]
    h, w = geometry.patch_size
    n = stop - start
    if geometry.crops is not None:
        out = torch.empty((n, C, h, w), dtype=source.dtype, device=source.device)
        for k, ((ys, xs), (pys, pxs)) in enumerate(geometry.crops[start:stop]):
            if pys.stop - pys.start < h or pxs.stop - pxs.start < w:
                if fill is None:
                    out[k].zero_()
                else:
                    out[k].copy_(fill.view(C, 1, 1).expand(C, h, w))
            out[k, :, pys, pxs] = source[:, ys, xs]
        return out
    # one image read by n grids: an expanded (stride-0) batch gives contiguous (n, C, h, w) patches directly
    patches = F.grid_sample(source.unsqueeze(0).expand(n, -1, -1, -1), geometry.grid[start:stop], mode="bilinear",
                            padding_mode="zeros", align_corners=False)
    if fill is not None:
        outside = (~geometry.valid[start:stop]).unsqueeze(1).to(patches.dtype)
        patches.addcmul_(outside, fill.view(1, C, 1, 1))
    return patches


class DepthPatches(NamedTuple):
    """Ground-truth depth seen by each patch camera.

    ``depth`` (N, h, w) z-depth of the patch camera, 0 = invalid; ``in_patch`` (N,) source points
    whose projection lies in the patch; ``kept`` (N,) patch pixels that received one; ``collided``
    (N,) points lost because a nearer one took the same patch pixel (0 for dense maps).
    """

    depth: torch.Tensor
    in_patch: torch.Tensor
    kept: torch.Tensor
    collided: torch.Tensor


def _as_depth_tensor(depth, layout: PatchLayout) -> torch.Tensor:
    if isinstance(depth, np.ndarray):
        depth = torch.from_numpy(np.ascontiguousarray(depth))
    if not isinstance(depth, torch.Tensor):
        raise TypeError(f"depth must be an (H, W) numpy array or tensor, got {type(depth).__name__}")
    if depth.ndim == 3 and depth.shape[0] == 1:
        depth = depth[0]
    if depth.ndim != 2 or tuple(depth.shape) != tuple(layout.image_size):
        raise ValueError(f"depth must be (H, W) = {layout.image_size} like the layout's image, got {tuple(depth.shape)}")
    if not depth.is_floating_point():
        raise TypeError(f"depth must hold metres as floats, got dtype {depth.dtype}")
    return torch.where(torch.isfinite(depth) & (depth > 0), depth, torch.zeros_like(depth))


def extract_depth(depth, layout: PatchLayout, *, sparse: Union[bool, str] = "auto",
                  depth_kind: Optional[str] = None) -> DepthPatches:
    """Ground-truth depth into each patch camera as the patch's z-depth, 0 = invalid.

    ``depth`` (H, W) metres of kind ``depth_kind``: "z" or "distance" along the ray (default: the source
    camera's ``default_depth_kind``; "z" for a pinhole K). Homography layouts use z' = z r_z (docs/conventions.md,
    "Depth between frames"; z the depth of ``layout.K``); ray layouts z' = rho q_z with rho the distance and q = R rhat the
    source pixel's unit ray in the patch frame. Sparse maps (LiDAR, KITTI annotated depth; ``sparse="auto"``:
    fewer than ``SPARSE_DENSITY`` of the pixels valid) are splatted: each valid point goes to the patch pixel
    nearest its exact projection, the nearest depth wins, collisions are counted. Dense maps are
    inverse-sampled with nearest. Crop patches are slices either way.
    """
    z_img = _as_depth_tensor(depth, layout)
    if sparse == "auto":
        sparse = float((z_img > 0).float().mean()) < SPARSE_DENSITY
    elif not isinstance(sparse, bool):
        raise ValueError(f"sparse must be True, False or 'auto', got {sparse!r}")
    camera = layout.camera
    kind = depth_kind if depth_kind is not None else camera.default_depth_kind
    if kind not in DEPTH_KINDS:
        raise ValueError(f"depth_kind must be 'z' or 'distance', got {kind!r}")
    if layout.is_ray:
        rho = _distance(z_img, layout, kind)
        return _splat_rays(rho, layout) if sparse else _sample_rays(rho, layout)
    if kind == "distance" or not camera.is_pinhole:
        # the patches see the source as the pinhole K: its z-depth is the distance over |K^-1 p|
        z_img = _pinhole_z(_distance(z_img, layout, kind), layout.K)
    return _splat_depth(z_img, layout) if sparse else _sample_depth(z_img, layout)


def _distance(depth: torch.Tensor, layout: PatchLayout, kind: str) -> torch.Tensor:
    """Distance along each source pixel's unit ray, (H, W) float64 (0 where invalid)."""
    if kind == "distance":
        return depth.double()
    rays, valid = source_rays(layout, depth.device)
    rz = rays[..., 2]
    ok = valid & (rz > 0) & (depth > 0)
    return torch.where(ok, depth.double() / torch.where(ok, rz, torch.ones_like(rz)), torch.zeros_like(rz))


def _pinhole_z(distance: torch.Tensor, K: np.ndarray) -> torch.Tensor:
    """z-depth of the pinhole K for distances (H, W) along its rays K^-1 p."""
    g = pixel_grid(tuple(distance.shape), dtype=torch.float64, device=distance.device)
    n = pixel_rays(K, g).norm(dim=-1)
    return (distance / n).float()


def _splat_rays(rho: torch.Tensor, layout: PatchLayout) -> DepthPatches:
    h, w = layout.patch_size
    rays, valid = source_rays(layout, rho.device)
    keep = valid & (rho > 0)
    r = rays[keep]
    d = rho[keep]
    out = torch.zeros((len(layout), h, w), dtype=torch.float32, device=rho.device)
    counts = []
    for i, p in enumerate(layout.patches):
        q = r @ torch.as_tensor(p.R, dtype=torch.float64, device=rho.device).T
        qz = q[:, 2]
        safe = torch.where(qz > 0, qz, torch.ones_like(qz))
        u = p.K[0, 0] * q[:, 0] / safe + p.K[0, 2]
        v = p.K[1, 1] * q[:, 1] / safe + p.K[1, 2]
        counts.append(_splat_nearest(out[i], u, v, qz > 0, d * qz))
    return _splat_result(out, counts)


def _splat_nearest(out: torch.Tensor, u: torch.Tensor, v: torch.Tensor, front: torch.Tensor,
                   z: torch.Tensor) -> tuple[int, int]:
    """Write the depths ``z`` of points at continuous patch coordinates (u, v) into ``out`` (h, w) at their nearest
    patch pixel, the nearest depth winning; returns (points in the patch, pixels filled)."""
    h, w = out.shape
    u = torch.floor(u + 0.5)
    v = torch.floor(v + 0.5)
    hit = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    buf = torch.full((h * w,), float("inf"), dtype=torch.float64, device=out.device)
    buf.scatter_reduce_(0, (v[hit] * w + u[hit]).long(), z[hit].double(), reduce="amin")
    filled = torch.isfinite(buf)
    out.copy_(torch.where(filled, buf, torch.zeros_like(buf)).reshape(h, w).to(out.dtype))
    return int(hit.sum()), int(filled.sum())


def _splat_result(out: torch.Tensor, counts: list[tuple[int, int]]) -> DepthPatches:
    in_patch = torch.tensor([c[0] for c in counts], dtype=torch.long)
    kept = torch.tensor([c[1] for c in counts], dtype=torch.long)
    return DepthPatches(out, in_patch, kept, in_patch - kept)


def _sample_rays(rho: torch.Tensor, layout: PatchLayout) -> DepthPatches:
    cam = layout.source_camera
    rays, valid = source_rays(layout, rho.device)
    xy, ok = patch_source_points(layout, rho.device)
    xi = torch.floor(xy[..., 0] + 0.5)
    if cam.wraps:
        xi = torch.remainder(xi, cam.width)
    xi = xi.clamp(0, cam.width - 1).long()
    yi = torch.floor(xy[..., 1] + 0.5).clamp(0, cam.height - 1).long()
    R = torch.as_tensor(np.stack([p.R[2] for p in layout.patches]), dtype=torch.float64, device=rho.device)
    qz = (rays[yi, xi] * R[:, None, None, :]).sum(-1)
    z = rho[yi, xi] * qz
    out = torch.where(ok & valid[yi, xi] & (z > 0), z, torch.zeros_like(z)).float()
    n_valid = (out > 0).flatten(1).sum(1).cpu()
    return DepthPatches(out, n_valid, n_valid, torch.zeros_like(n_valid))


def _splat_depth(z_img: torch.Tensor, layout: PatchLayout) -> DepthPatches:
    h, w = layout.patch_size
    ys, xs = torch.nonzero(z_img > 0, as_tuple=True)
    z = z_img[ys, xs].double()
    pts = torch.stack((xs.double(), ys.double(), torch.ones_like(z)), 1)
    out = torch.zeros((len(layout), h, w), dtype=z_img.dtype, device=z_img.device)
    counts = []
    for i, p in enumerate(layout.patches):
        q = pts @ torch.as_tensor(p.H, dtype=torch.float64, device=z_img.device).T
        r_z = q[:, 2]
        counts.append(_splat_nearest(out[i], q[:, 0] / r_z, q[:, 1] / r_z, r_z > 0, z * r_z))
    return _splat_result(out, counts)


def _sample_depth(z_img: torch.Tensor, layout: PatchLayout) -> DepthPatches:
    H_img, W_img = layout.image_size
    h, w = layout.patch_size
    N = len(layout)
    if layout.patches[0].is_crop:
        out = torch.zeros((N, h, w), dtype=z_img.dtype, device=z_img.device)
        for i, p in enumerate(layout.patches):
            (ys, xs), (pys, pxs) = _crop_overlap(p, layout.image_size)
            out[i, pys, pxs] = z_img[ys, xs]
    else:
        xy, s = _homography_points(layout, z_img.device)
        xi = torch.floor(xy[..., 0] + 0.5)
        yi = torch.floor(xy[..., 1] + 0.5)
        ok = (s > 0) & (xi >= 0) & (xi < W_img) & (yi >= 0) & (yi < H_img)
        xi = torch.where(ok, xi, torch.zeros_like(xi)).long()
        yi = torch.where(ok, yi, torch.zeros_like(yi)).long()
        H = torch.as_tensor(np.stack([p.H for p in layout.patches]), dtype=torch.float64, device=z_img.device)
        r_z = H[:, 2, 0, None, None] * xi + H[:, 2, 1, None, None] * yi + H[:, 2, 2, None, None]
        z = z_img[yi, xi].double() * r_z
        out = torch.where(ok & (z > 0), z, torch.zeros_like(z)).to(z_img.dtype)
    n_valid = (out > 0).flatten(1).sum(1).cpu()
    return DepthPatches(out, n_valid, n_valid, torch.zeros_like(n_valid))
