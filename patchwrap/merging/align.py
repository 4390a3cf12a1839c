"""Per-patch scale alignment on the overlaps: one log-scale offset per patch, so that patches agree where they meet.

A real model's metric scale wobbles from patch to patch. Where two patches see the same source pixel, the log of
their estimates differs by their scale error (plus noise). One offset s_i per patch minimising the squared
log-differences over every shared pixel is a weighted least-squares problem on the overlap graph: its normal
equations are a graph Laplacian of N unknowns, solved in closed form. It keeps metric scale: the gauge is the
patches' own mean (weighted by their valid pixels, per connected component of the graph), or an anchor, a
full-image estimate that moves each component as a whole to its scale (the median over the component's pixels),
so the anchor sets the global scale and joins the components without pulling patches apart.

Robustness: the pairwise offsets start from the median of the log-ratios, then a few iterations reweight every
sample with Cauchy weights 1 / (1 + (e / c)^2) on its residual e, c = max(``ROBUST_LOG``, 2.5 x the pair's robust
spread), so an occluding edge inside an overlap (a fifth of its samples far off) does not drag the scales.

Convention: patch depths (N, h, w) z-depth of each patch camera, 0 where not predicted; estimates are compared in
the source frame, after the merge geometry's factor (``patchwrap.merging.geometry``), as natural logs; offsets are natural-log
scale factors (depth_i * exp(s_i)).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from .geometry import MergeGeometry

__all__ = ["PatchScales", "overlap_log_ratios", "anchor_log_ratios", "solve_patch_scales",
           "anchor_offsets", "align_patches"]


#: The smallest scale of the reweighting, in log units: samples much further than it from the fit weigh little.
ROBUST_LOG = 0.01
#: Reweighting iterations after the median initialisation.
ITERATIONS = 4
#: Overlaps (and anchor pairs) with fewer shared samples than this are ignored.
MIN_SAMPLES = 16


@dataclass
class PatchScales:
    """What the alignment found for one image: ``scales`` (N,) float64 factors each patch's depth was multiplied
    by (1 where a patch had nothing to align with); ``pairs`` (P, 2) the overlapping patch pairs (an index N is the
    anchor); ``residuals`` (P,) the median absolute log-difference left on each after alignment; ``before``
    (P,) the same before it."""

    scales: np.ndarray
    pairs: np.ndarray
    residuals: np.ndarray
    before: np.ndarray


def _estimates(geometry: MergeGeometry, depths: torch.Tensor, i: int, box: tuple[slice, slice]
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Patch i's log-depth over the sub-box ``box`` of source pixels (absolute slices) and where it is defined."""
    fp = geometry.footprints[i]
    rows = slice(box[0].start - fp.box[0].start, box[0].stop - fp.box[0].start, box[0].step)
    cols = slice(box[1].start - fp.box[1].start, box[1].stop - fp.box[1].start, box[1].step)
    weight = fp.weight[rows, cols]
    if fp.index is None:
        pr, pc = fp.patch_box
        zp = depths[i][pr, pc][rows, cols]
    else:
        zp = depths[i].reshape(-1)[fp.index[rows, cols].long()]
    z = zp if fp.factor is None else zp * fp.factor[rows, cols]
    ok = (weight > 0) & (z > 0)
    return torch.log(torch.where(ok, z, torch.ones_like(z))), ok


def _intersect(a: tuple[slice, slice], b: tuple[slice, slice], stride: int) -> Optional[tuple[slice, slice]]:
    r0, r1 = max(a[0].start, b[0].start), min(a[0].stop, b[0].stop)
    c0, c1 = max(a[1].start, b[1].start), min(a[1].stop, b[1].stop)
    if r1 <= r0 or c1 <= c0:
        return None
    return slice(r0, r1, stride), slice(c0, c1, stride)


def overlap_log_ratios(geometry: MergeGeometry, depths: torch.Tensor, *, stride: int = 2
                       ) -> tuple[list[tuple[int, int]], list[torch.Tensor]]:
    """Per overlapping pair (i, j), the log-ratios log z_j - log z_i at every ``stride``-th shared source pixel where
    both predict (float64); pairs with fewer than ``MIN_SAMPLES`` are left out."""
    n = len(geometry.footprints)
    pairs: list[tuple[int, int]] = []
    ratios: list[torch.Tensor] = []
    boxes = [None if fp is None else fp.box for fp in geometry.footprints]
    for i in range(n):
        if boxes[i] is None:
            continue
        for j in range(i + 1, n):
            if boxes[j] is None:
                continue
            shared = _intersect(boxes[i], boxes[j], stride)
            if shared is None:
                continue
            li, oki = _estimates(geometry, depths, i, shared)
            lj, okj = _estimates(geometry, depths, j, shared)
            both = oki & okj
            if int(both.sum()) >= MIN_SAMPLES:
                pairs.append((i, j))
                ratios.append((lj - li)[both].double())
    return pairs, ratios


