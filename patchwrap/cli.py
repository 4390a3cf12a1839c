"""The ``patchwrap`` command.

``patchwrap predict IMAGE... --model module:factory [--adapter NAME] (--K ... | --calib FILE | --manifest FILE)`` runs a
depth model patch by patch on images, folders of images or the images of a data manifest (one K per image);
``patchwrap predict --demo`` on a generated scene with exact depth; ``patchwrap eval DATA`` compares full / crop /
warp on a data set; ``patchwrap demo`` runs the bundled street-world model; ``patchwrap finetune CONFIG.yaml
[--resume]`` fine-tunes a model on warped patches; ``patchwrap adapters`` lists the registered adapters.

Which images and which K (``predict``): ``--manifest FILE`` (or a folder given as input that holds a
``manifest.json``) predicts exactly the manifest's images, each with its own K (``patchwrap.manifest``: pinhole
cameras only for now). Otherwise a folder's images are its picture files (single-channel 16-bit PNGs, depth
maps, are skipped with a notice; ``--glob`` chooses files), and the camera is ``--K`` (one K for every image) or
``--calib`` (a KITTI file, camera ``--camera``, or a JSON manifest looked up per image). ``--K`` wins over a
manifest's K. ``summary.json`` records the K of each image.

Errors in the command's own arguments (``UsageError``: a bad ``--K``, ``--calib`` or manifest, a missing or
unreadable image, a ``--model`` that does not import, bad ``--methods`` / ``--checkpoint`` / ``--constraints``,
an ``--out`` holding another evaluation, a fine-tuning config error) print ``patchwrap: error: ...`` and
exit with status 2; any other exception (a model's own error, a library bug) propagates with its traceback.

``patchwrap --help`` imports neither torch nor numpy from this module: they are bound on first use
(``_load_heavy``), or at import when the package has already imported torch.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import re
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

if TYPE_CHECKING:  # bound at run time by _load_heavy
    import numpy as np
    import torch

    from .camera import Intrinsics, read_kitti_calibration
    from .constraints import InputConstraints
    from .io import write_depth_png, write_image, write_json, write_npy
    from .manifest import ManifestEntry
    from .validation import check_intrinsics_fit, check_layout_options
    from .wrapper import PatchWrapper

__all__ = ["main", "load_factory", "read_calibration", "UsageError", "MissingInputError"]

DEMO_SIZE = (375, 1242)
DEMO_HFOV_DEG = 100.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DESCRIPTION = ("patchwrap: camera-consistent patch-based inference for monocular metric depth models. "
               "Run a depth model patch by patch on images (predict), score full / crop / warp on a data set (eval), "
               "run the bundled demo (demo), fine-tune on warped patches (finetune), or list the adapters (adapters).")


def _load_heavy() -> None:
    """Bind numpy, torch and the core's modules as this module's globals (what ``_save`` and the rest use)."""
    if "PatchWrapper" in globals():
        return
    import numpy
    import torch as _torch

    from .camera import Intrinsics as _Intrinsics
    from .camera import read_kitti_calibration as _read_kitti_calibration
    from .constraints import InputConstraints as _InputConstraints
    from .io import write_depth_png as _write_depth_png
    from .io import write_image as _write_image
    from .io import write_json as _write_json
    from .io import write_npy as _write_npy
    from .validation import check_intrinsics_fit as _check_intrinsics_fit
    from .validation import check_layout_options as _check_layout_options
    from .wrapper import PatchWrapper as _PatchWrapper

    globals().update(np=numpy, torch=_torch, Intrinsics=_Intrinsics, read_kitti_calibration=_read_kitti_calibration,
                     InputConstraints=_InputConstraints,
                     write_depth_png=_write_depth_png, write_image=_write_image, write_json=_write_json,
                     write_npy=_write_npy, check_layout_options=_check_layout_options,
                     check_intrinsics_fit=_check_intrinsics_fit, PatchWrapper=_PatchWrapper)


if "torch" in sys.modules:  # the package's __init__ has already paid for torch: nothing to save by waiting
    _load_heavy()


def _version() -> str:
    package = sys.modules.get("patchwrap")
    version = getattr(package, "__version__", None)
    if version:
        return str(version)
    try:
        from importlib.metadata import version as dist_version

        return dist_version("patchwrap")
    except Exception:  # not installed (a source checkout on sys.path)
        return "unknown"


def _plural(n: int, word: str, plural: Optional[str] = None) -> str:
    """'1 image', '2 images', '1 patch', '3 patches'."""
    if n == 1:
        return f"{n} {word}"
    if plural is None:
        plural = word + ("es" if word.endswith(("ch", "sh", "s", "x")) else "s")
    return f"{n} {plural}"


def _singular_counts(text: str) -> str:
    """'1 patches' -> '1 patch' in a message built elsewhere (the layout's description)."""
    return re.sub(r"(?<![\d.])1 (patch|image|pixel)e?s\b", r"1 \1", text)


class UsageError(ValueError):
    """An argument of the command that cannot be used: ``main`` reports it as ``patchwrap: error: ...``
    and returns 2, without a traceback. Nothing else is turned into an exit status."""


class MissingInputError(UsageError, FileNotFoundError):
    """An input image or folder (or data set) named on the command line does not exist."""


def load_factory(spec: str) -> Any:
    """Import ``module:factory`` and call it with no arguments; returns the model it builds.

    The current directory is put on the import path first (as ``python -m`` does), so ``--model mymod:build``
    finds ``./mymod.py``. A spec that does not name an importable callable raises ``UsageError``; errors of the
    factory itself propagate."""
    from .registry import import_object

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


def _parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().replace(",", "x").split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW, e.g. 300x450, got {text!r}") from None
    return h, w


def _batch_size(text: str) -> int | str:
    if text.strip().lower() == "auto":
        return "auto"
    return _positive_int(text)


def _max_pixels(text: str) -> int | str | None:
    t = text.strip().lower()
    if t in ("auto", "none"):
        return None if t == "none" else "auto"
    return _positive_int(text)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _parse_device(text: str) -> str:
    _load_heavy()
    try:
        torch.device(text)
    except (RuntimeError, ValueError):
        raise argparse.ArgumentTypeError(f"not a torch device (cpu, cuda, cuda:1, mps, ...): {text!r}") from None
    return text


def _parse_K(text: str) -> np.ndarray:
    _load_heavy()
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


_NUMBER_LIST = re.compile(r"^-\s*[\d.][\d.eE+-]*(\s*,\s*-?\s*[\d.][\d.eE+-]*)*$")
_VALUE_OPTIONS_WITH_NUMBERS = ("--K",)


def _join_negative_values(argv: Sequence[str]) -> list[str]:
    """``--K -721.5,...`` -> ``--K=-721.5,...``: argparse would take a value starting with '-' for an option."""
    out: list[str] = []
    args = list(argv)
    i = 0
    while i < len(args):
        if args[i] in _VALUE_OPTIONS_WITH_NUMBERS and i + 1 < len(args) and _NUMBER_LIST.match(args[i + 1]):
            out.append(f"{args[i]}={args[i + 1]}")
            i += 2
            continue
        if args[i] == "--":
            out += args[i:]
            break
        out.append(args[i])
        i += 1
    return out


def _kitti_cameras(path: Path) -> list[str]:
    """The camera numbers of the projection lines of a KITTI calibration (P_rect_NN: or PN:)."""
    found = []
    for line in path.read_text(errors="replace").splitlines():
        key = line.partition(":")[0].strip()
        m = re.fullmatch(r"P_rect_(\d+)|P(\d+)", key)
        if m:
            found.append(f"{int(m.group(1) or m.group(2)):02d}")
    return sorted(set(found))


def _json_calibration(path: Path) -> Any:
    """A ``--calib`` JSON: a dict / bare 3x3 -> K (3, 3); a list -> a validated manifest (with its folder)."""
    from .manifest import ManifestError, read_manifest

    try:
        data = json.loads(path.read_text())
    except ValueError as exc:
        raise UsageError(f"--calib: {path} is not JSON with a 3x3 'K' ({type(exc).__name__}: {exc})") from None
    if isinstance(data, list) and data and all(isinstance(d, dict) and "image" in d for d in data):
        try:
            return read_manifest(path)
        except ManifestError as exc:
            raise UsageError(f"--calib: {exc}") from None
    if isinstance(data, list) and data and all(isinstance(d, dict) for d in data):  # bare {"K": ...} entries
        try:
            Ks = [Intrinsics.from_matrix(np.asarray(d["K"])).numpy() for d in data]
        except (ValueError, TypeError, KeyError, IndexError) as exc:
            raise UsageError(f"--calib: {path} is not JSON with a 3x3 'K' ({type(exc).__name__}: {exc})") from None
        if not all(np.allclose(K, Ks[0]) for K in Ks[1:]):
            raise UsageError(f"--calib: {path} holds {len(Ks)} different K and does not say which applies "
                             "(no 'image' keys): give one with --K, or a manifest with 'image' per entry")
        return Ks[0]
    try:
        return Intrinsics.from_matrix(np.asarray(data["K"] if isinstance(data, dict) else data)).numpy()
    except (ValueError, TypeError, KeyError, IndexError) as exc:
        raise UsageError(f"--calib: {path} is not JSON with a 3x3 'K' ({type(exc).__name__}: {exc})") from None


def _describe_choices(entries: Sequence[ManifestEntry]) -> str:
    shown = [f"{e.image} (fx={e.pinhole_K()[0, 0]:.1f})" for e in entries[:8]]
    return ", ".join(shown) + (f", ... ({len(entries)} in all)" if len(entries) > 8 else "")


def _single_K(entries: Sequence[ManifestEntry], path: Path, why: str) -> np.ndarray:
    """The one K of a manifest used for images it does not list; refused when its entries differ."""
    Ks = [_entry_K(e, f"--calib {path}") for e in entries]
    if all(np.allclose(K, Ks[0]) for K in Ks[1:]):
        return Ks[0]
    raise UsageError(f"--calib: {path} holds {len(entries)} cameras with different K and does not say which applies "
                     f"{why}: {_describe_choices(entries)}. Predict the manifest's own images (--manifest {path}, "
                     "or give the folder holding it), or give one K with --K")


def _entry_K(entry: ManifestEntry, where: str) -> np.ndarray:
    from .manifest import UnsupportedCameraError

    try:
        return entry.pinhole_K()
    except UnsupportedCameraError as exc:
        raise UsageError(f"{where}: {exc}") from None


def read_calibration(path: Path, camera: str = "02") -> np.ndarray:
    """One K from a ``--calib`` file: KITTI ``calib_cam_to_cam.txt`` (``P_rect_<camera>``) or KITTI object
    calibration (``P<camera>:``) through ``patchwrap.camera.read_kitti_calibration``, or JSON with ``"K"`` (a dict,
    or a manifest whose entries all share one K). A file holding several cameras without the one asked for, a
    manifest with different K, or any other problem with the file raises ``UsageError``."""
    _load_heavy()
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"--calib: no file {path}")
    if path.suffix.lower() == ".json":
        found = _json_calibration(path)
        if isinstance(found, tuple):
            return _single_K(list(found[0]), path, "to these images")
        return found
    try:
        return read_kitti_calibration(path, camera)
    except ValueError as exc:
        cameras = _kitti_cameras(path)
        wanted = f"{int(camera):02d}" if str(camera).isdigit() else str(camera)
        if cameras and wanted not in cameras:
            raise UsageError(f"--calib: {path} has no camera {camera!r}: it holds "
                             f"{_plural(len(cameras), 'camera')} ({', '.join(cameras)}); choose one with --camera") from None
        raise UsageError(f"--calib: {exc}, and is not JSON with 'K'") from None


