"""The run loop: every patch of every image through sample -> model -> accumulate, in batches.

``predict_patches`` does the work on normalised inputs (float images, checked cameras, planned layouts) with the
settings ``WrapperSettings`` holds; ``patchwrap.wrapper.PatchWrapper`` is the facade that validates, plans, caches
and converts. Memory holds one batch of patches whatever their number (except with alignment, which holds an
image's patch depths until all are in).
"""

from __future__ import annotations

import math
import os
import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, Optional, Union

import torch
from pydantic import ConfigDict, field_validator

from .merging.align import PatchScales, align_patches
from .merging.depth_kinds import default_depth_kind
from .merging.geometry import merge_geometry
from .merging.merge import DepthAccumulator, MergedDepth, clean_depth, complete_patches
from .model.adapter import PatchModel
from .model.constraints import InputConstraints
from .model.model_input import InputTransform, plan_model_input
from .options import Align, DepthKind, InvalidDepth
from .planning.options import PlanOptions
from .planning.patch import PatchLayout
from .planning.plan import input_scale
from .sampling.extract import fill_values, sample_patches, source_for_sampling
from .sampling.geometry import SamplingGeometry, sampling_geometry
from .validation import check_image_range

__all__ = ["predict_patches", "WrapperSettings", "batch_patches", "warn_user", "DEFAULT_BATCH_PIXELS"]

#: ``batch_size="auto"``: patches per model call such that a call holds at most this many input pixels
#: (at least one patch): 2 Mpx, e.g. 3 Metric3D inputs of 616x1064 or 4 NeWCRFs inputs of 352x1216.
DEFAULT_BATCH_PIXELS = 2_000_000

_HERE = os.path.dirname(os.path.abspath(__file__))


def warn_user(message: str, category: type[Warning]) -> None:
    """warnings.warn pointing at the first caller outside patchwrap's core (the user's call)."""
    frame, level = sys._getframe(0), 1
    while frame is not None and os.path.dirname(os.path.abspath(frame.f_code.co_filename)) == _HERE:
        frame, level = frame.f_back, level + 1
    warnings.warn(message, category, stacklevel=level)


def batch_patches(batch_size: Union[int, str], input_size: tuple[int, int]) -> int:
    """Patches per model call: ``batch_size``, or for ``"auto"`` as many inputs of ``input_size`` as fit in
    DEFAULT_BATCH_PIXELS (at least 1)."""
    if batch_size == "auto":
        return max(1, DEFAULT_BATCH_PIXELS // (input_size[0] * input_size[1]))
    return int(batch_size)


class WrapperSettings(PlanOptions):
    """Settings of a PatchWrapper, validated once when it is built: the plan's options (``PlanOptions``) and how the
    run goes (``batch_size``, ``weight``, ``dtype``, ``invalid_depth``, ``align``, ``depth_kind``)."""

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)

    batch_size: Union[Literal["auto"], int] = "auto"
    weight: Union[Literal["gaussian", "uniform"], Callable] = "gaussian"
    dtype: Optional[Literal["float32", "float16", "bfloat16"]] = None
    invalid_depth: InvalidDepth = "raise"
    align: Align = "none"
    depth_kind: Optional[DepthKind] = None

    @field_validator("batch_size")
    @classmethod
    def _batch(cls, v):
        if v != "auto" and (isinstance(v, bool) or v < 1):
            raise ValueError(f"batch_size must be 'auto' or a positive integer, got {v!r}")
        return v


