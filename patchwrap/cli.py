"""The ``patchwrap`` command.

``patchwrap predict IMAGE... --model module:factory [--adapter NAME] (--K ... | --calib FILE)`` runs a
depth model patch by patch on images or folders of images; ``patchwrap predict --demo`` on a
generated scene with exact depth; ``patchwrap eval DATA`` compares full / crop / warp on a data set;
``patchwrap demo`` runs the bundled street-world model; ``patchwrap finetune CONFIG.yaml [--resume]``
fine-tunes a model on warped patches; ``patchwrap adapters`` lists the registered adapters.

Errors in the command's own arguments (``UsageError``: a bad ``--K`` or ``--calib`` file, a missing or
unreadable image, a ``--model`` that does not import, bad ``--methods`` / ``--checkpoint`` / ``--constraints``,
an ``--out`` holding another evaluation, a fine-tuning config error) print ``patchwrap: error: ...`` and
exit with status 2; any other exception (a model's own error, a library bug) propagates with its traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from .camera import Intrinsics, read_kitti_calibration
from .constraints import InputConstraints
from .io import colorize_depth, draw_layout, write_depth_png, write_image, write_json, write_npy
from .validation import check_layout_options
from .wrapper import PatchWrapper

__all__ = ["main", "load_factory", "read_calibration", "UsageError", "MissingInputError"]

DEMO_SIZE = (375, 1242)
DEMO_HFOV_DEG = 100.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class UsageError(ValueError):
    """An argument of the command that cannot be used: ``main`` reports it as ``patchwrap: error: ...``
    and returns 2, without a traceback. Nothing else is turned into an exit status."""


class MissingInputError(UsageError, FileNotFoundError):
    """An input image or folder (or data set) named on the command line does not exist."""


def load_factory(spec: str) -> Any:
    """Import ``module:factory`` and call it with no arguments; returns the model it builds.

    A spec that does not name an importable callable raises ``UsageError``; errors of the factory itself
    propagate."""
    from .registry import import_object

    try:
        factory = import_object(spec, "--model")
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if not callable(factory):
        raise UsageError(f"--model: {spec!r} is not callable")
    return factory()


def _parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().replace(",", "x").split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW, e.g. 300x450, got {text!r}") from None
    return h, w


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _parse_device(text: str) -> str:
    try:
        torch.device(text)
    except (RuntimeError, ValueError):
        raise argparse.ArgumentTypeError(f"not a torch device (cpu, cuda, cuda:1, mps, ...): {text!r}") from None
    return text


def _parse_K(text: str) -> np.ndarray:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--K must be fx,fy,cx,cy or 9 values of a 3x3 matrix, got {text!r}") from None
    try:
        if len(values) == 4:
            return Intrinsics(*values).numpy()
        if len(values) == 9:
            return Intrinsics.from_matrix(np.reshape(values, (3, 3))).numpy()
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--K: {exc}") from None
    raise argparse.ArgumentTypeError(f"--K must hold 4 values fx,fy,cx,cy or 9 (row-major 3x3), got {len(values)}")


def read_calibration(path: Path, camera: str = "02") -> np.ndarray:
    """K from a ``--calib`` file: KITTI ``calib_cam_to_cam.txt`` (``P_rect_02``) or KITTI object calibration
    (``P2:``) through ``patchwrap.camera.read_kitti_calibration``, or JSON with ``"K"`` (a data manifest's
    first entry). Any problem with the file raises ``UsageError``."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"--calib: no file {path}")
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(path.read_text())
            data = data[0] if isinstance(data, list) else data
            return Intrinsics.from_matrix(np.asarray(data["K"] if isinstance(data, dict) else data)).numpy()
        except (ValueError, TypeError, KeyError, IndexError) as exc:
            raise UsageError(f"--calib: {path} is not JSON with a 3x3 'K' ({type(exc).__name__}: {exc})") from None
    try:
        return read_kitti_calibration(path, camera)
    except ValueError as exc:
        raise UsageError(f"--calib: {exc}, and is not JSON with 'K'") from None


