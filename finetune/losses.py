"""Training losses: the scale-invariant log loss of the seed paper (eq. 16) and the families' variants.

With g = log z - log z* over the valid pixels, ``SILogLoss`` computes alpha sqrt(mean g^2 - lambda (mean g)^2),
alpha = 10, lambda = 0.85: the form of the NeWCRFs and BTS code, which the paper cites as [33]. The paper
prints alpha sqrt(mean g^2) - lambda (mean g)^2; patchwrap keeps the code's form. Pixels count when the
ground truth is in (min_depth, max_depth), the prediction is positive and the optional mask allows them. A
batch without any such pixel raises ``NoValidPixelsError`` instead of returning NaN (the trainer skips it).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Optional

import torch

__all__ = ["NoValidPixelsError", "valid_mask", "SILogLoss", "ScaleInvariantLoss", "CanonicalL1Loss"]


class NoValidPixelsError(ValueError):
    """A batch has no pixel with valid ground truth in range: there is nothing to learn from it."""


def valid_mask(pred: torch.Tensor, target: torch.Tensor, mask: Optional[torch.Tensor] = None, *,
               min_depth: float = 1e-3, max_depth: float = 80.0) -> torch.Tensor:
    """Pixels a depth loss may use: target in (min_depth, max_depth), finite positive prediction, ``mask``."""
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} must have the same shape")
    m = torch.isfinite(target) & (target > min_depth) & (target < max_depth) & torch.isfinite(pred) & (pred > 0)
    if mask is not None:
        if mask.shape != target.shape:
            raise ValueError(f"mask {tuple(mask.shape)} must have the target's shape {tuple(target.shape)}")
        m &= mask.bool()
    return m


class ScaleInvariantLoss(torch.nn.Module):
    """alpha sqrt(mean g^2 - lam (mean g)^2) with g = log pred - log target over the valid pixels.

    ``per_image=False`` pools the pixels of the batch (NeWCRFs/BTS); ``per_image=True`` computes it for
    each image and averages (UniDepth's form). ``SILogLoss`` is the paper's setting (alpha 10, lam 0.85);
    Depth Anything V2's fine-tuning uses alpha 1, lam 0.5.
    """

    def __init__(self, alpha: float = 10.0, lam: float = 0.85, *, per_image: bool = False, min_depth: float = 1e-3,
                 max_depth: float = 80.0) -> None:
        super().__init__()
        if not 0.0 <= lam <= 1.0:
            raise ValueError(f"lam must be in [0, 1] (the variance term stays non-negative), got {lam}")
        self.alpha, self.lam, self.per_image = float(alpha), float(lam), per_image
        self.min_depth, self.max_depth = min_depth, max_depth

    def extra_repr(self) -> str:
        return (f"alpha={self.alpha:g}, lam={self.lam:g}, per_image={self.per_image}, "
                f"depth in ({self.min_depth:g}, {self.max_depth:g})")

    def _value(self, g: torch.Tensor) -> torch.Tensor:
        return self.alpha * torch.sqrt((g.pow(2).mean() - self.lam * g.mean().pow(2)).clamp_min(1e-12))

    def forward(self, pred: torch.Tensor, target: torch.Tensor, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        m = valid_mask(pred, target, mask, min_depth=self.min_depth, max_depth=self.max_depth)
        if not bool(m.any()):
            raise NoValidPixelsError("no pixel of the batch has valid ground truth in range and a positive prediction")
        g = torch.log(pred.float().clamp_min(1e-12)) - torch.log(target.float().clamp_min(1e-12))
        if not self.per_image:
            return self._value(g[m])
        values = [self._value(g[i][m[i]]) for i in range(g.shape[0]) if bool(m[i].any())]
        return torch.stack(values).mean()


class SILogLoss(ScaleInvariantLoss):
    """The seed paper's loss (eq. 16 in the NeWCRFs/BTS code's form): alpha = 10, lambda = 0.85, pooled."""

    def __init__(self, alpha: float = 10.0, lam: float = 0.85, **kwargs) -> None:
        super().__init__(alpha, lam, **kwargs)


class CanonicalL1Loss(torch.nn.Module):
    """Metric3D's fine-tuning loss: L1 between canonical-space depths, optionally over its GRU sequence.

    ``forward(preds, target_canonical, mask)``: ``preds`` one (b, h, w) prediction or the sequence (first to
    last); the i-th of N is weighted gamma^(N - 1 - i), so the last counts most. The target must already
    be in the canonical camera (depth x f_canonical / f).
    """

    def __init__(self, gamma: float = 0.9, *, min_depth: float = 1e-3, max_depth: float = 200.0) -> None:
        super().__init__()
        self.gamma, self.min_depth, self.max_depth = float(gamma), min_depth, max_depth

    def extra_repr(self) -> str:
        return f"gamma={self.gamma:g}"

    def forward(self, preds: torch.Tensor | Sequence[torch.Tensor], target: torch.Tensor,
                mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        seq = [preds] if isinstance(preds, torch.Tensor) else list(preds)
        if not seq:
            raise ValueError("preds must be a tensor or a non-empty sequence of tensors")
        m = valid_mask(seq[-1], target, mask, min_depth=self.min_depth, max_depth=self.max_depth)
        if not bool(m.any()):
            raise NoValidPixelsError("no pixel of the batch has valid ground truth in range and a positive prediction")
        n = len(seq)
        total = torch.zeros((), dtype=torch.float32, device=target.device)
        for i, p in enumerate(seq):
            total = total + self.gamma ** (n - 1 - i) * (p.float() - target.float())[m].abs().mean()
        return total
