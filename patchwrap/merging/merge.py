"""Re-project patch depths into the image camera and merge them (seed paper eq. 14-15, docs/conventions.md "Merge").

Convention: for image pixel p, q = H p gives the continuous patch coordinate u = (q_x, q_y) / q_z and
r_z = q_z; the patch's z-depth z' read at the nearest patch pixel of u gives z = z' / r_z. For a ray
layout (a non-pinhole source) q = R rhat with rhat the unit ray of p, u = pi(K' q), and z' / q_z is the
distance along rhat (docs/conventions.md "Depth kinds"). Weights are taken relative to the strongest patch at each pixel
(log-domain, computed once per layout in ``patchwrap.merging.geometry``), so the narrow Gaussian never underflows to 0/0.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Optional, Union

import torch

from ..options import ALIGN_MODES, DEPTH_KINDS, Align, DepthKind
from ..planning.patch import PatchLayout
from .align import PatchScales, align_patches
from .geometry import MergeGeometry, footprint_box, merge_geometry

__all__ = ["merge_patches", "MergedDepth", "Weight", "footprint_box", "DepthAccumulator", "clean_depth",
           "complete_patches"]

Weight = Union[Literal["gaussian", "uniform"], Callable[[torch.Tensor, torch.Tensor, int, int], torch.Tensor]]


@dataclass
class MergedDepth:
    """The merged map of one image: ``depth`` (H, W) float32 metres (0 where not valid), ``valid``
    (H, W) bool, ``coverage`` (H, W) int patches that predicted each pixel, ``spread`` (H, W) weighted
    standard deviation of the overlapping estimates (0 where coverage is 1); ``patch_scales``, with alignment, what
    ``align.align_patches`` found."""

    depth: torch.Tensor
    valid: torch.Tensor
    coverage: torch.Tensor
    spread: torch.Tensor
    patch_scales: Optional[PatchScales] = None


class DepthAccumulator:
    """Streaming merge of one image: ``add`` patch depths in any order and batches, then ``result``.

    Reads everything geometric from a ``MergeGeometry`` (cached per layout), so a patch costs under a dozen
    elementwise operations over its box and no per-pixel geometry. Weights are normalised by the strongest patch at
    each pixel (precomputed, so no running maximum is needed) and accumulated with West's weighted update of the
    mean and the sum of squared deviations: the spread needs no second pass and no reference depth. The coverage
    starts from the geometry's count and only patches with missing depth correct it. Memory is three or four
    (H, W) maps whatever the number of patches.
    """

    def __init__(self, geometry: MergeGeometry) -> None:
        self.geometry = geometry
        dtype, device = geometry.dtype, geometry.coverage.device
        largest = max((f.weight.numel() for f in geometry.footprints if f is not None), default=0)
        self._workspace = _Workspace.take(geometry.image_size, largest, dtype, device)
        # the weight sum starts at the smallest normal float: a pixel no patch reached divides 0 by it, not 0 by 0
        self._weight = self._workspace.maps[0].fill_(torch.finfo(dtype).tiny)
        self._m2 = self._workspace.maps[1].zero_()
        self._mean = torch.zeros(geometry.image_size, dtype=dtype, device=device)
        self._missing: Optional[torch.Tensor] = None
        self._scratch = self._workspace.scratch

    def add(self, i: int, depth: torch.Tensor, confidence: Optional[torch.Tensor] = None, *,
            complete: bool = False) -> None:
        """Merge patch ``i``'s (h, w) z-depth: finite and > 0 where predicted, 0 elsewhere (``clean_depth``), in the
        geometry's dtype; ``confidence`` (h, w) finite >= 0 multiplies its weights. ``complete``: the caller knows
        every pixel of ``depth`` is > 0 (nothing to mask)."""
        fp = self.geometry.footprints[i]
        if fp is None:
            return
        box = fp.box
        if fp.index is None:
            zp = depth[fp.patch_box]
            c = None if confidence is None else confidence[fp.patch_box]
        else:
            flat = fp.index.view(-1)
            zp = torch.index_select(depth.reshape(-1), 0, flat, out=self._scratch[3, : flat.numel()])
            zp = zp.view(fp.index.shape)
            c = None if confidence is None else confidence.reshape(-1).index_select(0, flat).view(fp.index.shape)
        wv = fp.weight
        if not complete or c is not None:
            wv = wv * torch.sign(zp)
            if c is not None:
                wv = wv * c
            if self._missing is None:
                self._missing = torch.zeros_like(self._weight)
            self._missing[box].add_(torch.sign(fp.weight).sub_(torch.sign(wv)))
        shape = fp.weight.shape
        delta, ratio, after = (buf[: fp.weight.numel()].view(shape) for buf in self._scratch[:3])
        z = zp if fp.factor is None else torch.mul(zp, fp.factor, out=after)
        total = self._weight[box]
        total.add_(wv)
        mean = self._mean[box]
        torch.sub(z, mean, out=delta)
        mean.addcmul_(torch.div(wv, total, out=ratio), delta)
        self._m2[box].addcmul_(wv, delta.mul_(torch.sub(z, mean, out=ratio)))

    def result(self) -> MergedDepth:
        """The merged map (``MergedDepth``); float32 depth and spread."""
        if self._missing is None:
            coverage, valid = self.geometry.coverage.clone(), self.geometry.seen.clone()
        else:
            coverage = self.geometry.coverage - self._missing.to(torch.int32)
            valid = coverage.bool()
        # M2 >= 0 up to rounding; sqrt(max(var, tiny)) - sqrt(tiny) is exactly 0 where var is, and avoids the slow
        # path some vectorised sqrt kernels take on zeros (most pixels: one patch)
        tiny = torch.finfo(self._weight.dtype).tiny
        root_tiny = torch.full((1,), tiny, dtype=self._weight.dtype, device=self._weight.device).sqrt_()
        spread = (self._m2 / self._weight).clamp_min_(tiny).sqrt_().sub_(root_tiny)
        self._workspace.give_back()
        return MergedDepth(self._mean.float(), valid, coverage, spread.float())


class _Workspace:
    """The merge's maps that never leave it (the weight sum and M2, (2, H, W)) and its per-patch scratch, kept for
    the next merge of that size on the CPU: fresh pages of a large allocation cost more than the merge's arithmetic
    (page faults; at 4320 x 7680 about 0.3 s a call). At most ``KEEP_BYTES`` are kept idle; other devices have their
    own caching allocators and always allocate."""

    KEEP_BYTES = 1 << 30
    _idle: list[_Workspace] = []
    _lock = threading.Lock()

    def __init__(self, maps: torch.Tensor, scratch: torch.Tensor) -> None:
        self.maps, self.scratch = maps, scratch

    @property
    def nbytes(self) -> int:
        return (self.maps.numel() + self.scratch.numel()) * self.maps.element_size()

    @classmethod
    def take(cls, size: tuple[int, int], scratch: int, dtype: torch.dtype, device: torch.device) -> _Workspace:
        if device.type == "cpu":
            with cls._lock:
                for k, ws in enumerate(cls._idle):
                    if (tuple(ws.maps.shape[1:]) == tuple(size) and ws.maps.dtype == dtype
                            and ws.scratch.shape[1] >= scratch):
                        return cls._idle.pop(k)
        return cls(torch.empty((2, *size), dtype=dtype, device=device),
                   torch.empty((4, scratch), dtype=dtype, device=device))

    def give_back(self) -> None:
        if self.maps.device.type != "cpu":
            return
        with self._lock:
            self._idle.append(self)
            while sum(ws.nbytes for ws in self._idle) > self.KEEP_BYTES:
                self._idle.pop(0)


def complete_patches(depths: torch.Tensor, positive: Optional[torch.Tensor] = None) -> list[bool]:
    """Per patch of (n, h, w) clean depths, whether every pixel is > 0 (``positive``: the per-patch count of such
    pixels, if known), where reading that is free (CPU tensors); on other devices all False (the merge then masks,
    and no host synchronisation is spent)."""
    if depths.device.type != "cpu":
        return [False] * depths.shape[0]
    if positive is None:
        positive = torch.sign(depths).flatten(1).sum(1)
    return (positive == depths[0].numel()).tolist()


def clean_depth(depth: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``depth`` in ``dtype`` with every value that is not finite and > 0 set to 0 (the merge's 'no estimate')."""
    return torch.nan_to_num(depth.to(dtype), nan=0.0, posinf=0.0, neginf=0.0).clamp_min_(0)