def anchor_log_ratios(geometry: MergeGeometry, depths: torch.Tensor, anchor: torch.Tensor, *, stride: int = 2
                      ) -> tuple[list[int], list[torch.Tensor]]:
    """Per patch i that meets the ``anchor`` (H, W) depth (0 where unknown), log anchor - log z_i at every
    ``stride``-th pixel of its box where both are known (float64)."""
    patches: list[int] = []
    ratios: list[torch.Tensor] = []
    for i, fp in enumerate(geometry.footprints):
        if fp is None:
            continue
        box = (slice(fp.box[0].start, fp.box[0].stop, stride), slice(fp.box[1].start, fp.box[1].stop, stride))
        li, oki = _estimates(geometry, depths, i, box)
        a = anchor[box]
        ok = oki & (a > 0)
        if int(ok.sum()) >= MIN_SAMPLES:
            patches.append(i)
            ratios.append((torch.log(torch.where(ok, a, torch.ones_like(a))) - li)[ok].double())
    return patches, ratios


def _components(n: int, pairs: list[tuple[int, int]]) -> np.ndarray:
    """Connected component label of each of n nodes under ``pairs`` (union-find)."""
    parent = list(range(n))

    def root(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    for i, j in pairs:
        parent[root(i)] = root(j)
    return np.array([root(k) for k in range(n)])


def solve_patch_scales(n: int, pairs: list[tuple[int, int]], ratios: list[torch.Tensor], counts: np.ndarray, *,
                       iterations: int = ITERATIONS, robust: float = ROBUST_LOG
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Log-offsets s (n,) with s_i - s_j ~ log z_j - log z_i on every pair, the valid-pixel-weighted mean of s 0 per
    connected component (``counts`` (n,): valid pixels per patch). Returns (s, median |residual| per pair after,
    before)."""
    if not pairs:
        return np.zeros(n), np.zeros(0), np.zeros(0)
    before = np.array([float(r.abs().median()) for r in ratios])
    target = np.array([float(r.median()) for r in ratios])
    weight = np.array([float(r.numel()) for r in ratios])
    s = np.zeros(n)
    labels = _components(n, pairs)
    for it in range(iterations + 1):
        if it > 0:
            for k, ((i, j), r) in enumerate(zip(pairs, ratios)):
                e = r - (s[i] - s[j])
                c = max(robust, 2.5 * 1.4826 * float((e - e.median()).abs().median()))
                w = 1.0 / (1.0 + (e / c) ** 2)
                weight[k] = float(w.sum())
                target[k] = float((w * r).sum()) / weight[k]
        L = np.zeros((n, n))
        b = np.zeros(n)
        for (i, j), w, d in zip(pairs, weight, target):
            L[i, i] += w
            L[j, j] += w
            L[i, j] -= w
            L[j, i] -= w
            b[i] += w * d
            b[j] -= w * d
        s = np.linalg.lstsq(L, b, rcond=None)[0]
        for label in np.unique(labels):
            members = np.flatnonzero(labels == label)
            c = np.maximum(counts[members], 1e-12)
            s[members] -= float((c * s[members]).sum() / c.sum())
    after = np.array([float((r - (s[i] - s[j])).abs().median()) for (i, j), r in zip(pairs, ratios)])
    return s, after, before


def anchor_offsets(n: int, pairs: list[tuple[int, int]], s: np.ndarray, patches: list[int],
                   ratios: list[torch.Tensor]) -> np.ndarray:
    """The offsets ``s`` with each connected component of the overlap graph moved as a whole to the anchor: by the
    median over all its anchor samples (one per pixel) of log anchor - (log z_i + s_i). Within a component the
    patches keep their relative offsets, so a biased full-image pass cannot bring seams back; a component (or lone
    patch) the anchor does not meet keeps its own mean."""
    out = s.copy()
    labels = _components(n, pairs)
    for label in np.unique(labels):
        members = set(np.flatnonzero(labels == label).tolist())
        samples = [r - s[i] for i, r in zip(patches, ratios) if i in members]
        if samples:
            out[list(members)] += float(torch.cat(samples).median())
    return out


def align_patches(geometry: MergeGeometry, depths: torch.Tensor, anchor: Optional[torch.Tensor] = None, *,
                  stride: int = 2) -> tuple[torch.Tensor, PatchScales]:
    """``depths`` (N, h, w) (clean: 0 where not predicted) multiplied per patch by the solved scale, and the
    ``PatchScales`` found; with ``anchor`` (H, W) each connected group of patches takes the anchor's scale."""
    n = len(geometry.footprints)
    pairs, ratios = overlap_log_ratios(geometry, depths, stride=stride)
    counts = np.array([float((d > 0).sum()) for d in depths])
    s, after, before = solve_patch_scales(n, pairs, ratios, counts)
    report_pairs = list(pairs)
    if anchor is not None:
        patches, anchor_ratios = anchor_log_ratios(geometry, depths, anchor, stride=stride)
        s = anchor_offsets(n, pairs, s, patches, anchor_ratios)
        report_pairs += [(i, n) for i in patches]
        before = np.concatenate([before, [float(r.abs().median()) for r in anchor_ratios]])
        after = np.concatenate([after, [float((r - s[i]).abs().median()) for i, r in zip(patches, anchor_ratios)]])
    scales = np.exp(s)
    factor = torch.as_tensor(scales, dtype=depths.dtype, device=depths.device).view(-1, 1, 1)
    return depths * factor, PatchScales(scales, np.array(report_pairs, dtype=np.int64).reshape(-1, 2), after, before)
