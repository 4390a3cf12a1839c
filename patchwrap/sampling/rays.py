"""Ray geometry of non-pinhole sources: what extraction and merging read, computed once per camera or layout.

A ray layout (``PatchLayout.is_ray``) maps patch pixels to the source through rays: patch pixel p' -> ray
K'^-1 p' -> source ray R^T K'^-1 p' -> source pixel ``camera.project``; and back: source pixel ->
unit ray rhat (``camera.unproject``, an iterative solve for distorted models) -> patch frame q = R rhat
-> patch coordinate u = pi(K' q) where q_z > 0. None of it depends on the image: the source rays and their
validity are computed once per source camera (and device) and kept in ``GEOMETRY_CACHE`` under the camera's
content, shared by every layout of that camera; the sampling points and each patch's box of source pixels once
per layout, under the layout's content.

Convention: source and patch pixels with integer centres; rays in the source frame (x right, y down, z
forward); R = R_patch_from_source; float64 for geometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..planning.geometry import patch_pixel_rays
from .geometry_cache import cached_geometry, cached_source_geometry, device_name, tensor_bytes

if TYPE_CHECKING:
    from ..planning.patch import PatchLayout

__all__ = ["source_rays", "source_valid", "patch_source_points", "patch_boxes", "SourceRays", "PatchPoints"]


@dataclass(frozen=True, eq=False)
class SourceRays:
    """Unit rays (H, W, 3) float64 of every source pixel and whether each sees the scene (H, W) bool, on one device."""

    rays: torch.Tensor
    valid: torch.Tensor

    @property
    def nbytes(self) -> int:
        return tensor_bytes(self.rays, self.valid)


@dataclass(frozen=True, eq=False)
class PatchPoints:
    """Source pixels read by every patch pixel (N, h, w, 2) float64 and whether each sees the scene (N, h, w)."""

    xy: torch.Tensor
    ok: torch.Tensor

    @property
    def nbytes(self) -> int:
        return tensor_bytes(self.xy, self.ok)


def source_valid(layout: PatchLayout) -> np.ndarray:
    """(H, W) bool: the source pixels that see the scene (``camera.valid_mask()``), cached per source camera."""
    return cached_source_geometry(layout, ("valid",), lambda: layout.source_camera.valid_mask())


def source_rays(layout: PatchLayout, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit rays (H, W, 3) float64 of every source pixel and their validity (H, W) (``source_valid``), cached
    per source camera and device (another device's copy made from the CPU one)."""
    name = device_name(device)
    got = cached_source_geometry(layout, ("rays", name), lambda: _source_rays(layout, device, name))
    return got.rays, got.valid


def _source_rays(layout: PatchLayout, device, name: str) -> SourceRays:
    if name != "cpu":
        rays, valid = source_rays(layout, "cpu")
        return SourceRays(rays.to(device), valid.to(device))
    rays, ok = layout.source_camera.pixel_rays(dtype=torch.float64)
    return SourceRays(rays, ok & torch.as_tensor(source_valid(layout)))


