"""``patchwrap finetune``: fine-tune a model on warped patches, through ``patchwrap.finetune`` (imported when the
command runs: the core never imports it)."""

from __future__ import annotations

import argparse

from .common import UsageError

__all__ = ["finetune_command"]


def finetune_command(args: argparse.Namespace) -> int:
    """Train from the config file (``--resume``: from its newest checkpoint) and print where the weights are."""
    from patchwrap.finetune import ConfigError, train

    try:
        weights = train(args.config, resume=args.resume)
    except ConfigError as exc:  # the config file is this command's argument
        raise UsageError(str(exc)) from None
    print(f"fine-tuned weights: {weights}")
    return 0