def _split_output(out: Any, b: int, size: tuple[int, int],
                  any_size: bool = False) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
    """The model's depth and confidence as (b, h, w) float32 maps; ``any_size``: the constraints let the
    output have another size than the input (``output_resize``)."""
    conf = None
    if isinstance(out, dict):
        if "depth" not in out:
            raise ValueError(f"model returned a dict without 'depth' (keys: {sorted(out)})")
        conf = out.get("confidence")
        out = out["depth"]
    if not isinstance(out, torch.Tensor):
        raise TypeError(f"model must return a tensor (b, h, w) / (b, 1, h, w) or a dict with 'depth', got {type(out).__name__}")

    def shaped(t: torch.Tensor, what: str) -> torch.Tensor:
        if t.ndim == 4 and t.shape[1] == 1:
            t = t[:, 0]
        if t.ndim == 3 and t.shape[0] == b and any_size:
            return t.float()
        if tuple(t.shape) != (b, *size):
            raise ValueError(f"model {what} must be ({b}, {size[0]}, {size[1]}) or ({b}, 1, {size[0]}, {size[1]}) "
                             f"for an input of ({b}, 3, {size[0]}, {size[1]}), got {tuple(t.shape)}")
        return t.float()

    return shaped(out, "depth"), None if conf is None else shaped(conf, "confidence")


def _input_scale(layout: PatchLayout, constraints: InputConstraints) -> float:
    return input_scale(layout.method, layout.K, constraints)


def predict_patches(
    model: PatchModel,
    images: Union[torch.Tensor, Sequence[torch.Tensor]],
    layouts: Sequence[PatchLayout],
    *,
    constraints: InputConstraints,
    settings: WrapperSettings,
    device: torch.device,
    on_masked: Optional[Callable[[int], None]] = None,
    depth_kind: Optional[DepthKind] = None,
    cache: bool = True,
    image_range: Optional[torch.Tensor] = None,
    anchors: Optional[Sequence[Optional[torch.Tensor]]] = None,
) -> list[MergedDepth]:
    """Run ``model`` on every patch of ``layouts`` (one per image of ``images``: (B, 3, H, W), or B (3, H, W) tensors
    of any sizes) and merge.

    The merged depth is of kind ``depth_kind`` (default: the source camera's, "z" for pinhole and OpenCV
    sources, "distance" for fisheyes and panoramas; ``depth_kinds.depth_kind_factor``).

    Patches of all images go through the model in batches of ``settings.batch_size`` (``"auto"``:
    ``batch_patches``), a batch mixing images where it spans several: each batch is sampled with the cached
    geometry (``patchwrap.sampling.geometry_cache``, unless ``cache=False``), run, checked, cropped/resized back to the patch
    (``plan_model_input``) and streamed into each image's ``DepthAccumulator``, so memory holds one batch of
    patches whatever their number. The finite/positive check of the model's depth is read once, at the end (one
    host synchronisation on CUDA), with ``image_range`` (the float images' (min, max) on the device, left
    unchecked by ``check_image(check_range=False)``) when given. With ``invalid_depth="mask"``, ``on_masked(n)``
    hears of the masked pixels (default: a warning).

    With ``settings.align`` other than ``"none"`` the patches of an image are held until all are predicted, scaled
    per patch (``patchwrap.merging.align``; ``anchors``: per image an (H, W) full-image depth of the merge's kind for
    ``"anchor"``) and merged; the scales are in ``MergedDepth.patch_scales``.
    """
    results: list[Optional[MergedDepth]] = [None] * len(layouts)
    amp_dtype = {"float16": torch.float16, "bfloat16": torch.bfloat16}.get(settings.dtype or "float32")
    n_bad = torch.zeros((), dtype=torch.int64, device=device)
    for (size, scale, wrap), members in _groups(layouts, constraints).items():
        group = _prepare_group(images, layouts, members, size, scale, wrap, constraints=constraints,
                               settings=settings, device=device, depth_kind=depth_kind, cache=cache)
        n_bad = n_bad + _run_group(model, group, settings, amp_dtype, device, anchors, results)
    _report_bad_depth(n_bad, image_range, settings, on_masked, device)
    return results  # type: ignore[return-value]


def _groups(layouts: Sequence[PatchLayout], constraints: InputConstraints
            ) -> dict[tuple[tuple[int, int], float, bool], list[int]]:
    """The images whose patches can share model calls: same patch size, input scale and wrapping."""
    groups: dict[tuple[tuple[int, int], float, bool], list[int]] = {}
    for b, lay in enumerate(layouts):
        wrap = lay.is_ray and lay.source_camera.wraps
        groups.setdefault((lay.patch_size, _input_scale(lay, constraints), wrap), []).append(b)
    return groups


