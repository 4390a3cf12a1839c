"""Fine-tuning depth models on warped patches (seed paper sections 4.3 and 5.1)."""

from .losses import CanonicalL1Loss, NoValidPixelsError, ScaleInvariantLoss, SILogLoss, valid_mask

__all__ = ["SILogLoss", "ScaleInvariantLoss", "CanonicalL1Loss", "NoValidPixelsError", "valid_mask"]
