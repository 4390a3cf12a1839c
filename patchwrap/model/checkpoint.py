"""Checkpoints from local files only: .pth / .pt / .ckpt (torch) and .safetensors.

The families wrap their weights differently (``model_state_dict``, ``model``, ``state_dict``) and
multi-GPU training prefixes every key with ``module.``; both are undone here. Loading is strict by
default and reports missing, unexpected and shape-mismatched keys in words (Metric3D's upstream
loader passes strict=False and hides them).
"""

from __future__ import annotations

import os
import pickle
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

__all__ = ["CheckpointReport", "read_state_dict", "load_into", "looks_like_hub_name", "CHECKPOINT_SUFFIXES"]

CHECKPOINT_SUFFIXES = (".pth", ".pt", ".ckpt", ".bin", ".safetensors")
_URL = re.compile(r"^[a-z][a-z0-9+.-]*://", re.IGNORECASE)
_HUB_NAME = re.compile(r"^[\w.-]+/[\w.-]+$")


def looks_like_hub_name(text: str, suffixes: Sequence[str] = ()) -> bool:
    """Whether a path that does not exist reads like a URL or a hub name (``owner/name``), not a local file.

    Nothing is ever downloaded: callers use this to say so instead of "no such file". A name ending in
    one of ``suffixes`` (a checkpoint file name) is taken for a local path.
    """
    return bool(_URL.match(text)) or (bool(_HUB_NAME.match(text)) and not text.endswith(tuple(suffixes)))


@dataclass
class CheckpointReport:
    """What a checkpoint did not match: keys the model wanted but did not get, keys it did not want,
    and keys whose shapes differ (key, checkpoint shape, model shape)."""

    path: str
    loaded: int = 0
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, tuple, tuple]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def __str__(self) -> str:
        lines = [f"checkpoint {self.path}: {self.loaded} tensors loaded"]
        for title, items in (("missing from the checkpoint", self.missing),
                             ("unexpected in the checkpoint", self.unexpected)):
            if items:
                lines.append(f"  {len(items)} {title}: {_head(items)}")
        if self.mismatched:
            shown = ", ".join(f"{k} {tuple(a)} vs model {tuple(b)}" for k, a, b in self.mismatched[:6])
            more = f" and {len(self.mismatched) - 6} more" if len(self.mismatched) > 6 else ""
            lines.append(f"  {len(self.mismatched)} with another shape: {shown}{more}")
        return "\n".join(lines)


def _head(items: Sequence[str], n: int = 8) -> str:
    return ", ".join(items[:n]) + (f" and {len(items) - n} more" if len(items) > n else "")


def _local_path(path: Any) -> Path:
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"checkpoint must be a path to a local file, got {type(path).__name__}")
    p = Path(path)
    if not p.is_file():
        text = str(path)
        if looks_like_hub_name(text, CHECKPOINT_SUFFIXES):
            raise ValueError(f"checkpoint {str(path)!r} looks like a hub name or URL; nothing is downloaded here: "
                             "pass a local file (.pth, .pt, .ckpt, .safetensors)")
        raise ValueError(f"checkpoint file {str(path)!r} does not exist")
    return p


