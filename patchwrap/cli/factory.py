"""The model of ``predict`` and ``eval``: the ``--model module:factory`` it is built by, and the PatchWrapper its
options describe (adapter, checkpoint, constraints, planning and run options), every option checked first."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

import torch

from ..model.constraints import InputConstraints
from ..model.registry import get_adapter, import_object
from ..planning.options import PlanOptions
from ..wrapper import PatchWrapper
from .common import UNDISTORT_FOV_DEG, MissingInputError, UsageError

__all__ = ["load_factory", "build_wrapper"]


def load_factory(spec: str) -> Any:
    """Import ``module:factory`` and call it with no arguments; returns the model it builds.

    The current directory is put on the import path first (as ``python -m`` does), so ``--model mymod:build``
    finds ``./mymod.py``. A spec that does not name an importable callable raises ``UsageError``; errors of the
    factory itself propagate."""
    cwd = os.getcwd()
    if cwd not in sys.path and "" not in sys.path:
        sys.path.insert(0, cwd)
    try:
        factory = import_object(spec, "--model")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if not callable(factory):
        raise UsageError(f"--model: {spec!r} is not callable")
    return factory()


def build_wrapper(args: argparse.Namespace) -> PatchWrapper:
    """The PatchWrapper the arguments describe; every argument is checked (``UsageError``) before the model is built."""
    options = dict(method=args.method, patch_size=args.patch_size, num_patches=args.num_patches, focal=args.focal,
                   rows=args.rows, padding=args.padding, rotation=args.rotation, batch_size=args.batch_size,
                   device=args.device, max_patch_pixels=args.max_patch_pixels, invalid_depth=args.invalid_depth,
                   align=getattr(args, "align", "none"), depth_kind=getattr(args, "depth_kind", None),
                   down=getattr(args, "down", (0.0, 1.0, 0.0)),
                   undistort_fov=getattr(args, "undistort_fov", UNDISTORT_FOV_DEG))
    try:  # the options alone (the model's own constraints are checked when the wrapper is built)
        PlanOptions.create(method=args.method, patch_size=args.patch_size, num_patches=args.num_patches,
                           focal=args.focal, rows=args.rows, padding=args.padding, rotation=args.rotation)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.constraints is not None:
        try:
            options["constraints"] = InputConstraints.model_validate_json(args.constraints)
        except ValueError as exc:  # pydantic's ValidationError: bad JSON or a bad field
            raise UsageError(f"--constraints: {exc}") from None
    if args.adapter is not None:
        try:
            get_adapter(args.adapter)
        except ValueError as exc:
            raise UsageError(f"--adapter: {exc}") from None
    elif args.checkpoint is not None:
        raise UsageError("--checkpoint needs --adapter (the adapter knows the family's checkpoint layout)")
    if args.checkpoint is not None and not Path(args.checkpoint).is_file():
        raise MissingInputError(f"--checkpoint: no file {args.checkpoint}")
    model = load_factory(args.model)
    if isinstance(model, torch.nn.Module) and args.device:
        model = model.to(args.device)
    if args.adapter is None:
        return PatchWrapper(model, **options)
    wrapper = PatchWrapper.from_adapter(args.adapter, model, **options)
    if args.checkpoint is not None:
        # the wrapper plans from the adapter's current constraints: a checkpoint may carry its training focal
        try:
            report = wrapper.model.load_checkpoint(args.checkpoint, weights_only=not args.trust_pickle)
        except ValueError as exc:  # not a checkpoint, a damaged one, or one of another model
            raise UsageError(f"--checkpoint: {exc}") from None
        print(report)
    return wrapper