def _is_depth_map(path: Path) -> bool:
    """A single-channel 16-bit PNG (a depth map such as nuScenes' *_lidar.png or NYU's sync_depth_*.png), from its
    header alone."""
    if path.suffix.lower() != ".png":
        return False
    try:
        with path.open("rb") as f:
            head = f.read(26)
    except OSError:
        return False
    return len(head) == 26 and head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR" and head[24] == 16 \
        and head[25] == 0


def _image_files(inputs: Sequence[Path], pattern: Optional[str] = None) -> list[Path]:
    files: list[Path] = []
    skipped: list[Path] = []
    for item in inputs:
        if item.is_dir():
            if pattern is not None:  # the user chose: no filter
                files += sorted(p for p in item.glob(pattern) if p.is_file())
                continue
            for p in sorted(q for q in item.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES):
                (skipped if _is_depth_map(p) else files).append(p)
        elif item.is_file():
            files.append(item)
        else:
            raise MissingInputError(f"no image or folder {item}")
    if skipped:
        names = ", ".join(p.name for p in skipped[:4]) + (", ..." if len(skipped) > 4 else "")
        print(f"patchwrap: skipped {_plural(len(skipped), 'single-channel 16-bit file')} (depth maps, not photos: "
              f"{names}); choose files with --glob PATTERN", file=sys.stderr)
    if not files:
        raise MissingInputError(f"no images found in {', '.join(map(str, inputs))}"
                                + (f" matching --glob {pattern!r}" if pattern else ""))
    return files