def read_state_dict(path: Any, *, wrappers: Sequence[str] = ("model_state_dict", "state_dict", "model"),
                    strip_prefixes: Sequence[str] = ("module.",), weights_only: bool = True) -> dict[str, torch.Tensor]:
    """The tensors of a local checkpoint file, unwrapped from ``wrappers`` keys, prefixes stripped.

    ``weights_only=True`` (the default) refuses pickled objects other than tensors and plain
    containers; pass False only for a file you trust.
    """
    p = _local_path(path)
    _check_format(p)
    if p.suffix == ".safetensors":
        try:
            state: Any = _read_safetensors(p)
        except Exception as exc:
            raise ValueError(f"cannot read checkpoint {p}: a damaged or truncated .safetensors file ({exc})") from None
    else:
        try:
            state = torch.load(p, map_location="cpu", weights_only=weights_only)
        except Exception as exc:
            refused = weights_only and isinstance(exc, pickle.UnpicklingError) and "weights_only" in str(exc)
            hint = (" (it holds pickled objects other than tensors: from Python, pass weights_only=False to "
                    "read_state_dict or load_checkpoint (patchwrap predict / eval: --trust-pickle) "
                    "if you trust the file)") if refused else ""
            if not refused:
                first = str(exc).split(". ")[0].strip() or type(exc).__name__
                raise ValueError(f"cannot read checkpoint {p}: a damaged or truncated torch file ({first})") from None
            raise ValueError(f"cannot read checkpoint {p}: {exc}{hint}") from None
    for key in wrappers:
        if isinstance(state, Mapping) and key in state and isinstance(state[key], Mapping):
            state = state[key]
            break
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"checkpoint {p} holds no state dict of tensors (looked under {', '.join(wrappers)})")
    out = {}
    for k, v in state.items():
        for prefix in strip_prefixes:
            if k.startswith(prefix):
                k = k[len(prefix):]
                break
        out[k] = v
    return out


def _not_a_checkpoint(p: Path, why: str) -> ValueError:
    return ValueError(f"not a checkpoint (.pth/.safetensors) file: {p} ({why})")


def _check_format(p: Path) -> None:
    """Refuse, in words, a file that is neither a torch checkpoint (a zip archive, or a legacy pickle) nor a
    .safetensors file (an 8-byte header length, then a JSON header), whatever its suffix says."""
    size = p.stat().st_size
    if size == 0:
        raise _not_a_checkpoint(p, "the file is empty")
    with open(p, "rb") as fh:
        head = fh.read(9)
    if p.suffix == ".safetensors":
        n = int.from_bytes(head[:8], "little") if len(head) >= 8 else 0
        if len(head) < 9 or head[8:9] != b"{":
            raise _not_a_checkpoint(p, "no safetensors header")
        if 8 + n > size:
            raise _not_a_checkpoint(p, f"truncated: its header claims {n} bytes of a {size}-byte file")
        return
    if head[:4] == b"PK\x03\x04" or head[:1] == b"\x80":
        return  # a zip archive (torch.save since 1.6) or a pickle (protocol 2+, the legacy format)
    if len(head) >= 9 and head[8:9] == b"{":
        raise _not_a_checkpoint(p, "it reads like a .safetensors file: rename it to end in .safetensors")
    raise _not_a_checkpoint(p, "neither a torch zip archive nor a pickle")


def _read_safetensors(p: Path) -> dict[str, torch.Tensor]:
    """Tensors of a .safetensors file, with the names ``safetensors.torch.save_model`` folded into one.

    ``save_model`` keeps one name per shared storage (a module registered twice, e.g. a norm that is also
    ``downsample.1``) and records each dropped name in the metadata as ``dropped -> kept``; they are
    restored here so that a strict load of that model sees every key.
    """
    from safetensors import safe_open
    from safetensors.torch import load_file

    state = load_file(str(p), device="cpu")
    with safe_open(str(p), framework="pt") as f:
        metadata = f.metadata() or {}
    for dropped, kept in metadata.items():
        if dropped not in state and kept in state:
            state[dropped] = state[kept]
    return state


def load_into(module: torch.nn.Module, path: Any, *, strict: bool = True, **read_options: Any) -> CheckpointReport:
    """Load a local checkpoint into ``module``; strict raises ValueError with the report on any mismatch."""
    state = read_state_dict(path, **read_options)
    own = module.state_dict()
    report = CheckpointReport(str(path))
    report.missing = sorted(k for k in own if k not in state)
    report.unexpected = sorted(k for k in state if k not in own)
    report.mismatched = sorted((k, tuple(state[k].shape), tuple(own[k].shape))
                               for k in state if k in own and state[k].shape != own[k].shape)
    if strict and not report.ok:
        raise ValueError(f"checkpoint does not match the model (strict=True):\n{report}")
    usable = {k: v for k, v in state.items() if k in own and v.shape == own[k].shape}
    module.load_state_dict(usable, strict=False)
    report.loaded = len(usable)
    return report