def patch_source_points(layout: PatchLayout, device=None, dtype: torch.dtype = torch.float64
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Source pixels read by every patch pixel, (N, h, w, 2), and whether each sees the scene (N, h, w): in the
    camera's domain, in the image, and all 2 x 2 source pixels its bilinear read touches valid (mask, image
    circle; clamped at the image border as ``grid_sample``'s border padding); cached per layout and device."""
    name = device_name(device)
    got = cached_geometry(layout, ("points", name), lambda: PatchPoints(*_patch_source_points(layout, device)))
    return got.xy.to(dtype), got.ok


def _patch_source_points(layout: PatchLayout, device) -> tuple[torch.Tensor, torch.Tensor]:
    cam = layout.source_camera
    h, w = layout.patch_size
    valid_src = torch.as_tensor(source_valid(layout), device=device)
    xys, oks = [], []
    for p in layout.patches:
        r = patch_pixel_rays(p.K, (h, w), device=device)
        src = r @ torch.as_tensor(p.R, dtype=torch.float64, device=device)
        xy, ok = cam.project(src)
        ok = ok & cam.in_image(xy)
        # bilinear colour reads the 2 x 2 source pixels around xy: all of them must see the scene, or the black
        # outside a fisheye's image circle (or a masked ego car) would bleed into the patch
        x0 = torch.floor(xy[..., 0])
        y0 = torch.floor(xy[..., 1])
        for dx in (0, 1):
            for dy in (0, 1):
                xi = x0 + dx
                if cam.wraps:
                    xi = torch.remainder(xi, cam.width)
                xi = xi.clamp(0, cam.width - 1).long()
                yi = (y0 + dy).clamp(0, cam.height - 1).long()
                ok = ok & valid_src[yi, xi]
        xys.append(xy)
        oks.append(ok)
    return torch.stack(xys), torch.stack(oks)


def patch_boxes(layout: PatchLayout) -> tuple[tuple[int, int, int, int], ...]:
    """Per patch, the half-open box (x0, x1, y0, y1) of source pixels it can reach: the bounds of a 33 x 33
    grid of its pixels projected into the source, widened by the grid's spacing; the full width where a
    panorama's patch crosses the longitude seam, the full height side where it sees a pole. Cached per layout."""
    return cached_geometry(layout, ("boxes",), lambda: _patch_boxes(layout))


def _patch_boxes(layout: PatchLayout) -> tuple[tuple[int, int, int, int], ...]:
    cam = layout.source_camera
    H, W = cam.image_size
    boxes = []
    n = 33
    for p in layout.patches:
        h, w = p.size
        gy, gx = np.meshgrid(np.linspace(-0.5, h - 0.5, n), np.linspace(-0.5, w - 0.5, n), indexing="ij")
        pts = np.stack([gx, gy, np.ones_like(gx)], -1) @ np.linalg.inv(p.K).T
        xy, ok = cam.project(pts @ p.R)
        ok &= np.all(np.isfinite(xy), axis=-1)
        if not ok.any():
            boxes.append((0, 0, 0, 0))
            continue
        x, y = xy[..., 0], xy[..., 1]
        step = 0.0
        for axis in (0, 1):
            d = np.linalg.norm(np.diff(xy, axis=axis), axis=-1)
            pair = ok[1:, :] & ok[:-1, :] if axis == 0 else ok[:, 1:] & ok[:, :-1]
            if pair.any():
                step = max(step, float(d[pair].max()))
        margin = step + 2.0
        if cam.wraps and step > W / 4:
            margin = 2.0
        x0, x1 = float(x[ok].min()) - margin, float(x[ok].max()) + margin
        y0, y1 = float(y[ok].min()) - margin, float(y[ok].max()) + margin
        if cam.wraps:
            if step > W / 4 or x1 - x0 > W / 2:
                x0, x1 = -1.0, W + 1.0
            for pole_y, pole in ((0.0, (0.0, -1.0, 0.0)), (H - 1.0, (0.0, 1.0, 0.0))):
                q = p.R @ np.array(pole)
                if q[2] > 0:
                    u, v = p.K[0, 0] * q[0] / q[2] + p.K[0, 2], p.K[1, 1] * q[1] / q[2] + p.K[1, 2]
                    if -0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5:
                        x0, x1 = -1.0, W + 1.0
                        y0, y1 = (min(y0, -1.0), y1) if pole_y == 0.0 else (y0, max(y1, H + 1.0))
        boxes.append((int(np.clip(math.floor(x0), 0, W)), int(np.clip(math.ceil(x1) + 1, 0, W)),
                      int(np.clip(math.floor(y0), 0, H)), int(np.clip(math.ceil(y1) + 1, 0, H))))
    return tuple(boxes)
