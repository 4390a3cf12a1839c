"""The ``patchwrap`` command: ``patchwrap predict`` runs a depth model patch by patch on an image."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from .camera import Intrinsics
from .constraints import InputConstraints
from .io import colorize_depth, write_depth_png, write_image, write_json, write_npy
from .wrapper import PatchWrapper

__all__ = ["main", "load_factory"]

DEMO_SIZE = (375, 1242)
DEMO_HFOV_DEG = 100.0


def load_factory(spec: str) -> Any:
    """Import ``module:factory`` and call it with no arguments; returns the model it builds."""
    if ":" not in spec:
        raise ValueError(f"--model must be 'module:factory' (e.g. patchwrap.synthetic:distance_oracle), got {spec!r}")
    module_name, attr = spec.split(":", 1)
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"--model: cannot import module {module_name!r}: {exc}") from None
    factory = module
    for part in attr.split("."):
        if not hasattr(factory, part):
            raise ValueError(f"--model: {module_name!r} has no attribute {attr!r}")
        factory = getattr(factory, part)
    if not callable(factory):
        raise ValueError(f"--model: {spec!r} is not callable")
    return factory()


def _parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().replace(",", "x").split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW, e.g. 300x450, got {text!r}") from None
    return h, w


def _parse_K(text: str) -> np.ndarray:
    path = Path(text)
    if path.suffix == ".json" and path.exists():
        data = json.loads(path.read_text())
        if isinstance(data, list):
            data = data[0]
        return Intrinsics.from_matrix(np.asarray(data["K"] if isinstance(data, dict) else data)).numpy()
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--K must be fx,fy,cx,cy or a JSON file with 'K', got {text!r}") from None
    if len(values) == 4:
        return Intrinsics(*values).numpy()
    if len(values) == 9:
        return Intrinsics.from_matrix(np.reshape(values, (3, 3))).numpy()
    raise argparse.ArgumentTypeError(f"--K must hold 4 values fx,fy,cx,cy or 9 (row-major 3x3), got {len(values)}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="patchwrap", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("predict", help="predict metric depth of an image patch by patch")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", type=Path, help="RGB image file (PNG/JPEG)")
    src.add_argument("--demo", action="store_true",
                     help=f"use a generated {DEMO_SIZE[0]}x{DEMO_SIZE[1]}, {DEMO_HFOV_DEG:.0f}-degree analytic scene "
                          "with exact depth (see patchwrap.synthetic)")
    p.add_argument("--K", type=_parse_K, help="intrinsics: fx,fy,cx,cy, 9 values, or a JSON file with 'K'")
    p.add_argument("--model", required=True, help="model factory as module:factory (called with no arguments)")
    p.add_argument("--constraints", type=str, default=None,
                   help="InputConstraints as JSON, e.g. '{\"stride\": 32, \"render_focal\": 715}'")
    p.add_argument("--method", choices=["warp", "crop", "full"], default="warp")
    p.add_argument("--patch-size", type=_parse_size, default=None, help="HxW")
    p.add_argument("--num-patches", type=int, default=None)
    p.add_argument("--focal", type=float, default=None, help="patch focal f' (warp only)")
    p.add_argument("--rows", type=int, default=1)
    p.add_argument("--padding", type=float, default=0.0)
    p.add_argument("--rotation", choices=["upright", "paper"], default="upright")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--device", default=None)
    p.add_argument("--out", type=Path, default=Path("outputs/predict"), help="output folder")
    return parser


def _constraints(model: Any, text: Optional[str]) -> Optional[InputConstraints]:
    if text is not None:
        return InputConstraints.model_validate_json(text)
    found = getattr(model, "constraints", None)
    return found if isinstance(found, InputConstraints) else None


def run_predict(args: argparse.Namespace) -> dict:
    model = load_factory(args.model)
    if isinstance(model, torch.nn.Module) and args.device:
        model = model.to(args.device)
    truth = None
    if args.demo:
        from .synthetic import demo_camera, render_scene

        K = args.K if args.K is not None else demo_camera(DEMO_SIZE, DEMO_HFOV_DEG)
        image_t, truth = render_scene(DEMO_SIZE, K)
        image: Any = image_t
        rgb_preview = (image_t.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    else:
        import cv2

        if args.K is None:
            raise ValueError("--K is required with --image (fx,fy,cx,cy or a JSON file with 'K')")
        K = args.K
        bgr = cv2.imread(str(args.image), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"--image: cannot read {args.image}")
        image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        rgb_preview = image
    wrapper = PatchWrapper(
        model, constraints=_constraints(model, args.constraints), method=args.method, patch_size=args.patch_size,
        num_patches=args.num_patches, focal=args.focal, rows=args.rows, padding=args.padding,
        rotation=args.rotation, batch_size=args.batch_size, device=args.device,
    )
    t0 = time.perf_counter()
    layout = wrapper.plan(tuple(rgb_preview.shape[:2]), K)
    t1 = time.perf_counter()
    pred = wrapper.predict(image, K)
    t2 = time.perf_counter()
    depth = np.asarray(pred.depth.cpu() if torch.is_tensor(pred.depth) else pred.depth)
    valid = np.asarray(pred.valid.cpu() if torch.is_tensor(pred.valid) else pred.valid)
    out = args.out
    summary = {
        "layout": layout.describe(),
        "patch_centers": [list(p.center) for p in layout.patches],
        "valid_fraction": float(valid.mean()),
        "plan_seconds": round(t1 - t0, 4),
        "predict_seconds": round(t2 - t1, 4),
        "K": np.asarray(K).tolist(),
    }
    if truth is not None:
        z = truth.numpy()
        rel = np.abs(depth[valid] - z[valid]) / z[valid]
        summary["abs_rel_vs_exact_depth"] = {"median": float(np.median(rel)), "p99": float(np.percentile(rel, 99))}
        write_image(out / "image.png", rgb_preview)
    write_npy(out / "depth.npy", depth.astype(np.float32))
    write_depth_png(out / "depth.png", depth)
    write_image(out / "depth_color.png", colorize_depth(depth, valid))
    write_json(out / "summary.json", summary)
    return summary


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        summary = run_predict(args)
    except (ValueError, TypeError) as exc:
        print(f"patchwrap: error: {exc}", file=sys.stderr)
        return 2
    print(summary["layout"])
    print(f"valid pixels {100 * summary['valid_fraction']:.1f}%, predict {summary['predict_seconds']:.2f} s")
    if "abs_rel_vs_exact_depth" in summary:
        e = summary["abs_rel_vs_exact_depth"]
        print(f"relative error vs the scene's exact depth: median {e['median']:.2e}, p99 {e['p99']:.2e}")
    print(f"wrote {args.out}/depth.png (uint16, metres x 256), depth.npy, depth_color.png, summary.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