def _image_files(inputs: Sequence[Path]) -> list[Path]:
    files: list[Path] = []
    for item in inputs:
        if item.is_dir():
            files += sorted(p for p in item.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        elif item.is_file():
            files.append(item)
        else:
            raise MissingInputError(f"no image or folder {item}")
    if not files:
        raise MissingInputError(f"no images found in {', '.join(map(str, inputs))}")
    return files


def _read_rgb(path: Path) -> np.ndarray:
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise UsageError(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="patchwrap", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("predict", help="predict metric depth of images patch by patch")
    p.add_argument("images", nargs="*", type=Path, help="image files or folders of images")
    p.add_argument("--demo", action="store_true",
                   help=f"use a generated {DEMO_SIZE[0]}x{DEMO_SIZE[1]}, {DEMO_HFOV_DEG:.0f}-degree analytic scene "
                        "with exact depth (see patchwrap.synthetic)")
    p.add_argument("--model", required=True, help="model factory as module:factory (called with no arguments)")
    p.add_argument("--adapter", default=None, help="registered adapter name (see `patchwrap adapters`)")
    p.add_argument("--checkpoint", type=Path, default=None, help="local checkpoint file loaded by the adapter")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--K", type=_parse_K, help="intrinsics: fx,fy,cx,cy, or 9 values of the 3x3 matrix")
    cam.add_argument("--calib", type=Path, help="KITTI calibration file (P_rect_02 / P2) or JSON with 'K'")
    p.add_argument("--constraints", type=str, default=None,
                   help="InputConstraints as JSON, e.g. '{\"stride\": 32, \"render_focal\": 715}'")
    p.add_argument("--method", choices=["warp", "crop", "full"], default="warp")
    p.add_argument("--patch-size", type=_parse_size, default=None, help="HxW")
    p.add_argument("--num-patches", type=_positive_int, default=None)
    p.add_argument("--focal", type=float, default=None, help="patch focal f' (warp only)")
    p.add_argument("--rows", type=_positive_int, default=1)
    p.add_argument("--padding", type=float, default=0.0)
    p.add_argument("--rotation", choices=["upright", "paper"], default="upright")
    p.add_argument("--batch-size", type=_positive_int, default=16)
    p.add_argument("--device", type=_parse_device, default=None)
    p.add_argument("--out", type=Path, default=Path("outputs/predict"), help="output folder")
    sub.add_parser("adapters", help="list the registered adapters and their default constraints")
    dm = sub.add_parser("demo", help="the bundled street-world model on an unseen 120-degree world frame: "
                                     "full vs crop vs warp, metrics and a figure")
    dm.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder")
    dm.add_argument("--frame", type=int, default=0, help="which held-out world frame (0, 1, ...)")
    t = sub.add_parser("finetune", help="fine-tune a depth model on warped patches (a YAML or JSON config; "
                                        "under torchrun: DDP)")
    t.add_argument("config", type=Path, help="config file (see patchwrap.finetune.config and the README)")
    t.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in the config's out_dir")
    e = sub.add_parser("eval", help="score full / crop / warp of one model on a data set (a manifest.json folder)")
    e.add_argument("data", type=Path, help="folder with manifest.json (or the file itself)")
    e.add_argument("--model", required=True, help="model factory as module:factory")
    e.add_argument("--adapter", default=None)
    e.add_argument("--checkpoint", default=None,
                   help="local checkpoint for every method, or method=FILE,... (e.g. full=a.safetensors,warp=b.safetensors)")
    e.add_argument("--constraints", type=str, default=None)
    e.add_argument("--methods", default="full,crop,warp", help="comma-separated methods to compare")
    e.add_argument("--patch-size", type=_parse_size, default=None, help="HxW for crop and warp")
    e.add_argument("--num-patches", type=_positive_int, default=None)
    e.add_argument("--focal", type=float, default=None, help="patch focal f' for warp")
    e.add_argument("--crop", choices=["garg", "eigen", "nyu_eigen", "kb"], default=None, help="evaluation crop")
    e.add_argument("--min-depth", type=float, default=1e-3)
    e.add_argument("--max-depth", type=float, default=80.0)
    e.add_argument("--figures", type=int, default=2, help="images that get a qualitative figure")
    e.add_argument("--batch-size", type=_positive_int, default=16)
    e.add_argument("--device", type=_parse_device, default=None)
    e.add_argument("--out", type=Path, default=Path("outputs/eval"))
    e.add_argument("--force", action="store_true",
                   help="discard the results already in --out (of another model, checkpoint, method set, data or "
                        "options: see its run.json) and evaluate afresh")
    return parser


def _file_stamp(path: Optional[Path]) -> Optional[dict[str, Any]]:
    """A checkpoint file as the run fingerprint sees it: resolved path, size and modification time."""
    if path is None:
        return None
    st = path.stat()
    return {"path": str(path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def run_eval(args: argparse.Namespace) -> dict:
    from patchwrap.evals.datasets import ManifestDataset
    from patchwrap.evals.evaluate import RunMismatchError, evaluate

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in ("full", "crop", "warp")]
    if not methods or bad:
        raise UsageError(f"--methods must list full, crop and/or warp, got {args.methods!r}")
    checkpoints = _checkpoints(args.checkpoint, methods)
    try:
        dataset = ManifestDataset(args.data)
    except FileNotFoundError as exc:
        raise MissingInputError(str(exc)) from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    wrappers = {}
    for m in methods:
        ns = argparse.Namespace(**vars(args))
        ns.method, ns.rows, ns.padding, ns.rotation = m, 1, 0.0, "upright"
        ns.checkpoint = checkpoints[m]
        if m == "full":
            ns.patch_size = ns.num_patches = ns.focal = None
        elif m == "crop":
            ns.focal = None
        wrappers[m] = _wrapper(ns)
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


def _wrapper(args: argparse.Namespace) -> PatchWrapper:
    """The PatchWrapper the arguments describe; every argument is checked (``UsageError``) before the model is built."""
    from .registry import get_adapter

    options = dict(method=args.method, patch_size=args.patch_size, num_patches=args.num_patches, focal=args.focal,
                   rows=args.rows, padding=args.padding, rotation=args.rotation, batch_size=args.batch_size,
                   device=args.device)
    try:  # the options alone (the model's own constraints are checked when the wrapper is built)
        check_layout_options(method=args.method, patch_size=args.patch_size, num_patches=args.num_patches,
                             focal=args.focal, rows=args.rows, padding=args.padding, rotation=args.rotation,
                             constraints=InputConstraints())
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
        print(wrapper.model.load_checkpoint(args.checkpoint))
    return wrapper


def _save(out: Path, stem: str, rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray, layout) -> int:
    write_npy(out / f"{stem}_depth.npy", depth.astype(np.float32))
    clipped = write_depth_png(out / f"{stem}_depth.png", depth)
    color = colorize_depth(depth, valid)
    blend = np.where(valid[..., None], color, (rgb * 0.5).astype(np.uint8))
    write_image(out / f"{stem}_color.png", draw_layout(blend, [p.footprint() for p in layout.patches]))
    return clipped


def _read_jobs(files: Sequence[Path]) -> Iterator[tuple[str, np.ndarray, np.ndarray, None]]:
    """One image at a time, read when its turn comes: a folder is never held in memory whole."""
    for f in files:
        rgb = _read_rgb(f)
        yield f.stem, rgb, rgb, None


def run_predict(args: argparse.Namespace) -> dict:
    if args.demo == bool(args.images):
        raise UsageError("give image files or folders, or --demo (not both)")
    if args.demo:
        from .synthetic import demo_camera, render_scene

        wrapper = _wrapper(args)
        K = args.K if args.K is not None else demo_camera(DEMO_SIZE, DEMO_HFOV_DEG)
        image_t, truth = render_scene(DEMO_SIZE, K)
        rgb = (image_t.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        jobs: Iterable[tuple[str, Any, np.ndarray, Optional[np.ndarray]]] = [("demo", image_t, rgb, truth.numpy())]
        total = 1
        write_image(args.out / "demo_image.png", rgb)
    else:
        if args.K is None and args.calib is None:
            raise UsageError("give the camera: --K fx,fy,cx,cy or --calib FILE")
        K = args.K if args.K is not None else read_calibration(args.calib)
        files = _image_files(args.images)
        wrapper = _wrapper(args)
        jobs, total = _read_jobs(files), len(files)
    from tqdm import tqdm

    results = []
    for stem, image, rgb, truth in tqdm(jobs, total=total, desc="predict", unit="image", disable=total < 2):
        t0 = time.perf_counter()
        pred = wrapper.predict(image, K)
        seconds = time.perf_counter() - t0
        depth = np.asarray(pred.depth.cpu() if torch.is_tensor(pred.depth) else pred.depth)
        valid = np.asarray(pred.valid.cpu() if torch.is_tensor(pred.valid) else pred.valid)
        clipped = _save(args.out, stem, rgb, depth, valid, pred.layout)
        entry = {"image": stem, "layout": pred.layout.describe(), "valid_fraction": float(valid.mean()),
                 "predict_seconds": round(seconds, 4), "clipped_above_255.99m": clipped,
                 "patch_centers": [list(p.center) for p in pred.layout.patches]}
        if truth is not None:
            rel = np.abs(depth[valid] - truth[valid]) / truth[valid]
            entry["abs_rel_vs_exact_depth"] = {"median": float(np.median(rel)), "p99": float(np.percentile(rel, 99))}
        results.append(entry)
    summary = {"K": np.asarray(K).tolist(), "adapter": args.adapter, "method": args.method, "images": results}
    write_json(args.out / "summary.json", summary)
    return summary


def list_adapter_rows() -> list[tuple[str, str, str]]:
    """(name, first docstring line, default constraints) of every registered adapter."""
    from .registry import get_adapter, list_adapters, plugin_errors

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


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the command; returns its exit status: 0, or 2 for an argument the command cannot use (argparse's
    own errors and ``UsageError``, reported on stderr). Every other exception propagates."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse reported a bad argument (status 2) or printed --help (0)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    try:
        if args.command == "adapters":
            for name, doc, constraints in list_adapter_rows():
                print(f"{name:<20} {doc}\n{'':<20} constraints: {constraints}")
            return 0
        if args.command == "demo":
            from patchwrap.evals.demo import run_demo

            summary = run_demo(args.out, seed_index=args.frame)
            print(summary["report"])
            print(f"frame {summary['frame']} in {summary['seconds']:.1f} s; wrote {args.out}/report.md, summary.json, "
                  "per_image.csv, figure_000.png")
            return 0
        if args.command == "finetune":
            from patchwrap.finetune import ConfigError, train

            try:
                weights = train(args.config, resume=args.resume)
            except ConfigError as exc:  # the config file is this command's argument
                raise UsageError(str(exc)) from None
            print(f"fine-tuned weights: {weights}")
            return 0
        if args.command == "eval":
            summary = run_eval(args)
            print(summary["report"])
            print(f"{summary['images']} images in {summary['seconds']:.1f} s; wrote {args.out}/report.md, summary.json, "
                  "per_image.csv, per_image.jsonl, figure_*.png")
            return 0
        summary = run_predict(args)
    except UsageError as exc:
        print(f"patchwrap: error: {exc}", file=sys.stderr)
        return 2
    for entry in summary["images"]:
        print(f"{entry['image']}: {entry['layout']}; valid {100 * entry['valid_fraction']:.1f}%, "
              f"predict {entry['predict_seconds']:.2f} s")
        if entry["clipped_above_255.99m"]:
            print(f"  {entry['clipped_above_255.99m']} pixels above 255.99 m clipped in the 16-bit PNG")
        if "abs_rel_vs_exact_depth" in entry:
            e = entry["abs_rel_vs_exact_depth"]
            print(f"  relative error vs the scene's exact depth: median {e['median']:.2e}, p99 {e['p99']:.2e}")
    print(f"wrote {args.out}/: <image>_depth.png (uint16, metres x 256), <image>_depth.npy, "
          "<image>_color.png (layout drawn), summary.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
