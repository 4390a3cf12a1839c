"""Learning-rate schedules as a factor of the base rate per optimiser step (for ``LambdaLR``)."""

from __future__ import annotations

import math
from collections.abc import Callable

from .config import ScheduleConfig

__all__ = ["lr_factor"]


def lr_factor(config: ScheduleConfig, total_steps: int, steps_per_epoch: int) -> Callable[[int], float]:
    """The factor at optimiser step t (0-based) of a run of ``total_steps``.

    ``step``: gamma ** floor(t / (every_epochs * steps_per_epoch)) (the seed paper: 0.9 every 8 epochs);
    ``poly``: end + (1 - end) (1 - t / T)^power; ``cosine``: end + (1 - end) (1 + cos(pi t / T)) / 2;
    ``constant``: 1. A linear warm-up from 1 / (warmup + 1) to 1 over the first ``warmup_steps`` steps
    multiplies any of them.
    """
    if total_steps < 1 or steps_per_epoch < 1:
        raise ValueError(f"total_steps and steps_per_epoch must be positive, got {total_steps}, {steps_per_epoch}")
    c = config

    def base(t: int) -> float:
        if c.name == "constant":
            return 1.0
        if c.name == "step":
            return c.gamma ** (t // (c.every_epochs * steps_per_epoch))
        progress = min(max(t, 0), total_steps) / total_steps
        if c.name == "poly":
            return c.end_factor + (1 - c.end_factor) * (1 - progress) ** c.power
        return c.end_factor + (1 - c.end_factor) * 0.5 * (1 + math.cos(math.pi * progress))

    def factor(t: int) -> float:
        warm = (t + 1) / (c.warmup_steps + 1) if t < c.warmup_steps else 1.0
        return warm * base(t)

    return factor