@dataclass
class _Group:
    """One group of images on the device: their sources, per-layout geometry and accumulators, how the model's
    input is fitted (``tf``) and how many patches go into one model call (``step``)."""

    members: list[int]
    source: list[torch.Tensor]
    fill: Optional[torch.Tensor]
    sampling: list[SamplingGeometry]
    accumulators: list[DepthAccumulator]
    tf: InputTransform
    step: int


def _prepare_group(images: Any, layouts: Sequence[PatchLayout], members: list[int], size: tuple[int, int],
                   scale: float, wrap: bool, *, constraints: InputConstraints, settings: WrapperSettings,
                   device: torch.device, depth_kind: Optional[DepthKind], cache: bool) -> _Group:
    crop = all(layouts[b].patches[0].is_crop for b in members)
    source = [images[b].to(device) if crop else source_for_sampling(images[b][None].to(device), torch.float32,
                                                                    wrap)[0] for b in members]
    fill = fill_values(constraints.pad_value, source[0].shape[0], torch.float32, device)
    sampling = [sampling_geometry(layouts[b], device, cache=cache) for b in members]
    accumulators = [DepthAccumulator(merge_geometry(layouts[b], device, weight=settings.weight,
                                                    depth_kind=depth_kind or default_depth_kind(layouts[b]),
                                                    cache=cache)) for b in members]
    tf = plan_model_input(size, constraints, scale)
    return _Group(members, source, fill, sampling, accumulators, tf, batch_patches(settings.batch_size, tf.input_size))


def _run_group(model: PatchModel, g: _Group, settings: WrapperSettings, amp_dtype: Optional[torch.dtype],
               device: torch.device, anchors: Optional[Sequence[Optional[torch.Tensor]]],
               results: list[Optional[MergedDepth]]) -> torch.Tensor:
    """Every patch of the group through the model in batches of ``g.step``, streamed into the accumulators (or held
    for alignment, the one mode that needs every patch of an image before it merges any); the group's merged maps
    go into ``results``. Returns the count of bad depth values at seeing pixels."""
    pairs = [(j, i) for j, geo in enumerate(g.sampling) for i in range(len(geo))]
    held: Optional[list[list[Any]]] = None
    if settings.align != "none":
        held = [[None] * len(geo) for geo in g.sampling]
    n_bad = torch.zeros((), dtype=torch.int64, device=device)
    for s in range(0, len(pairs), g.step):
        segments = _segments(pairs[s : s + g.step])
        d, c, bad, complete = _predict_batch(model, g, segments, amp_dtype, device)
        n_bad = n_bad + bad
        k = 0
        for j, i0, i1 in segments:
            for i in range(i0, i1):
                if held is not None:
                    held[j][i] = (d[k], None if c is None else c[k])
                else:
                    g.accumulators[j].add(i, d[k], None if c is None else c[k], complete=complete[k])
                k += 1
    for j, (b, acc) in enumerate(zip(g.members, g.accumulators)):
        scales = None
        if held is not None:
            scales = _aligned_merge(acc, held[j], None if anchors is None else anchors[b])
        results[b] = acc.result()
        results[b].patch_scales = scales
    return n_bad