def _read_rgb(path: Path) -> np.ndarray:
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise UsageError(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows '(default: X)' where a default means something (not for None, False or an existing mention)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        quiet = action.default is None or action.default is False or action.default == argparse.SUPPRESS
        if quiet or "default" in text or not action.option_strings:
            return text
        return super()._get_help_string(action) or text


MODEL_HELP = ("model factory as module:factory, called with no arguments (the current directory is on the import "
              "path, as with python -m, so ./mymod.py is found as mymod)")


def _add_run_options(parser: argparse.ArgumentParser) -> None:
    """How the model runs: options shared by ``predict`` and ``eval``."""
    parser.add_argument("--batch-size", type=_batch_size, default="auto",
                        help="patches per model call, or auto: as many as keep a call under 2 Mpx of network input")
    parser.add_argument("--max-patch-pixels", type=_max_pixels, default="auto",
                        help="largest patch the planner may choose: auto (the adapter's training pixel count, else "
                             "0.5 Mpx), a pixel count, or none (no bound)")
    parser.add_argument("--invalid-depth", choices=["raise", "mask"], default="raise",
                        help="non-finite or non-positive model depth: raise an error, or mask those pixels with a warning")
    parser.add_argument("--trust-pickle", action="store_true",
                        help="read a .pth/.ckpt checkpoint that holds pickled objects besides tensors (only for a file "
                             "you trust: unpickling runs code)")
    parser.add_argument("--device", type=_parse_device, default=None,
                        help="torch device (cpu, cuda, cuda:1, ...); default: where the model is")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="patchwrap", description=DESCRIPTION, formatter_class=_Formatter)
    parser.add_argument("--version", action="version", version=f"patchwrap {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("predict", help="predict metric depth of images patch by patch", formatter_class=_Formatter,
                       description="Predict metric depth patch by patch. Images: files, folders (their photos; "
                                   "single-channel 16-bit PNGs are skipped as depth maps), or a manifest's images "
                                   "(--manifest, or a folder holding manifest.json). Camera: a manifest's K per "
                                   "image, else --K or --calib; --K overrides a manifest's K. summary.json records "
                                   "the K used for each image.")
    p.add_argument("images", nargs="*", type=Path,
                   help="image files or folders of images (a folder holding manifest.json: exactly its images, "
                        "each with its K)")
    p.add_argument("--demo", action="store_true",
                   help=f"use a generated {DEMO_SIZE[0]}x{DEMO_SIZE[1]}, {DEMO_HFOV_DEG:.0f}-degree analytic scene "
                        "with exact depth (see patchwrap.synthetic)")
    p.add_argument("--model", required=True, help=MODEL_HELP)
    p.add_argument("--adapter", default=None, help="registered adapter name (see: patchwrap adapters); "
                                                   "default: the model is called as it is")
    p.add_argument("--checkpoint", type=Path, default=None, help="local checkpoint file loaded by the adapter")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--K", type=_parse_K, metavar="FX,FY,CX,CY",
                     help="one K for every image: fx,fy,cx,cy, or 9 values of the 3x3 matrix (negative values are "
                          "accepted: --K -721.5,... or --K=-721.5,...)")
    cam.add_argument("--calib", type=Path, metavar="FILE",
                     help="KITTI calibration (calib_cam_to_cam.txt P_rect_NN or object P<N>; camera from --camera), "
                          "JSON with 'K', or a JSON manifest (each image's K looked up by its path; images it does "
                          "not list get its K only when all its entries share one)")
    p.add_argument("--manifest", type=Path, metavar="FILE",
                   help="a data manifest.json (or its folder): predict exactly its images, each with its own K "
                        "(pinhole only); no image arguments with it")
    p.add_argument("--camera", default="02",
                   help="which camera of a KITTI --calib file holding several: 02 reads P_rect_02 / P2, the left "
                        "colour camera")
    p.add_argument("--glob", metavar="PATTERN", default=None,
                   help="choose the files of folders (e.g. '*.jpg'), or filter a manifest's images; with it nothing "
                        "is skipped as a depth map")
    p.add_argument("--constraints", type=str, default=None,
                   help="InputConstraints as JSON, e.g. '{\"stride\": 32, \"render_focal\": 715}'; default: the "
                        "adapter's own")
    p.add_argument("--method", choices=["warp", "crop", "full"], default="warp",
                   help="warp: rotated patch cameras; crop: plain crops; full: the whole image at once")
    p.add_argument("--patch-size", type=_parse_size, default=None, metavar="HxW",
                   help="patch size; default: the adapter's input size")
    p.add_argument("--num-patches", type=_positive_int, default=None,
                   help="patches per row; default: enough to cover the image")
    p.add_argument("--focal", type=float, default=None, help="patch focal f' (warp only); default: the image fy, "
                                                             "or the adapter's training focal")
    p.add_argument("--rows", type=_positive_int, default=1, help="rows of patches")
    p.add_argument("--padding", type=float, default=0.0, help="extra overlap between patches, as a fraction")
    p.add_argument("--rotation", choices=["upright", "paper"], default="upright",
                   help="patch camera rotation: upright (no roll) or the paper's")
    _add_run_options(p)
    p.add_argument("--out", type=Path, default=Path("outputs/predict"), help="output folder")
    sub.add_parser("adapters", help="list the registered adapters and their default constraints",
                   formatter_class=_Formatter)
    dm = sub.add_parser("demo", help="the bundled street-world model on an unseen 120-degree world frame: "
                                     "full vs crop vs warp, metrics and a figure", formatter_class=_Formatter)
    dm.add_argument("--out", type=Path, default=Path("outputs/demo"), help="output folder")
    dm.add_argument("--frame", type=int, default=0, help="which held-out world frame (0, 1, ...)")
    t = sub.add_parser("finetune", help="fine-tune a depth model on warped patches (a YAML or JSON config; "
                                        "under torchrun: DDP)", formatter_class=_Formatter)
    t.add_argument("config", type=Path, help="config file (see patchwrap.finetune.config and the README)")
    t.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in the config's out_dir")
    e = sub.add_parser("eval", help="score full / crop / warp of one model on a data set (a manifest.json folder)",
                       formatter_class=_Formatter)
    e.add_argument("data", type=Path, help="folder with manifest.json (or the file itself)")
    e.add_argument("--model", required=True, help=MODEL_HELP)
    e.add_argument("--adapter", default=None, help="registered adapter name (see: patchwrap adapters)")
    e.add_argument("--checkpoint", default=None,
                   help="local checkpoint for every method, or method=FILE,... (e.g. full=a.safetensors,warp=b.safetensors)")
    e.add_argument("--constraints", type=str, default=None, help="InputConstraints as JSON; default: the adapter's own")
    e.add_argument("--methods", default="full,crop,warp", help="comma-separated methods to compare")
    e.add_argument("--patch-size", type=_parse_size, default=None, metavar="HxW",
                   help="patch size for crop and warp; default: the adapter's input size")
    e.add_argument("--num-patches", type=_positive_int, default=None,
                   help="patches per row; default: enough to cover the image")
    e.add_argument("--focal", type=float, default=None, help="patch focal f' for warp; default: the image fy")
    e.add_argument("--crop", choices=["garg", "eigen", "nyu_eigen", "kb"], default=None,
                   help="evaluation crop; default: none")
    e.add_argument("--min-depth", type=float, default=1e-3, help="smallest ground-truth depth scored, metres")
    e.add_argument("--max-depth", type=float, default=80.0, help="largest ground-truth depth scored, metres")
    e.add_argument("--figures", type=int, default=2, help="images that get a qualitative figure")
    _add_run_options(e)
    e.add_argument("--out", type=Path, default=Path("outputs/eval"), help="output folder")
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
                   device=args.device, max_patch_pixels=args.max_patch_pixels, invalid_depth=args.invalid_depth)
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
        try:
            report = wrapper.model.load_checkpoint(args.checkpoint, weights_only=not args.trust_pickle)
        except ValueError as exc:  # not a checkpoint, a damaged one, or one of another model
            raise UsageError(f"--checkpoint: {exc}") from None
        print(report)
    return wrapper


