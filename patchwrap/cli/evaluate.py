"""``patchwrap eval``: full / crop / warp / undistort of one model on a data set, through ``patchwrap.evals``
(imported when the command runs: the core never imports it)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Optional

from ..data.manifest import ManifestError, read_manifest
from .common import MissingInputError, UsageError, plural
from .factory import build_wrapper

__all__ = ["EVAL_METHODS", "eval_command", "run_eval"]


#: the methods ``--methods`` may list
EVAL_METHODS = ("full", "crop", "warp", "undistort")


def eval_command(args: argparse.Namespace) -> int:
    """``patchwrap eval``: score the methods on the data set, print the report and what was written."""
    summary = run_eval(args)
    print(summary["report"])
    print(f"{plural(summary['images'], 'image')} in {summary['seconds']:.1f} s; wrote {args.out}/report.md, "
          "summary.json, per_image.csv, per_image.jsonl, figure_*.png")
    return 0


def run_eval(args: argparse.Namespace) -> dict:
    """One wrapper per method, all checked before any runs, scored by ``patchwrap.evals.evaluate``; its summary."""
    from patchwrap.evals.datasets import ManifestDataset
    from patchwrap.evals.evaluate import RunMismatchError, evaluate

    text = args.methods
    if text is not None:
        methods = [m.strip() for m in text.split(",") if m.strip()]
        bad = [m for m in methods if m not in EVAL_METHODS]
        if not methods or bad:
            raise UsageError(f"--methods must list {', '.join(EVAL_METHODS[:-1])} and/or {EVAL_METHODS[-1]}, "
                             f"got {text!r}")
    try:
        dataset = ManifestDataset(args.data)
    except FileNotFoundError as exc:
        raise MissingInputError(str(exc)) from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if text is None:
        methods = ["full", "undistort", "warp"] if _has_other_cameras(args.data) else ["full", "crop", "warp"]
    checkpoints = _checkpoints(args.checkpoint, methods)
    wrappers = {}
    for m in methods:
        ns = argparse.Namespace(**vars(args))
        # padding None: 0 for pinhole images, the field-of-view padding for the others (the core decides)
        ns.method, ns.rows, ns.padding, ns.rotation = m, 1, None, "upright"
        ns.checkpoint = checkpoints[m]
        if m == "full":
            ns.patch_size = ns.num_patches = ns.focal = None
        elif m == "crop":
            ns.focal = None
        wrappers[m] = build_wrapper(ns)
    # what the wrapper objects do not show: how the model was made and which weights it loaded
    extra = {"model_factory": args.model, "adapter": args.adapter,
             "checkpoints": {m: _file_stamp(checkpoints[m]) for m in methods}}
    try:
        return evaluate(wrappers, dataset, args.out, min_depth=args.min_depth, max_depth=args.max_depth,
                        crop=args.crop, figures=args.figures, force=args.force, fingerprint_extra=extra)
    except RunMismatchError as exc:
        raise UsageError(str(exc)) from None


def _checkpoints(text: Optional[str], methods: Sequence[str]) -> dict[str, Optional[Path]]:
    """``--checkpoint``: one file for every method, or ``method=FILE,...`` (a model trained per method)."""
    if text is None or "=" not in text:
        return {m: None if text is None else Path(text) for m in methods}
    out: dict[str, Optional[Path]] = {m: None for m in methods}
    for part in text.split(","):
        method, _, path = part.partition("=")
        if method.strip() not in methods or not path.strip():
            raise UsageError(f"--checkpoint must be FILE or method=FILE,... with methods among {', '.join(methods)}, "
                             f"got {part!r}")
        out[method.strip()] = Path(path.strip())
    return out


def _file_stamp(path: Optional[Path]) -> Optional[dict[str, Any]]:
    """A checkpoint file as the run fingerprint sees it: resolved path, size and modification time."""
    if path is None:
        return None
    st = path.stat()
    return {"path": str(path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _has_other_cameras(data: Path) -> bool:
    """Whether a data set's manifest holds a camera that is not pinhole (what ``--methods`` defaults on)."""
    path = Path(data)
    try:
        manifest, _ = read_manifest(path / "manifest.json" if path.is_dir() else path)
    except (ManifestError, OSError):  # the data set has read it already: a reader of its own may know more
        return False
    return any(e.camera_model != "pinhole" for e in manifest)
