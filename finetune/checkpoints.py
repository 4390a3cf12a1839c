"""A run's files of weights and training state.

``checkpoints/step_XXXXXXXX/`` holds ``model.safetensors`` (the family model's own state dict) and
``training_state.pt`` (optimiser, schedule, loss scaler, RNG states, progress). A folder is written
under a temporary name and renamed when complete, so a kill at any moment leaves the last good one.
"""

from __future__ import annotations

import os
import random
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional, Union

import numpy as np
import torch
from torch import nn

from patchwrap.data.io import atomic_write

if TYPE_CHECKING:
    from .run import Optimisation

__all__ = ["latest_checkpoint", "save_weights", "rng_state", "save_checkpoint", "load_checkpoint"]


def latest_checkpoint(out_dir: Union[str, Path]) -> Optional[Path]:
    """The newest complete checkpoint folder of a run, or None."""
    root = Path(out_dir) / "checkpoints"
    if not root.is_dir():
        return None
    done = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("step_")
                  and (p / "model.safetensors").is_file() and (p / "training_state.pt").is_file())
    return done[-1] if done else None


def save_weights(path: Path, model: nn.Module, metadata: dict[str, str]) -> None:
    """``model``'s state dict as a safetensors file, written atomically."""
    from safetensors.torch import save_model

    atomic_write(path, lambda tmp: save_model(model, tmp, metadata=metadata))


def rng_state() -> dict[str, Any]:
    """The torch, numpy, Python and CUDA random states, in a form ``torch.load(weights_only=True)`` reads."""
    np_state = np.random.get_state()
    return {"torch": torch.get_rng_state(), "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)),
                                                        int(np_state[2]), int(np_state[3]), float(np_state[4])],
            "python": random.getstate(), "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(out_dir: Path, step: int, model: nn.Module, state: dict[str, Any], metadata: dict[str, str],
                    keep: int) -> Path:
    """Writes ``checkpoints/step_<step>`` (weights and ``state``) and keeps the newest ``keep`` folders."""
    root = out_dir / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step_{step:08d}"
    tmp = root / f".tmp-{final.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    from safetensors.torch import save_model

    save_model(model, str(tmp / "model.safetensors"), metadata=metadata)
    torch.save(state, tmp / "training_state.pt")
    for f in tmp.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    done = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("step_"))
    for old in done[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    for stale in root.glob(".tmp-*"):
        if stale != tmp:
            shutil.rmtree(stale, ignore_errors=True)
    return final


def load_checkpoint(folder: Path, model: nn.Module, optimisation: Optimisation, device: torch.device) -> dict[str, Any]:
    """Loads a checkpoint's weights into ``model``, its optimiser, schedule and loss scaler into ``optimisation``
    and its RNG states; returns its progress (``Progress.as_dict``'s form)."""
    from safetensors.torch import load_model

    load_model(model, str(folder / "model.safetensors"), device=str(device))
    saved = torch.load(folder / "training_state.pt", map_location="cpu", weights_only=True)
    optimisation.load_state_dict(saved)
    _set_rng_state(saved["rng"])
    return saved["progress"]