def _predict_batch(model: PatchModel, g: _Group, segments: list[tuple[int, int, int]],
                   amp_dtype: Optional[torch.dtype], device: torch.device
                   ) -> tuple[torch.Tensor, Optional[torch.Tensor], torch.Tensor, list[bool]]:
    """Sample the patches of ``segments``, run the model once, and return (depth, confidence, bad count, complete)
    in patch pixels."""
    patches = _cat([sample_patches(g.source[j], g.sampling[j], i0, i1, g.fill) for j, i0, i1 in segments])
    valid = _cat([g.sampling[j].valid[i0:i1] for j, i0, i1 in segments])
    n_valid = sum(g.sampling[j].valid_count[i0:i1].sum() for j, i0, i1 in segments)
    K_patch = _cat([g.sampling[j].K_patches[i0:i1] for j, i0, i1 in segments])
    seeing = [bool(v) for j, i0, i1 in segments for v in g.sampling[j].all_valid[i0:i1]]
    x = g.tf.images(patches)
    K_in = g.tf.intrinsics(K_patch)
    with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
        out = model(x, K_in)
    d, c = _split_output(out, x.shape[0], g.tf.input_size, any_size=g.tf.output_resize is not None)
    d, bad, complete = _checked_depth(g.tf.output(d, K_in, is_depth=True), valid, seeing, n_valid)
    if c is not None:
        c = clean_depth(g.tf.output(c, K_in, is_depth=False), torch.float32)
    return d, c, bad, complete


def _report_bad_depth(n_bad: torch.Tensor, image_range: Optional[torch.Tensor], settings: WrapperSettings,
                      on_masked: Optional[Callable[[int], None]], device: torch.device) -> None:
    """Read the bad-depth count (with the image range, in one host synchronisation) and raise or report it."""
    if image_range is None:
        n = int(n_bad)
    else:
        n, lo, hi = torch.cat([n_bad.double().view(1), image_range.double().to(device)]).tolist()
        check_image_range(lo, hi, "image")
    if n:
        n = int(n)
        if settings.invalid_depth == "raise":
            raise ValueError(f"model returned non-finite or non-positive depth at {n} patch pixels; "
                             "from Python, build the PatchWrapper with invalid_depth='mask' (patchwrap "
                             "predict / eval: --invalid-depth mask) to drop such pixels with a warning")
        if on_masked is not None:
            on_masked(n)
        else:
            warn_user(f"masking {n} patch pixels where the model returned non-finite or non-positive depth",
                  RuntimeWarning)


def _checked_depth(d: torch.Tensor, valid: torch.Tensor, seeing: list[bool], n_valid: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor, list[bool]]:
    """The model's (n, h, w) depth as the merge reads it: 0 outside the patch pixels that see the source and where
    the value is not finite and > 0; with the count of such values at seeing pixels and, per patch, whether every
    pixel holds a depth (``complete_patches``; ``seeing``: per patch, whether all its pixels see the source). On the
    CPU, where reading a value costs nothing, a batch whose values are all finite and positive (the usual case)
    skips the cleaning passes."""
    d = d.float()
    full = all(seeing)
    if d.device.type == "cpu" and math.isfinite(float(d.sum())) and float(d.amin()) > 0:
        return (d if full else d * valid), torch.zeros((), dtype=torch.int64), list(seeing)
    d = clean_depth(d, torch.float32)
    if not full:
        d.mul_(valid)
    positive = torch.sign(d).flatten(1).sum(1)
    return d, n_valid - positive.sum().to(torch.int64), complete_patches(d, positive)


def _aligned_merge(accumulator: DepthAccumulator, held: list[Any], anchor: Optional[torch.Tensor]) -> PatchScales:
    """Scale the held (depth, confidence) of every patch of one image by the alignment and merge them."""
    scaled, scales = align_patches(accumulator.geometry, torch.stack([d for d, _ in held]), anchor)
    complete = complete_patches(scaled)
    for i, (_, confidence) in enumerate(held):
        accumulator.add(i, scaled[i], confidence, complete=complete[i])
    return scales


def _cat(tensors: list[torch.Tensor]) -> torch.Tensor:
    return tensors[0] if len(tensors) == 1 else torch.cat(tensors)


def _segments(pairs: Sequence[tuple[int, int]]) -> list[tuple[int, int, int]]:
    """(image, first patch, end patch) runs of consecutive (image, patch) pairs."""
    out: list[tuple[int, int, int]] = []
    for j, i in pairs:
        if out and out[-1][0] == j and out[-1][2] == i:
            out[-1] = (j, out[-1][1], i + 1)
        else:
            out.append((j, i, i + 1))
    return out


