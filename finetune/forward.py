"""The training forward pass and its loss: what one batch of patches costs a model, through its adapter.

``TrainForward`` feeds patches through the same input transform as inference (``patchwrap.model.model_input``)
and turns the adapter's ``forward_train`` output into metric depth the way the core does at inference;
``TrainingLoss`` compares it with the ground truth using the family's own loss.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from patchwrap.model.adapter import DepthAdapter
from patchwrap.model.model_input import InputTransform

from .config import ConfigError, LossConfig
from .losses import CanonicalL1Loss, ScaleInvariantLoss, valid_mask

__all__ = ["TrainForward", "TrainingLoss", "build_loss"]


class TrainingLoss:
    """The loss of one batch from the adapter's training output, a metric target and a mask.

    ``kind`` ``silog`` / ``scale_invariant`` / ``depth_anything`` compare metric depth; ``canonical_l1``
    compares Metric3D's canonical depth (over its GRU sequence when given) with target / scale. Raises
    ``NoValidPixelsError`` for a batch without a valid pixel.
    """

    def __init__(self, kind: str, cfg: LossConfig) -> None:
        self.kind, self.min_depth, self.max_depth = kind, cfg.min_depth, cfg.max_depth
        if kind == "canonical_l1":
            self.fn: nn.Module = CanonicalL1Loss(cfg.gamma, min_depth=0.0, max_depth=float("inf"))
            return
        alpha, lam, per_image = {"silog": (10.0, 0.85, False), "scale_invariant": (10.0, 0.85, True),
                                 "depth_anything": (1.0, 0.5, False)}[kind]
        self.fn = ScaleInvariantLoss(cfg.alpha if cfg.alpha is not None else alpha, cfg.lam if cfg.lam is not None else lam,
                                     per_image=cfg.per_image if cfg.per_image is not None else per_image,
                                     min_depth=cfg.min_depth, max_depth=cfg.max_depth)

    def __call__(self, out: dict[str, Any], target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if self.kind != "canonical_l1":
            return self.fn(out["depth"], target, mask)
        if "canonical_depth" not in out:
            raise ConfigError("loss canonical_l1 needs a canonical-focal adapter (metric3d): its training output "
                              "has no canonical_depth")
        m = valid_mask(out["depth"], target, mask, min_depth=self.min_depth, max_depth=self.max_depth)
        preds = out.get("predictions_list") or out["canonical_depth"]
        return self.fn(preds, target / out["scale"].view(-1, 1, 1).to(target.dtype), m)

    def __repr__(self) -> str:
        return f"TrainingLoss({self.kind!r}, {self.fn!r})"


def build_loss(cfg: LossConfig, adapter: DepthAdapter) -> TrainingLoss:
    """The configured loss; ``auto`` is the family's own fine-tuning loss (docs/finetuning.md)."""
    kind = cfg.name
    if kind == "auto":
        kind = {"metric3d": "canonical_l1", "unidepth": "scale_invariant",
                "depth_anything_v2": "depth_anything"}.get(getattr(adapter, "name", ""), "silog")
    return TrainingLoss(kind, cfg)


class TrainForward(nn.Module):
    """``forward(patches, K_patch)`` = the adapter's ``forward_train`` on the network input, as a dict.

    ``patches`` (b, 3, h, w) RGB in [0, 1] and ``K_patch`` (b, 3, 3) go through the inference input
    transform (padding to the stride). The network's depth becomes metric patch depth exactly as at
    inference (``InputTransform.output``: cut back to the patch, rescaled by f_in / canonical_focal
    once for a canonical-focal family); every other map of the input's size is cut back unchanged.
    A canonical-focal family also gets ``canonical_depth`` (b, h, w) and ``scale`` (b,) = f_in /
    canonical_focal, what its canonical loss compares. DDP reduces gradients only for calls of the
    module it wraps, hence this module.
    """

    def __init__(self, adapter: DepthAdapter, transform: InputTransform) -> None:
        super().__init__()
        self.adapter = adapter
        self.transform = transform

    def _to_patch(self, t: Any) -> Any:
        tf = self.transform
        if isinstance(t, torch.Tensor) and t.ndim == 3 and tuple(t.shape[-2:]) == tf.input_size:
            return tf.to_patch(t, is_depth=True)
        if isinstance(t, list):
            return [self._to_patch(v) for v in t]
        return t

    def forward(self, patches: torch.Tensor, K_patch: torch.Tensor) -> dict[str, Any]:
        tf = self.transform
        x = tf.images(patches)
        K_in = tf.intrinsics(K_patch)
        out = self.adapter.forward_train(x, K_in)
        result: dict[str, Any] = {k: self._to_patch(v) for k, v in out.extras.items() if v is not None}
        result["depth"] = tf.output(out.depth, K_in, is_depth=True)
        if out.confidence is not None:
            result["confidence"] = tf.to_patch(out.confidence, is_depth=False)
        if tf.canonical_focal is not None:
            result["canonical_depth"] = tf.to_patch(tf.network_depth(out.depth), is_depth=True)
            result["scale"] = tf.depth_scale(K_in)
        return result
