"""Standard monocular-depth metrics, evaluation crops and image regions (docs/evaluation.md, "Definitions").

Per image, over the pixels where the ground truth is in (min_depth, max_depth) AND the prediction is
valid AND inside the crop; valid predictions are clamped to [min_depth, max_depth]. Datasets are
scored by averaging per-image values (the convention of the standard evaluation code) or, on
request, by pooling pixels.

Any camera (docs/conventions.md "Depth kinds"): metrics compare like with like. ``to_depth_kind`` turns a prediction
of one kind ("z" or "distance") into the ground truth's kind along the camera's unit rays rhat
(z = distance * rhat_z; z is undefined where rhat_z <= 0, those pixels become invalid: not scored).
``angle_bins`` are the regions of off-axis angle (0-30-60-90-100 degrees and beyond), the fisheye
version of the paper's image thirds (``region_masks``, kept for pinhole images).

Seams (issue 14): ``seam_score`` compares the change of log depth across the seams of a merge (where
``patchwrap.merging.geometry.dominant_patch`` changes) with the change beside them; about 1 when the seams are
no rougher than the surface around them, lower is better. The same seams on dense ground truth give the
reference (real scenes have edges too).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Literal, Optional, Union

import numpy as np
import torch

from patchwrap.options import DEPTH_KINDS

__all__ = ["METRIC_KEYS", "depth_metrics", "aggregate", "crop_mask", "region_masks", "scored_pixels", "Crop",
           "DEPTH_KINDS", "ANGLE_EDGES_DEG", "to_depth_kind", "angle_bins", "angle_bin_names", "seam_score",
           "seam_samples", "SEAM_BAND"]

METRIC_KEYS = ("d1", "d2", "d3", "abs_rel", "sq_rel", "rmse", "rmse_log", "silog", "log10")
Crop = Optional[Literal["garg", "eigen", "nyu_eigen", "kb"]]

ArrayLike = Union[np.ndarray, torch.Tensor]

#: edges (degrees off the optical axis) of the ``angle_bins``: 0-30-60-90-100 (docs/evaluation.md), then the rest of the
#: sphere (a panorama, a fisheye wider than 200 degrees)
ANGLE_EDGES_DEG = (0.0, 30.0, 60.0, 90.0, 100.0, 180.0)
#: half-width (pixels) of the band a seam's jump is measured over: the Gaussian merge blends two patches over
#: about +-6 pixels around the dominant-patch boundary (3 patches on a KITTI frame: 95% of the step inside); a
#: seam then needs 19 valid pixels of each patch beside it
SEAM_BAND = 6


def _numpy(x: ArrayLike, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    if not isinstance(x, np.ndarray):
        raise TypeError(f"{name} must be an (H, W) numpy array or tensor, got {type(x).__name__}")
    if x.ndim != 2:
        raise ValueError(f"{name} must be (H, W), got shape {x.shape}")
    return x


def crop_mask(shape: tuple[int, int], crop: Crop) -> np.ndarray:
    """Boolean (H, W) mask of a standard evaluation crop; bounds truncated with int() and sliced [a:b).

    ``"garg"``: rows 0.40810811 H : 0.99189189 H, cols 0.03594771 W : 0.96405229 W; ``"eigen"``: rows
    0.3324324 H : 0.91351351 H, same cols (375x1242: Garg 153:371, 44:1197; Eigen 124:342); ``"nyu_eigen"``:
    rows 45:471, cols 41:601 (640x480 images); ``"kb"``: KITTI's 352 x 1216 benchmark crop at
    top = H - 352, left = (W - 1216) // 2; None: everything.
    """
    H, W = shape
    mask = np.zeros((H, W), dtype=bool)
    if crop is None:
        mask[:] = True
    elif crop in ("garg", "eigen"):
        r0, r1 = (0.40810811, 0.99189189) if crop == "garg" else (0.3324324, 0.91351351)
        mask[int(r0 * H):int(r1 * H), int(0.03594771 * W):int(0.96405229 * W)] = True
    elif crop == "nyu_eigen":
        mask[45:471, 41:601] = True
    elif crop == "kb":
        top, left = H - 352, (W - 1216) // 2
        if top < 0 or left < 0:
            raise ValueError(f"the KB crop needs an image of at least 352x1216, got {H}x{W}")
        mask[top:top + 352, left:left + 1216] = True
    else:
        raise ValueError(f"crop must be 'garg', 'eigen', 'nyu_eigen', 'kb' or None, got {crop!r}")
    return mask


def region_masks(shape: tuple[int, int]) -> dict[str, np.ndarray]:
    """The left, centre and right thirds of an (H, W) image (seed paper, table 2), as boolean masks."""
    H, W = shape
    edges = [0, W // 3, (2 * W) // 3, W]
    out = {}
    for name, a, b in zip(("left", "centre", "right"), edges[:-1], edges[1:]):
        m = np.zeros((H, W), dtype=bool)
        m[:, a:b] = True
        out[name] = m
    return out


def scored_pixels(pred: ArrayLike, gt: ArrayLike, valid: Optional[ArrayLike] = None, *, min_depth: float = 1e-3,
                  max_depth: float = 80.0, crop: Crop = None, region: Optional[np.ndarray] = None) -> np.ndarray:
    """The (H, W) mask of pixels a metric is computed on."""
    p, g = _numpy(pred, "pred"), _numpy(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"pred {p.shape} and gt {g.shape} must have the same shape")
    v = (np.isfinite(p) & (p > 0)) if valid is None else _numpy(valid, "valid").astype(bool)
    mask = v & np.isfinite(g) & (g > min_depth) & (g < max_depth) & crop_mask(g.shape, crop)
    if region is not None:
        mask &= region
    return mask


def _values(p: np.ndarray, g: np.ndarray) -> dict[str, float]:
    thresh = np.maximum(p / g, g / p)
    e = np.log(p) - np.log(g)
    return {
        "d1": float(np.mean(thresh < 1.25)),
        "d2": float(np.mean(thresh < 1.25 ** 2)),
        "d3": float(np.mean(thresh < 1.25 ** 3)),
        "abs_rel": float(np.mean(np.abs(p - g) / g)),
        "sq_rel": float(np.mean((p - g) ** 2 / g)),
        "rmse": float(np.sqrt(np.mean((p - g) ** 2))),
        "rmse_log": float(np.sqrt(np.mean(e ** 2))),
        "silog": float(100.0 * np.sqrt(max(np.mean(e ** 2) - np.mean(e) ** 2, 0.0))),
        "log10": float(np.mean(np.abs(np.log10(p) - np.log10(g)))),
    }


def depth_metrics(pred: ArrayLike, gt: ArrayLike, valid: Optional[ArrayLike] = None, *, min_depth: float = 1e-3,
                  max_depth: float = 80.0, crop: Crop = None, region: Optional[np.ndarray] = None) -> dict[str, float]:
    """The standard metrics of one image (keys ``METRIC_KEYS``, plus ``pixels``, the count scored).

    ``valid`` is the prediction's mask (default: pred > 0 and finite). ``silog`` is the metric
    100 sqrt(mean e^2 - (mean e)^2), e = log z - log z*, not the training loss. With no pixel to
    score every metric is NaN and ``pixels`` is 0.
    """
    mask = scored_pixels(pred, gt, valid, min_depth=min_depth, max_depth=max_depth, crop=crop, region=region)
    n = int(mask.sum())
    if n == 0:
        return {**{k: float("nan") for k in METRIC_KEYS}, "pixels": 0}
    p = np.clip(_numpy(pred, "pred")[mask].astype(np.float64), min_depth, max_depth)
    g = _numpy(gt, "gt")[mask].astype(np.float64)
    return {**_values(p, g), "pixels": n}


def aggregate(per_image: Iterable[Mapping[str, float]], *, pooled: Optional[Iterable[tuple[np.ndarray, np.ndarray]]] = None
              ) -> dict[str, float]:
    """Mean of per-image metrics over images that scored at least one pixel (the standard convention).

    ``pooled``: instead, (pred values, gt values) pairs of already-masked, clamped pixels, scored as
    one set. ``images`` counts the images averaged, ``pixels`` the pixels scored in all.
    """
    if pooled is not None:
        pairs = list(pooled)
        if not pairs or not sum(len(p) for p, _ in pairs):
            return {**{k: float("nan") for k in METRIC_KEYS}, "images": len(pairs), "pixels": 0}
        p = np.concatenate([np.asarray(a, np.float64) for a, _ in pairs])
        g = np.concatenate([np.asarray(b, np.float64) for _, b in pairs])
        return {**_values(p, g), "images": len(pairs), "pixels": int(len(p))}
    rows = [r for r in per_image if r.get("pixels", 1) > 0]
    if not rows:
        return {**{k: float("nan") for k in METRIC_KEYS}, "images": 0, "pixels": 0}
    out = {k: float(np.mean([r[k] for r in rows])) for k in METRIC_KEYS}
    out["images"] = len(rows)
    out["pixels"] = int(sum(r.get("pixels", 0) for r in rows))
    return out


def to_depth_kind(depth: ArrayLike, valid: Optional[ArrayLike], camera: Any, kind: str, to: str
                  ) -> tuple[np.ndarray, np.ndarray]:
    """``depth`` (H, W) of ``kind`` as depth of kind ``to`` along ``camera``'s rays, and its valid mask.

    Convention: rhat the unit ray of each pixel centre (``camera``: a ``patchwrap.cameras`` camera of the
    image's size); z = distance * rhat_z, distance = z / rhat_z. Where rhat_z <= 0 (at or past 90 degrees
    off axis) z is undefined and, like every pixel the camera does not see, becomes invalid (depth 0), so it
    is not scored. ``valid`` (default: depth > 0 and finite) is kept otherwise. The same kind: ``depth``
    unchanged (float32), valid as given.
    """
    for name, k in (("kind", kind), ("to", to)):
        if k not in DEPTH_KINDS:
            raise ValueError(f"{name} must be 'z' or 'distance', got {k!r}")
    d = _numpy(depth, "depth").astype(np.float32)
    v = (np.isfinite(d) & (d > 0)) if valid is None else _numpy(valid, "valid").astype(bool)
    if kind == to:
        return d, v
    if tuple(camera.image_size) != d.shape:
        raise ValueError(f"depth {d.shape} and camera (H, W) = {tuple(camera.image_size)} must have the same size")
    safe = np.where(v & np.isfinite(d), d, 0.0)
    out = camera.depth_from_distance(safe) if to == "z" else camera.distance_from_depth(safe)
    out = np.asarray(out, np.float32)
    ok = v & (out > 0) & np.isfinite(out)
    return np.where(ok, out, np.float32(0.0)), ok


def _bin_name(a: float, b: float) -> str:
    return f"{a:g}-{b:g} deg"


def angle_bin_names(max_angle: float, edges: Sequence[float] = ANGLE_EDGES_DEG) -> list[str]:
    """Names of the bins ("0-30 deg", ...) a camera whose image circle reaches ``max_angle`` (radians) has."""
    top = math.degrees(max_angle)
    return [_bin_name(a, b) for a, b in zip(edges[:-1], edges[1:]) if a < top - 1e-9]


def angle_bins(camera: Any, edges: Sequence[float] = ANGLE_EDGES_DEG) -> dict[str, np.ndarray]:
    """Boolean (H, W) masks of the camera's valid pixels by off-axis angle: "0-30 deg", "30-60 deg", ... (bins
    [a, b) in degrees, the last one closed), only the bins the camera's ``max_angle`` reaches. ``camera``: a
    ``patchwrap.cameras`` camera, or an (H, W) array of off-axis angles in radians (NaN = not seen)."""
    if isinstance(camera, np.ndarray):
        angle, top = camera, float(np.nanmax(camera)) if np.isfinite(camera).any() else 0.0
    else:
        angle, top = camera.off_axis_angle(), float(camera.max_angle)
    deg = np.degrees(np.where(np.isfinite(angle), angle, -1.0))
    seen = np.isfinite(angle)
    out = {}
    names = angle_bin_names(top, edges)
    for i, name in enumerate(names):
        a, b = edges[i], edges[i + 1]
        last = i == len(names) - 1
        out[name] = seen & (deg >= a) & ((deg <= b + 1e-9) if last else (deg < b))
    return out


def _seams_along_rows(logd: np.ndarray, ok: np.ndarray, dominant: np.ndarray, band: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """|jump| and |steps| (``seam_samples``) at the seams between horizontally adjacent pixels (x, x + 1)."""
    H, W = dominant.shape
    reach = 3 * band + 1  # the windows use pixels x - reach .. x and x + 1 .. x + 1 + reach
    a, b = dominant[:, :-1], dominant[:, 1:]
    ys, xs = np.nonzero((a != b) & (a >= 0) & (b >= 0))
    inside = (xs >= reach) & (xs + 1 + reach < W)
    ys, xs = ys[inside], xs[inside]
    o = np.arange(reach + 1)
    rows, left, right = ys[:, None], xs[:, None] - o, xs[:, None] + 1 + o
    single = ((dominant[rows, left] == dominant[ys, xs][:, None]) & ok[rows, left]).all(1)
    single &= ((dominant[rows, right] == dominant[ys, xs + 1][:, None]) & ok[rows, right]).all(1)
    ys, xs = ys[single], xs[single]
    near_l, far_l = logd[ys, xs - band], logd[ys, xs - reach]
    near_r, far_r = logd[ys, xs + 1 + band], logd[ys, xs + 1 + reach]
    return np.abs(near_r - near_l), np.abs(np.concatenate([near_l - far_l, far_r - near_r]))


def seam_samples(depth: ArrayLike, valid: Optional[ArrayLike], dominant: ArrayLike, *, band: int = SEAM_BAND
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The raw samples of ``seam_score``: |jump| per seam pixel pair and |step| of its neighbouring windows
    (two per pair, one on each side), in log depth (natural log, so unitless: 0.1 is about a 10% step).

    A seam pixel pair is two horizontally or vertically adjacent pixels whose ``dominant`` patches differ (both
    >= 0). Along that pair's direction (the seam's normal, to the pixel grid), with ``b = band``: the jump is the
    change of log depth over the 2b + 1 steps straddling the seam, x - b to x + 1 + b; the neighbouring steps
    are the changes over the 2b + 1 steps just outside it on each side (x - 3b - 1 to x - b and x + 1 + b to
    x + 3b + 2). A pair counts only where all 6b + 4 pixels are valid (``valid``, depth > 0 and finite) and
    those on each side belong to that side's patch, so every window lies on valid pixels of a single patch.
    """
    d = _numpy(depth, "depth").astype(np.float64)
    dom = _numpy(dominant, "dominant").astype(np.int64)
    if d.shape != dom.shape:
        raise ValueError(f"depth {d.shape} and dominant {dom.shape} must have the same shape")
    if int(band) != band or band < 0:
        raise ValueError(f"band must be an integer >= 0, got {band!r}")
    ok = np.isfinite(d) & (d > 0)
    if valid is not None:
        v = _numpy(valid, "valid").astype(bool)
        if v.shape != d.shape:
            raise ValueError(f"depth {d.shape} and valid {v.shape} must have the same shape")
        ok &= v
    logd = np.log(np.where(ok, d, 1.0))
    across_cols = _seams_along_rows(logd, ok, dom, int(band))
    across_rows = _seams_along_rows(logd.T, ok.T, dom.T, int(band))
    return (np.concatenate([across_cols[0], across_rows[0]]), np.concatenate([across_cols[1], across_rows[1]]))