def _save(out: Path, stem: str, rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray, layout) -> int:
    write_npy(out / f"{stem}_depth.npy", depth.astype(np.float32))
    clipped = write_depth_png(out / f"{stem}_depth.png", depth)
    from patchwrap.evals.figures import predict_figure

    write_image(out / f"{stem}_color.png", predict_figure(rgb, depth, valid, layout, title=f"{stem}: predicted depth"))
    return clipped


def _read_jobs(files: Sequence[tuple[str, Path, np.ndarray]]) -> Iterator[tuple[str, np.ndarray, np.ndarray, None, np.ndarray]]:
    """One image at a time, read when its turn comes: a folder is never held in memory whole."""
    for stem, f, K in files:
        rgb = _read_rgb(f)
        yield stem, rgb, rgb, None, K


def _load_manifest(path: Path, what: str) -> tuple[list[ManifestEntry], Path]:
    from .manifest import ManifestError, read_manifest

    try:
        manifest, root = read_manifest(path)
    except FileNotFoundError as exc:
        raise MissingInputError(f"{what}: {exc}") from None
    except ManifestError as exc:
        raise UsageError(f"{what}: {exc}") from None
    return list(manifest), root


def _stems(paths: Sequence[Path]) -> list[str]:
    """Output names: the file stems, or (where two images share a stem) their paths joined by '_'."""
    stems = [p.stem for p in paths]
    if len(set(stems)) == len(stems):
        return stems
    return [str(p.with_suffix("")).strip("/").replace("/", "_") for p in paths]


