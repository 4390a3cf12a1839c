"""``patchwrap adapters``: the registered adapters (built-in and plugins) and their default constraints."""

from __future__ import annotations

import argparse

import torch

from ..model.constraints import InputConstraints
from ..model.registry import get_adapter, list_adapters, plugin_errors

__all__ = ["adapters_command", "list_adapter_rows"]


def adapters_command(args: argparse.Namespace) -> int:
    """``patchwrap adapters``: each adapter's name and first docstring line, and its constraints below."""
    for name, doc, constraints in list_adapter_rows():
        print(f"{name:<20} {doc}\n{'':<20} constraints: {constraints}")
    return 0


def list_adapter_rows() -> list[tuple[str, str, str]]:
    """(name, first docstring line, default constraints) of every registered adapter."""
    rows = []
    for name in list_adapters():
        cls = get_adapter(name)
        doc = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""
        try:
            constraints = cls(torch.nn.Identity()).constraints
            text = ", ".join(f"{k}={v}" for k, v in constraints.model_dump().items()
                             if v != InputConstraints.model_fields[k].default)
        except Exception:  # an adapter may need its family's real model to report them
            text = "(depend on the model)"
        rows.append((name, doc, text or "none"))
    for name, error in plugin_errors().items():
        rows.append((name, f"FAILED TO LOAD: {error}", ""))
    return rows