def seam_score(depth: ArrayLike, valid: Optional[ArrayLike], dominant: ArrayLike, *, band: int = SEAM_BAND,
               eps: float = 1e-6) -> float:
    """How much rougher a merged depth map is across its seams than beside them: median |jump| over the seam
    pixel pairs / (median |step| of their neighbouring windows + ``eps``), in log depth (``seam_samples``).

    ``depth`` (H, W) metres (any positive unit: the score is invariant to a global scale), ``valid`` (H, W) bool
    or None (then depth > 0 and finite), ``dominant`` (H, W) int: per pixel the index of the patch whose merge
    weight is the largest, -1 where none sees it (``patchwrap.merging.geometry.dominant_patch(layout)``).
    numpy arrays or torch tensors.

    Lower is better: about 1 means the seams are no rougher than the surface around them (a smooth surface
    changes by as much over the band as over the windows beside it); two patches whose scales differ by a
    factor s add about |log s| to every jump across their seam. Computed on dense ground truth with the same
    ``dominant`` it is the reference a prediction is judged against: about 1 as well, since the seams are
    placed independently of the scene's edges.
    Returns NaN where there is no seam pixel pair (a one-patch layout, patches that do not touch, seams with
    too few valid pixels around them).

    Why this form: the jump is measured over a band of 2 ``band`` + 1 pixels, not between two adjacent
    pixels, because the Gaussian merge spreads a disagreement between patches over about a dozen pixels
    (the default 3-patch warp layout of a KITTI frame, patches scaled 0.9 and 1.1: the largest single-pixel
    step is a sixth of the whole, so a one-pixel jump against the steps 2-4 pixels away reads only about 2;
    ``band=0``, a one-pixel jump against the adjacent steps, reads 1.2; the default band, 21). A ratio
    of medians rather than the median of per-pair ratios, because surfaces that are flat along the normal
    (fronto-parallel walls, quantised ground truth) make single ratios 0/0; medians rather than means, so
    real depth edges that cross a seam at a few pixels, or lie in a neighbouring window, move it little.
    """
    jumps, steps = seam_samples(depth, valid, dominant, band=band)
    if jumps.size == 0:
        return float("nan")
    return float(np.median(jumps) / (np.median(steps) + eps))
