"""Re-project patch depths into the image camera and merge them (seed paper eq. 14-15, DESIGN.md "Merge").

Convention: for image pixel p, q = H p gives the continuous patch coordinate u = (q_x, q_y) / q_z and
r_z = q_z; the patch's z-depth z' read at the nearest patch pixel of u gives z = z' / r_z. For a ray
layout (a non-pinhole source) q = R rhat with rhat the unit ray of p, u = pi(K' q), and z' / q_z is the
distance along rhat (DESIGN.md "Any camera"). Weights are merged in the log domain (running max per
pixel), so the narrow Gaussian never underflows to 0/0.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Optional, Union

import numpy as np
import torch

from .geometry import footprint
from .layout import PatchLayout
from .ray_maps import patch_boxes, source_rays

__all__ = ["merge_patches", "MergedDepth", "Weight", "footprint_box"]

Weight = Union[Literal["gaussian", "uniform"], Callable[[torch.Tensor, torch.Tensor, int, int], torch.Tensor]]


@dataclass
class MergedDepth:
    """The merged map of one image: ``depth`` (H, W) float32 metres (0 where not valid), ``valid``
    (H, W) bool, ``coverage`` (H, W) int patches that predicted each pixel, ``spread`` (H, W) weighted
    standard deviation of the overlapping estimates (0 where coverage is 1)."""

    depth: torch.Tensor
    valid: torch.Tensor
    coverage: torch.Tensor
    spread: torch.Tensor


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


def _patch_coordinates(layout: PatchLayout, device):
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


def _log_weight(weight: Weight, u: torch.Tensor, v: torch.Tensor, h: int, w: int) -> torch.Tensor:
    if weight == "gaussian":
        return -((u - (w - 1) / 2) ** 2 + (v - (h - 1) / 2) ** 2) / (w + h)
    if weight == "uniform":
        return torch.zeros_like(u)
    return torch.as_tensor(weight(u, v, h, w), dtype=u.dtype, device=u.device).expand_as(u)


def merge_patches(
    patch_depths: torch.Tensor,
    layout: PatchLayout,
    *,
    weight: Weight = "gaussian",
    confidence: Optional[torch.Tensor] = None,
) -> MergedDepth:
    """Merge (N, h, w) patch z-depths into the image camera of ``layout``.

    The result is the z-depth of the camera ``layout.K`` for homography layouts (pinhole sources, crops,
    ``full``) and the distance along each source pixel's ray for ray layouts (``layout.depth_kind``); source
    pixels the camera does not see (``camera.valid_mask()``) stay invalid.

    Patch pixels with depth <= 0 or non-finite are not merged. ``weight``: ``"gaussian"`` (eq. 14,
    centred on K_patch's principal point), ``"uniform"`` or a callable ``(u, v, h, w) -> log-weight``
    on continuous patch coordinates. ``confidence`` (N, h, w) >= 0 multiplies the weights. Memory is
    O(H W) whatever N (one patch at a time); each patch only touches its footprint's box.
    Accumulates in float32 at least, whatever the input dtype.
    """
    if not isinstance(patch_depths, torch.Tensor):
        raise TypeError(f"patch_depths must be an (N, h, w) tensor, got {type(patch_depths).__name__}")
    h, w = layout.patch_size
    N = len(layout)
    if patch_depths.ndim == 4 and patch_depths.shape[1] == 1:
        patch_depths = patch_depths[:, 0]
    if tuple(patch_depths.shape) != (N, h, w):
        raise ValueError(f"patch_depths must be (N, h, w) = {(N, h, w)} for this layout, got {tuple(patch_depths.shape)}")
    if confidence is not None:
        if confidence.ndim == 4 and confidence.shape[1] == 1:
            confidence = confidence[:, 0]
        if tuple(confidence.shape) != (N, h, w):
            raise ValueError(f"confidence must be (N, h, w) = {(N, h, w)}, got {tuple(confidence.shape)}")
    if not (weight in ("gaussian", "uniform") or callable(weight)):
        raise ValueError(f"weight must be 'gaussian', 'uniform' or a callable (u, v, h, w) -> log-weight, got {weight!r}")
    acc = torch.promote_types(patch_depths.dtype, torch.float32) if patch_depths.is_floating_point() else torch.float32
    device = patch_depths.device
    H_img, W_img = layout.image_size
    m = torch.full((H_img, W_img), -math.inf, dtype=acc, device=device)
    s0 = torch.zeros((H_img, W_img), dtype=acc, device=device)
    s1 = torch.zeros_like(s0)
    s2 = torch.zeros_like(s0)
    z_ref = torch.zeros_like(s0)
    count = torch.zeros((H_img, W_img), dtype=torch.int32, device=device)
    depths = patch_depths.to(acc)
    depths = torch.where(torch.isfinite(depths) & (depths > 0), depths, 0.0).reshape(N, -1)
    if confidence is not None:
        conf = confidence.to(device=device, dtype=acc)
        conf = torch.where(torch.isfinite(conf) & (conf > 0), conf, 0.0).reshape(N, -1)
    cu, cv, inv_norm = (w - 1) / 2, (h - 1) / 2, 1.0 / (w + h)
    for i, (box, u, v, inv, ok) in enumerate(_patch_coordinates(layout, device)):
        if box is None:
            continue
        ok = ok & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
        flat = (torch.floor(v + 0.5).clamp_(0, h - 1) * w + torch.floor(u + 0.5).clamp_(0, w - 1)).long()
        zp = depths[i][flat]
        ok &= zp > 0
        if weight == "gaussian":
            lw = (((u - cu) ** 2 + (v - cv) ** 2) * -inv_norm).to(acc)
        else:
            lw = _log_weight(weight, u, v, h, w).to(acc)
        inv = inv.to(acc)
        if confidence is not None:
            c = conf[i][flat]
            ok &= c > 0
            lw = lw + torch.log(c.clamp_min(torch.finfo(acc).tiny))
        ok &= torch.isfinite(lw)
        lw = lw.masked_fill(~ok, -math.inf)
        m_box, c_box, ref_box = m[box], count[box], z_ref[box]
        m_new = torch.maximum(m_box, lw)
        m_safe = torch.where(torch.isfinite(m_new), m_new, 0.0)
        scale = torch.exp(m_box - m_safe)
        e = torch.exp(lw - m_safe)
        z = torch.where(ok, zp * inv, ref_box)
        ref = torch.where(ok & (c_box == 0), z, ref_box)
        d = z - ref
        ed = e * d
        s0[box].mul_(scale).add_(e)
        s1[box].mul_(scale).add_(ed)
        s2[box].mul_(scale).add_(ed * d)
        m_box.copy_(m_new)
        ref_box.copy_(ref)
        c_box.add_(ok.to(torch.int32))
    valid = count > 0
    safe = torch.where(valid, s0, torch.ones_like(s0))
    mean_d = s1 / safe
    depth = torch.where(valid, z_ref + mean_d, torch.zeros_like(s0))
    var = (s2 / safe - mean_d * mean_d).clamp_min(0)
    spread = torch.where(count > 1, var.sqrt(), torch.zeros_like(var))
    return MergedDepth(depth.float(), valid, count, spread.float())