def _predict_inputs(args: argparse.Namespace) -> list[tuple[str, Path, np.ndarray]]:
    """(output name, image file, K) of every image to predict, all checked before the model is built."""
    pattern = args.glob
    manifests: list[tuple[list[ManifestEntry], Path, str]] = []
    plain: list[Path] = []
    if args.manifest is not None:
        if args.images:
            raise UsageError("give image files or folders, or --manifest (not both)")
        manifests.append((*_load_manifest(args.manifest, "--manifest"), f"--manifest {args.manifest}"))
    for item in args.images:
        if item.is_dir() and (item / "manifest.json").is_file():
            manifests.append((*_load_manifest(item / "manifest.json", str(item)), str(item / "manifest.json")))
        else:
            plain.append(item)  # a missing one is reported by _image_files, after the camera options are checked
    calib_K: Optional[np.ndarray] = None
    calib_entries: dict[Path, ManifestEntry] = {}
    calib_manifest: Optional[tuple[list[ManifestEntry], Path]] = None
    if args.calib is not None:
        if not Path(args.calib).is_file():
            raise UsageError(f"--calib: no file {args.calib}")
        if Path(args.calib).suffix.lower() == ".json":
            found = _json_calibration(Path(args.calib))
            if isinstance(found, tuple):
                calib_manifest = (list(found[0]), found[1])
                calib_entries = {(found[1] / e.image).resolve(): e for e in found[0]}
            else:
                calib_K = found
        else:
            calib_K = read_calibration(args.calib, args.camera)
    if plain and args.K is None and args.calib is None:
        raise UsageError("give the camera: --K fx,fy,cx,cy, --calib FILE or --manifest FILE (or a folder holding a "
                         "manifest.json)")

    def given_K(path: Path) -> Optional[np.ndarray]:
        """The K the command line gives an image: --K, one --calib K, or its --calib manifest entry's."""
        if args.K is not None:
            return args.K
        if calib_K is not None:
            return calib_K
        if path.resolve() in calib_entries:
            return _entry_K(calib_entries[path.resolve()], f"--calib {args.calib}")
        return None

    jobs: list[tuple[Path, np.ndarray]] = []
    for entries, root, where in manifests:
        chosen = [e for e in entries if pattern is None or fnmatch.fnmatch(e.image, pattern)]
        for e in chosen:
            path = root / e.image
            K = given_K(path)
            if K is None:
                K = _entry_K(e, where)
            if args.K is not None or calib_K is not None:
                _entry_K(e, where)  # a non-pinhole image is refused whatever K is given
            if not path.is_file():
                raise MissingInputError(f"{where}: no image {path}")
            jobs.append((path, K))
    if plain:
        files = _image_files(plain, pattern)
        fallback: Optional[np.ndarray] = None
        for f in files:
            K = given_K(f)
            if K is None:
                assert calib_manifest is not None
                if fallback is None:
                    fallback = _single_K(calib_manifest[0], Path(args.calib), f"to {f}, which it does not list")
                K = fallback
            jobs.append((f, K))
    if not jobs:
        raise MissingInputError("no images to predict" + (f" matching --glob {pattern!r}" if pattern else ""))
    return list(zip(_stems([p for p, _ in jobs]), [p for p, _ in jobs], [K for _, K in jobs]))


