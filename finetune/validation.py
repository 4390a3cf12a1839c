"""Validation during fine-tuning: ``PatchWrapper``'s metrics over the validation set, as at inference."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any, Optional

import torch

from patchwrap.model.adapter import DepthAdapter

from .build import item_camera
from .config import TrainConfig

__all__ = ["validate"]


def validate(adapter: DepthAdapter, dataset: Sequence[dict[str, Any]], cfg: TrainConfig,
             size: Optional[tuple[int, int]], focal: Optional[float], device: torch.device) -> dict[str, float]:
    """``PatchWrapper``'s metrics over the validation set (``patchwrap.evals.metrics.aggregate``) plus
    ``dropped_pixels``: the patch pixels it masked because the model returned non-finite or non-positive depth
    there (``PatchWrapper.masked_pixels``), summed over the images and reported in one RuntimeWarning; every other
    warning passes as it is."""
    from patchwrap.evals.metrics import aggregate, depth_metrics
    from patchwrap.wrapper import PatchWrapper

    v = cfg.validation
    method = v.method or cfg.patches.method
    opts: dict[str, Any] = dict(method=method, batch_size=v.batch_size, device=device,
                                padding=cfg.patches.padding, rotation=cfg.patches.rotation, down=cfg.patches.down)
    if method != "full" and size is not None:
        opts["patch_size"] = size
    if method == "warp" and focal is not None and adapter.constraints.render_focal is None:
        opts["focal"] = focal
    dtype = {"bf16": "bfloat16", "fp16": "float16"}.get(cfg.precision)
    with warnings.catch_warnings():
        # counted below and reported once per validation (the wrapper would warn once per wrapper)
        warnings.filterwarnings("ignore", message="masking .* patch pixels", category=RuntimeWarning)
        wrapper = PatchWrapper(adapter, dtype=dtype, invalid_depth="mask", **opts)
        rows = []
        n = len(dataset) if v.max_images is None else min(v.max_images, len(dataset))
        for i in range(n):
            item = dataset[i]
            pred = wrapper.predict(item["image"], item_camera(item), depth_kind=item.get("depth_kind"))
            rows.append(depth_metrics(pred.depth, item["depth"], pred.valid, min_depth=v.min_depth,
                                      max_depth=v.max_depth, crop=v.crop))
    dropped = wrapper.masked_pixels
    if dropped:
        warnings.warn(f"validation dropped {dropped} patch pixels with non-finite or non-positive depth",
                      RuntimeWarning, stacklevel=2)
    return {**aggregate(rows), "dropped_pixels": dropped}
