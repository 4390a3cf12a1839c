"""Per-layout merge geometry on a device: for every source pixel a patch reaches, what it reads back.

A layout fixes, for every source pixel a patch reaches, the patch pixel it reads back, its Gaussian weight and
the factor from patch z-depth to the output depth. None of it depends on the predicted depths, so it is built
once per (layout, device, dtype, weight, depth kind), in float64, stored in the working dtype and kept in
``GEOMETRY_CACHE`` (``patchwrap.sampling.geometry_cache``).

Convention: source and patch pixels with integer centres. Homography layouts: q = H p for source pixel p,
u = (q_x, q_y) / q_z, r_z = q_z (z = z' / r_z); ray layouts: q = R rhat with rhat the unit ray of p
(``patchwrap.sampling.rays``). Patch coordinates and weights are computed in float64 and stored in the working
dtype (float32 unless the data are float64).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Optional, Union

import numpy as np
import torch

from ..options import DepthKind
from ..planning.geometry import footprint
from ..planning.patch import PatchLayout
from ..sampling.geometry_cache import cached_geometry, tensor_bytes
from ..sampling.rays import patch_boxes, source_rays
from .depth_kinds import depth_kind_factor

__all__ = ["MergeGeometry", "PatchFootprint", "merge_geometry", "footprint_box", "dominant_patch",
           "LOG_WEIGHT_FLOOR"]

#: Weights below exp(LOG_WEIGHT_FLOOR) of the strongest patch at a pixel are raised to it: far below float32's
#: resolution of the sum when that patch predicts the pixel, and still a proper (uniform) weight when it does not.
LOG_WEIGHT_FLOOR = -60.0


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
        patches = sum(tensor_bytes(f.weight, f.index, f.factor) for f in self.footprints if f is not None)
        return tensor_bytes(self.coverage, self.seen) + patches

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
    return cached_geometry(layout, ("merge", str(device), dtype, weight, kind),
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