def run_predict(args: argparse.Namespace) -> dict:
    _load_heavy()
    if args.demo == bool(args.images or args.manifest is not None):
        raise UsageError("give image files or folders (or --manifest), or --demo (not both)")
    if args.demo:
        from .synthetic import demo_camera, render_scene

        wrapper = _wrapper(args)
        K = args.K if args.K is not None else demo_camera(DEMO_SIZE, DEMO_HFOV_DEG)
        image_t, truth = render_scene(DEMO_SIZE, K)
        rgb = (image_t.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        jobs: Iterable[tuple[str, Any, np.ndarray, Optional[np.ndarray], np.ndarray]] = [
            ("demo", image_t, rgb, truth.numpy(), K)]
        total = 1
        write_image(args.out / "demo_image.png", rgb)
    else:
        inputs = _predict_inputs(args)
        wrapper = _wrapper(args)
        jobs, total = _read_jobs(inputs), len(inputs)
    from tqdm import tqdm

    results = []
    for stem, image, rgb, truth, K in tqdm(jobs, total=total, desc="predict", unit="image", disable=total < 2):
        try:  # a K given on the command line (or in a manifest) for an image of another size
            check_intrinsics_fit(np.asarray(K, dtype=np.float64), tuple(rgb.shape[:2]))
        except ValueError as exc:
            raise UsageError(f"{stem}: {exc}") from None
        t0 = time.perf_counter()
        pred = wrapper.predict(image, K)
        seconds = time.perf_counter() - t0
        depth = np.asarray(pred.depth.cpu() if torch.is_tensor(pred.depth) else pred.depth)
        valid = np.asarray(pred.valid.cpu() if torch.is_tensor(pred.valid) else pred.valid)
        clipped = _save(args.out, stem, rgb, depth, valid, pred.layout)
        entry = {"image": stem, "K": np.asarray(K, dtype=float).tolist(), "layout": pred.layout.describe(),
                 "valid_fraction": float(valid.mean()), "predict_seconds": round(seconds, 4),
                 "clipped_above_255.99m": clipped, "patch_centers": [list(p.center) for p in pred.layout.patches]}
        if truth is not None:
            rel = np.abs(depth[valid] - truth[valid]) / truth[valid]
            entry["abs_rel_vs_exact_depth"] = {"median": float(np.median(rel)), "p99": float(np.percentile(rel, 99))}
        results.append(entry)
    Ks = [r["K"] for r in results]
    # "K": the one K of the run, or None where the images had different K (each entry holds its own)
    summary = {"K": Ks[0] if all(k == Ks[0] for k in Ks) else None, "adapter": args.adapter, "method": args.method,
               "images": results}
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
        args = parser.parse_args(_join_negative_values(sys.argv[1:] if argv is None else argv))
    except SystemExit as exc:  # argparse reported a bad argument (status 2) or printed --help (0)
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    _load_heavy()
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
            print(f"{_plural(summary['images'], 'image')} in {summary['seconds']:.1f} s; wrote {args.out}/report.md, "
                  "summary.json, per_image.csv, per_image.jsonl, figure_*.png")
            return 0
        summary = run_predict(args)
    except UsageError as exc:
        print(f"patchwrap: error: {exc}", file=sys.stderr)
        return 2
    for entry in summary["images"]:
        print(_singular_counts(f"{entry['image']}: {entry['layout']}; valid {100 * entry['valid_fraction']:.1f}%, "
                               f"predict {entry['predict_seconds']:.2f} s"))
        if entry["clipped_above_255.99m"]:
            print(f"  {_plural(entry['clipped_above_255.99m'], 'pixel')} above 255.99 m clipped in the 16-bit PNG")
        if "abs_rel_vs_exact_depth" in entry:
            e = entry["abs_rel_vs_exact_depth"]
            print(f"  relative error vs the scene's exact depth: median {e['median']:.2e}, p99 {e['p99']:.2e}")
    print(f"{_plural(len(summary['images']), 'image')}; wrote {args.out}/: <image>_depth.png (uint16, metres x 256), "
          "<image>_depth.npy, <image>_color.png (layout drawn), summary.json (with each image's K)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
