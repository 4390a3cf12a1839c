"""Resuming a run with a changed config: which keys may change, and a longer run's schedule.

``saved_run`` compares the config with the run's ``config.json`` key by key and refuses any change
but those of ``RESUME_FREE_KEYS`` (where the run lives and how it reports) and ``RESUME_LENGTH_KEYS``
(a longer run: ``check_length``); ``reschedule`` gives a grown run its new schedule from the resumed step.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Optional

import torch

from .config import ConfigError, TrainConfig

__all__ = ["RESUME_FREE_KEYS", "RESUME_LENGTH_KEYS", "config_changes", "describe", "saved_run", "check_length",
           "reschedule"]

#: Keys that may differ on ``--resume``: where the run lives and how it reports, none of which changes the weights.
RESUME_FREE_KEYS = ("out_dir", "progress", "log_every", "num_workers", "keep_checkpoints", "checkpoint_every")
#: The run's length: on ``--resume`` these may change when the run grows longer (never shorter).
RESUME_LENGTH_KEYS = ("steps", "epochs")
_PATH_LEAF = re.compile(r"^(path|root|dir|file|checkpoint|out_dir|raw_root|depth_root|split_file)$|_(path|root|dir|file)$")
_ABSENT = "(not set)"


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict) and value:
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: value}


def _same_leaf(key: str, old: Any, new: Any) -> bool:
    if old == new:
        return True
    # a path written relative in one config and absolute in the other (relative: to the working directory)
    return (isinstance(old, str) and isinstance(new, str) and bool(_PATH_LEAF.search(key.rsplit(".", 1)[-1]))
            and os.path.abspath(old) == os.path.abspath(new))


def config_changes(saved: dict[str, Any], cfg: TrainConfig) -> dict[str, tuple[Any, Any]]:
    """The dotted keys whose value differs between a saved config (``config.json``'s ``config``) and ``cfg``:
    ``{key: (old, new)}``; a key only one side has is ``(not set)`` on the other."""
    old = _flatten(saved)
    new = _flatten(json.loads(json.dumps(cfg.model_dump(mode="json", fallback=repr), default=repr)))
    return {k: (old.get(k, _ABSENT), new.get(k, _ABSENT)) for k in sorted(set(old) | set(new))
            if not _same_leaf(k, old.get(k, _ABSENT), new.get(k, _ABSENT))}


def describe(changes: dict[str, tuple[Any, Any]]) -> str:
    """``key: old -> new; ...``, as the errors and the resume message say it."""
    return "; ".join(f"{k}: {json.dumps(a, default=repr)} -> {json.dumps(b, default=repr)}" for k, (a, b) in changes.items())


def saved_run(cfg: TrainConfig, out: Path, world: int) -> Optional[dict[str, Any]]:
    """The ``config.json`` of the run in ``out`` after checking that ``cfg`` may resume it (see ``train``), with its
    ``length_changes``; None when there is none (checkpoints copied without it)."""
    path = out / "config.json"
    if not path.is_file():
        return None
    saved = json.loads(path.read_text())
    changes = {k: v for k, v in config_changes(saved.get("config", {}), cfg).items()
               if k.split(".", 1)[0] not in RESUME_FREE_KEYS}
    refused = {k: v for k, v in changes.items() if k not in RESUME_LENGTH_KEYS}
    if saved.get("processes", world) != world:
        refused["processes"] = (saved["processes"], world)
    if refused:
        raise ConfigError(f"cannot resume {out}: the config differs from the run's ({path}) in {len(refused)} key(s): "
                          f"{describe(refused)}. --resume goes on with the same config, or with a larger "
                          f"{' / '.join(RESUME_LENGTH_KEYS)}; choose another out_dir for a new run")
    saved["length_changes"] = {k: v for k, v in changes.items() if k in RESUME_LENGTH_KEYS}
    return saved


def check_length(saved: Optional[dict[str, Any]], out: Path, total_steps: int, steps_per_epoch: int) -> Optional[int]:
    """The saved run's length when ``cfg`` makes it longer; None when it is unchanged. A shorter run is refused."""
    if saved is None or "total_steps" not in saved:
        return None
    old_total, old_per_epoch = int(saved["total_steps"]), int(saved.get("steps_per_epoch", steps_per_epoch))
    if old_per_epoch != steps_per_epoch:
        raise ConfigError(f"cannot resume {out}: an epoch now has {steps_per_epoch} optimiser steps, the run had "
                          f"{old_per_epoch}")
    if total_steps < old_total:
        raise ConfigError(f"cannot resume {out}: it would shrink from {old_total} to {total_steps} optimiser steps "
                          f"({describe(saved['length_changes'])}); a resumed run can only be made longer")
    return old_total if total_steps > old_total else None


def reschedule(scheduler: torch.optim.lr_scheduler.LambdaLR, optimizer: torch.optim.Optimizer) -> None:
    """Sets the learning rates of the next step from the (new) schedule at the resumed step."""
    t = scheduler.last_epoch
    lrs = [base * f(t) for base, f in zip(scheduler.base_lrs, scheduler.lr_lambdas)]
    for g, lr in zip(optimizer.param_groups, lrs):
        g["lr"] = lr
    scheduler._last_lr = lrs
