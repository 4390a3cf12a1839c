"""``callable``: any function or module that already follows the core contract, plus its constraints."""

from __future__ import annotations

from typing import Any, Optional

import torch

from patchwrap.constraints import InputConstraints
from patchwrap.registry import register_adapter
from patchwrap.wrapper import as_patch_model

from .base import DepthAdapter, TrainOutput

__all__ = ["CallableAdapter"]


@register_adapter("callable")
class CallableAdapter(DepthAdapter):
    """A user's ``f(images, K) -> depth`` (or ``f(images)``) with user-given ``constraints``.

    The model gets images (b, 3, h, w) RGB in [0, 1] and, if it takes two arguments, the patch K;
    it must return metric z-depth (b, h, w) / (b, 1, h, w) or a dict with ``depth`` (and
    ``confidence``). This is what ``PatchWrapper(model)`` does for a bare callable.
    """

    name = "callable"

    def __init__(self, model: Any, constraints: Optional[InputConstraints] = None) -> None:
        super().__init__(model, constraints)
        self._call = as_patch_model(model)

    def forward(self, images: torch.Tensor, K: torch.Tensor) -> Any:
        return self._call(images, K)

    def forward_train(self, images: torch.Tensor, K: torch.Tensor) -> TrainOutput:
        out = self._call(images, K)
        if isinstance(out, dict):
            depth, conf = out["depth"], out.get("confidence")
        else:
            depth, conf = out, None
        if depth.ndim == 4:
            depth = depth[:, 0]
        if conf is not None and conf.ndim == 4:
            conf = conf[:, 0]
        return TrainOutput(depth, conf)