def merge_patches(
    patch_depths: torch.Tensor,
    layout: PatchLayout,
    *,
    weight: Weight = "gaussian",
    confidence: Optional[torch.Tensor] = None,
    depth_kind: Optional[DepthKind] = None,
    cache: bool = True,
    align: Align = "none",
    anchor: Optional[torch.Tensor] = None,
) -> MergedDepth:
    """Merge (N, h, w) patch z-depths into the image camera of ``layout``.

    The result is the z-depth of the camera ``layout.K`` for homography layouts (pinhole sources, crops,
    ``full``) and the distance along each source pixel's ray for ray layouts (``layout.depth_kind``), or depth of
    ``depth_kind`` ("z" or "distance"); source pixels the camera does not see (``camera.valid_mask()``) stay
    invalid.

    Patch pixels with depth <= 0 or non-finite are not merged. ``weight``: ``"gaussian"`` (eq. 14,
    centred on K_patch's principal point), ``"uniform"`` or a callable ``(u, v, h, w) -> log-weight``
    on continuous patch coordinates. ``confidence`` (N, h, w) >= 0 multiplies the weights. The geometry
    (``patchwrap.merging.geometry.merge_geometry``) is cached per layout unless ``cache=False``; the pass itself keeps three
    (H, W) maps whatever N. Accumulates in float32 at least, whatever the input dtype.

    ``align``: ``"none"``; ``"overlap"``, one scale per patch solved on the overlaps (``patchwrap.merging.align``), the
    patches' weighted mean keeping the metric scale; ``"anchor"``, the same with ``anchor`` (H, W), a full-image
    depth of the merge's kind (0 where unknown), fixing the global scale. The scales are in ``patch_scales``.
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
    if depth_kind is not None and depth_kind not in DEPTH_KINDS:
        raise ValueError(f"depth_kind must be 'z', 'distance' or None, got {depth_kind!r}")
    if align not in ALIGN_MODES:
        raise ValueError(f"align must be one of {', '.join(map(repr, ALIGN_MODES))}, got {align!r}")
    if align == "anchor":
        if not isinstance(anchor, torch.Tensor) or tuple(anchor.shape) != tuple(layout.image_size):
            raise ValueError(f"align='anchor' needs anchor=, an (H, W) = {tuple(layout.image_size)} tensor of full-image "
                             f"depth (0 where unknown), got {type(anchor).__name__ if anchor is None else tuple(anchor.shape)}")
    acc = torch.promote_types(patch_depths.dtype, torch.float32) if patch_depths.is_floating_point() else torch.float32
    geometry = merge_geometry(layout, patch_depths.device, acc, weight=weight, depth_kind=depth_kind, cache=cache)
    accumulator = DepthAccumulator(geometry)
    depths = clean_depth(patch_depths, acc)
    conf = None if confidence is None else clean_depth(confidence.to(patch_depths.device), acc)
    scales = None
    if align != "none":
        a = None if align == "none" or anchor is None else clean_depth(anchor.to(depths.device), acc)
        depths, scales = align_patches(geometry, depths, a if align == "anchor" else None)
    complete = complete_patches(depths)
    for i in range(N):
        accumulator.add(i, depths[i], None if conf is None else conf[i], complete=complete[i])
    merged = accumulator.result()
    merged.patch_scales = scales
    return merged
