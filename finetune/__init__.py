"""Fine-tuning depth models on warped patches (seed paper sections 4.3 and 5.1).

``PatchDataset`` draws training patches exactly as inference extracts them; ``train(config)`` (or
``patchwrap finetune CONFIG.yaml``) fine-tunes a model through its adapter, on one process or under
``torchrun``; ``patchwrap.finetune.losses`` holds the seed paper's SILog loss and the families' variants.
"""

from .build import build_adapter
from .checkpoints import latest_checkpoint
from .config import ConfigError, TrainConfig, load_config
from .data import PatchDataset, PatchDraw
from .forward import TrainForward, build_loss
from .losses import CanonicalL1Loss, NoValidPixelsError, ScaleInvariantLoss, SILogLoss, valid_mask
from .trainer import train

__all__ = [
    "PatchDataset",
    "PatchDraw",
    "train",
    "TrainConfig",
    "load_config",
    "ConfigError",
    "TrainForward",
    "build_adapter",
    "build_loss",
    "latest_checkpoint",
    "SILogLoss",
    "ScaleInvariantLoss",
    "CanonicalL1Loss",
    "NoValidPixelsError",
    "valid_mask",
]
