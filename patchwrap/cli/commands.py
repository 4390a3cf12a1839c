"""The ``patchwrap`` command.

``patchwrap predict IMAGE... --model module:factory [--adapter NAME] (--K ... | --calib FILE | --camera FILE |
--colmap cameras.txt:ID | --manifest FILE)`` runs a depth model patch by patch on images, folders of images or the
images of a data manifest (one camera per image); ``patchwrap predict --demo`` on a generated scene with exact depth;
``patchwrap eval DATA`` compares full / crop / warp / undistort on a data set; ``patchwrap demo [--camera fisheye]``
runs the bundled street-world model; ``patchwrap finetune CONFIG.yaml [--resume]`` fine-tunes a model on warped
patches; ``patchwrap adapters`` lists the registered adapters.

Which images and which camera (``predict``): ``--manifest FILE`` (or a folder given as input that holds a
``manifest.json``) predicts exactly the manifest's images, each with its own camera (``K``, or a ``camera`` block of
any model with its ``valid_mask``: the entry's ``source_camera``). Otherwise a folder's images are its picture files
(single-channel 16-bit PNGs, depth maps, are skipped with a notice; ``--glob`` chooses files), and the camera is one
of ``--K`` (one pinhole K for every image), ``--calib`` (a KITTI file, camera ``--camera NN``, or a JSON manifest
looked up per image), ``--camera FILE`` (``patchwrap.cameras.files.read_camera_file``: a patchwrap camera dict in
JSON/YAML, an OpenCV/ROS calibration, a KITTI-360 ``image_0x.yaml`` or a COLMAP ``cameras.txt`` with one camera) or
``--colmap cameras.txt:ID``; these four are exclusive. A camera file beside an image, ``<stem>.camera.json`` or
``<stem>.camera.yaml`` / ``.yml`` (any form ``--camera`` reads), is that image's camera and overrides the one of the
command line. The command line's camera wins over a manifest's. A camera read from a file must have its image's size.
``summary.json`` records the camera and the depth kind (``z`` or ``distance`` along the ray) of each image.

Errors in the command's own arguments (``UsageError``: a bad ``--K``, ``--calib``, ``--camera``, ``--colmap``,
camera file or manifest, a camera of another image size, a missing or unreadable image, a ``--model`` that does not
import, bad ``--methods`` / ``--checkpoint`` / ``--constraints``, an ``--out`` holding another evaluation, a
fine-tuning config error) print ``patchwrap: error: ...`` on one line and exit with status 2; any other exception
(a model's own error, a library bug) propagates with its traceback.

``patchwrap --help`` imports neither torch nor numpy from this module: they are bound on first use
(``_load_heavy``), or at import when the package has already imported torch.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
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

    from ..cameras import Camera, Pinhole
    from ..cameras.intrinsics import Intrinsics, read_kitti_calibration
    from ..data.io import write_depth_png, write_image, write_json, write_npy
    from ..data.manifest import ManifestEntry
    from ..model.constraints import InputConstraints
    from ..validation import check_intrinsics_fit, check_layout_options
    from ..wrapper import PatchWrapper

__all__ = ["main", "load_factory", "read_calibration", "UsageError", "MissingInputError"]

DEMO_SIZE = (375, 1242)
DEMO_HFOV_DEG = 100.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
#: A camera file beside an image: ``<stem>.camera.json`` (or .yaml / .yml) is the camera of ``<stem>.<ext>``.
CAMERA_SIDECAR_SUFFIXES = (".camera.json", ".camera.yaml", ".camera.yml")
#: ``--undistort-fov`` default: ``patchwrap.planning.fov.DEFAULT_UNDISTORT_FOV`` (not imported here: it would import torch).
UNDISTORT_FOV_DEG = 120.0
DEMO_CAMERAS = ("pinhole", "fisheye", "panorama")
DEPTH_KIND_WORDS = {"z": "z-depth", "distance": "distance along each ray"}
#: ``--padding`` default of non-pinhole cameras: ``patchwrap.planning.fov.DEFAULT_FOV_PADDING`` (shown in the help only).
FOV_PADDING = 0.25
DESCRIPTION = ("patchwrap: camera-consistent patch-based inference for monocular metric depth models. "
               "Run a depth model patch by patch on images (predict), score full / crop / warp on a data set (eval), "
               "run the bundled demo (demo), fine-tune on warped patches (finetune), or list the adapters (adapters).")


def _load_heavy() -> None:
    """Bind numpy, torch and the core's modules as this module's globals (what ``_save`` and the rest use)."""
    if "PatchWrapper" in globals():
        return
    import numpy
    import torch as _torch

    from ..cameras import Camera as _Camera
    from ..cameras import Pinhole as _Pinhole
    from ..cameras.intrinsics import Intrinsics as _Intrinsics
    from ..cameras.intrinsics import read_kitti_calibration as _read_kitti_calibration
    from ..data.io import write_depth_png as _write_depth_png
    from ..data.io import write_image as _write_image
    from ..data.io import write_json as _write_json
    from ..data.io import write_npy as _write_npy
    from ..model.constraints import InputConstraints as _InputConstraints
    from ..validation import check_intrinsics_fit as _check_intrinsics_fit
    from ..validation import check_layout_options as _check_layout_options
    from ..wrapper import PatchWrapper as _PatchWrapper

    globals().update(np=numpy, torch=_torch, Intrinsics=_Intrinsics, read_kitti_calibration=_read_kitti_calibration,
                     Camera=_Camera, Pinhole=_Pinhole, InputConstraints=_InputConstraints,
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
    from ..model.registry import import_object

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


def _parse_down(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values) or not any(values):
        raise argparse.ArgumentTypeError(f"--down must be X,Y,Z: a finite non-zero gravity direction in the camera "
                                         f"frame (x right, y down, z forward), got {text!r}")
    return values  # type: ignore[return-value]


def _parse_fov(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 1.0 <= value < 179.0:
        raise argparse.ArgumentTypeError(f"--undistort-fov must be degrees in [1, 179), got {text!r}")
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
_VALUE_OPTIONS_WITH_NUMBERS = ("--K", "--down")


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
    from ..data.manifest import ManifestError, read_manifest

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
    from ..data.manifest import UnsupportedCameraError

    try:
        return entry.pinhole_K()
    except UnsupportedCameraError as exc:
        raise UsageError(f"{where}: {exc}") from None


def read_calibration(path: Path, camera: str = "02") -> np.ndarray:
    """One K from a ``--calib`` file: KITTI ``calib_cam_to_cam.txt`` (``P_rect_<camera>``) or KITTI object
    calibration (``P<camera>:``) through ``patchwrap.cameras.intrinsics.read_kitti_calibration``, or JSON with ``"K"`` (a dict,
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
            if pattern is not None:  # the user chose: no filter (but the camera files beside the images)
                files += sorted(p for p in item.glob(pattern) if p.is_file() and not _is_sidecar(p))
                continue
            for p in sorted(q for q in item.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES):
                (skipped if _is_depth_map(p) else files).append(p)
        elif item.is_file():
            if not _is_sidecar(item):  # a shell glob (frames/*) names the camera files too: they are cameras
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


def _is_sidecar(path: Path) -> bool:
    """A camera file beside an image (``<stem>.camera.json``, ...), never an image itself."""
    return path.name.lower().endswith(CAMERA_SIDECAR_SUFFIXES)


def _read_image(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(what the model gets, uint8 RGB for the figure): a 16-bit colour image keeps its precision, as float32
    RGB in [0, 1]; an 8-bit one is uint8 RGB for both."""
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
    if bgr is None:
        raise UsageError(f"cannot read image {path}")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if rgb.dtype == np.uint8:
        return rgb, rgb
    if rgb.dtype == np.uint16:
        return rgb.astype(np.float32) / 65535.0, (rgb >> 8).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)  # as 8 bits, as OpenCV converts
    return rgb, rgb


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
    parser.add_argument("--align", choices=["none", "overlap", "anchor"], default="none",
                        help="per-patch scale alignment before the merge: none; overlap (one scale per patch solved "
                             "where patches overlap, their mean keeping the metric scale); anchor (the same, fixed by "
                             "one more model call on the whole image)")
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
                       description="Predict metric depth patch by patch, for a pinhole or any other camera (fisheye, "
                                   "MEI, distorted, panoramas). Images: files, folders (their photos; single-channel "
                                   "16-bit PNGs are skipped as depth maps), or a manifest's images (--manifest, or a "
                                   "folder holding manifest.json). Camera: a manifest's camera per image, else one "
                                   "of --K, --calib, --camera FILE or --colmap FILE:ID for every image; a camera "
                                   "file beside an image, <stem>.camera.json or <stem>.camera.yaml (any form "
                                   "--camera reads), is that image's camera and wins over the command line's; the "
                                   "command line's wins over a manifest's. A camera read from a file must have its "
                                   "image's size. summary.json records the camera and the depth kind of each image.")
    p.add_argument("images", nargs="*", type=Path,
                   help="image files or folders of images (a folder holding manifest.json: exactly its images, "
                        "each with its camera); 16-bit colour PNGs keep their 16 bits")
    p.add_argument("--demo", action="store_true",
                   help=f"use a generated {DEMO_SIZE[0]}x{DEMO_SIZE[1]}, {DEMO_HFOV_DEG:.0f}-degree analytic scene "
                        "with exact depth (see patchwrap.synthetic), or that scene seen by --K / --camera / --colmap")
    p.add_argument("--model", required=True, help=MODEL_HELP)
    p.add_argument("--adapter", default=None, help="registered adapter name (see: patchwrap adapters); "
                                                   "default: the model is called as it is")
    p.add_argument("--checkpoint", type=Path, default=None, help="local checkpoint file loaded by the adapter")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--K", type=_parse_K, metavar="FX,FY,CX,CY",
                     help="one pinhole K for every image: fx,fy,cx,cy, or 9 values of the 3x3 matrix (negative "
                          "values are accepted: --K -721.5,... or --K=-721.5,...)")
    cam.add_argument("--calib", type=Path, metavar="FILE",
                     help="KITTI calibration (calib_cam_to_cam.txt P_rect_NN or object P<N>; camera from --camera NN, "
                          "default 02), JSON with 'K', or a JSON manifest (each image's camera looked up by its path; "
                          "images it does not list get its K only when all its entries share one)")
    p.add_argument("--camera", metavar="FILE", default=None,
                   help="camera file for every image: a patchwrap camera dict in JSON or YAML ('model': pinhole, "
                        "opencv, opencv_fisheye, mei or equirectangular, 'width', 'height' and the model's "
                        "parameters, as a manifest's camera block), an OpenCV / ROS calibration (camera_matrix or "
                        "K, distortion_coefficients, image_width, image_height), a KITTI-360 image_0x.yaml or a "
                        "COLMAP cameras.txt holding one camera. With a KITTI --calib, a camera number instead: 03 "
                        "reads P_rect_03 / P3 (default 02, the left colour camera)")
    p.add_argument("--colmap", metavar="CAMERAS.TXT:ID", default=None,
                   help="camera ID of a COLMAP cameras.txt for every image (:ID may be left out when the file "
                        "holds one camera; COLMAP's pixel centres at +0.5 are converted)")
    p.add_argument("--manifest", type=Path, metavar="FILE",
                   help="a data manifest.json (or its folder): predict exactly its images, each with its own camera "
                        "(K, or a camera block of any model with its valid_mask); no image arguments with it")
    p.add_argument("--glob", metavar="PATTERN", default=None,
                   help="choose the files of folders (e.g. '*.jpg'), or filter a manifest's images; with it nothing "
                        "is skipped as a depth map")
    p.add_argument("--constraints", type=str, default=None,
                   help="InputConstraints as JSON, e.g. '{\"stride\": 32, \"render_focal\": 715}'; default: the "
                        "adapter's own")
    p.add_argument("--method", choices=["warp", "crop", "full", "undistort"], default="warp",
                   help="warp: rotated patch cameras (over the field of view of a non-pinhole camera); crop: plain "
                        "crops; full: the whole image at once (a non-pinhole image with the K of its on-axis "
                        "resolution); undistort: one rectified square pinhole view of --undistort-fov degrees, "
                        "merged back")
    p.add_argument("--depth-kind", choices=["z", "distance"], default=None,
                   help="depth written: z (along the optical axis) or distance (along each pixel's ray); default: "
                        "the camera's own, z for pinhole and OpenCV, distance for fisheye, MEI and panoramas (z is "
                        "undefined past 90 degrees off axis: such pixels are masked)")
    p.add_argument("--patch-size", type=_parse_size, default=None, metavar="HxW",
                   help="patch size; default: the adapter's input size")
    p.add_argument("--num-patches", type=_positive_int, default=None,
                   help="patches per row; default: enough to cover the image")
    p.add_argument("--focal", type=float, default=None,
                   help="patch focal f' (warp and undistort); default: the image fy (a non-pinhole camera: its "
                        "on-axis pixels per radian), or the adapter's training focal")
    p.add_argument("--rows", type=_positive_int, default=1, help="rows of patches")
    p.add_argument("--padding", type=float, default=None,
                   help="extra overlap between patches, as a fraction (pinhole); for other cameras the share of a "
                        f"warp patch allowed outside the valid pixels; default: 0 for pinhole cameras, {FOV_PADDING} "
                        "for others")
    p.add_argument("--rotation", choices=["upright", "paper"], default="upright",
                   help="patch camera rotation: upright (no roll) or the paper's")
    p.add_argument("--down", type=_parse_down, default="0,1,0", metavar="X,Y,Z",
                   help="gravity in the camera frame (x right, y down, z forward), e.g. from extrinsics or an IMU: "
                        "warp patches of a non-pinhole camera are upright with respect to it")
    p.add_argument("--undistort-fov", type=_parse_fov, default=UNDISTORT_FOV_DEG, metavar="DEG",
                   help="field of view of the rectified view of --method undistort, degrees")
    _add_run_options(p)
    p.add_argument("--out", type=Path, default=Path("outputs/predict"), help="output folder")
    sub.add_parser("adapters", help="list the registered adapters and their default constraints",
                   formatter_class=_Formatter)
    dm = sub.add_parser("demo", help="the bundled street-world model on an unseen world frame: full vs crop vs "
                                     "warp on a 120-degree pinhole camera, or full vs undistort vs warp on a fisheye "
                                     "or a panorama; metrics and a figure", formatter_class=_Formatter)
    dm.add_argument("--out", type=Path, default=None,
                    help="output folder (default: outputs/demo, or outputs/demo_fisheye / outputs/demo_panorama)")
    dm.add_argument("--frame", type=int, default=0, help="which held-out world frame (0, 1, ...)")
    dm.add_argument("--camera", choices=DEMO_CAMERAS, default="pinhole",
                    help="the camera of the frame: the 120-degree pinhole camera the model was trained on, a "
                         "fisheye or a 360-degree panorama (the model never saw either)")
    t = sub.add_parser("finetune", help="fine-tune a depth model on warped patches (a YAML or JSON config; "
                                        "under torchrun: DDP)", formatter_class=_Formatter)
    t.add_argument("config", type=Path, help="config file (see patchwrap.finetune.config and the README)")
    t.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in the config's out_dir")
    e = sub.add_parser("eval", help="score full / crop / warp / undistort of one model on a data set (a manifest.json "
                                    "folder; pinhole or any other camera)",
                       formatter_class=_Formatter)
    e.add_argument("data", type=Path, help="folder with manifest.json (or the file itself)")
    e.add_argument("--model", required=True, help=MODEL_HELP)
    e.add_argument("--adapter", default=None, help="registered adapter name (see: patchwrap adapters)")
    e.add_argument("--checkpoint", default=None,
                   help="local checkpoint for every method, or method=FILE,... (e.g. full=a.safetensors,warp=b.safetensors)")
    e.add_argument("--constraints", type=str, default=None, help="InputConstraints as JSON; default: the adapter's own")
    e.add_argument("--methods", default=None,
                   help="comma-separated methods to compare, of full, crop, warp and undistort; default: "
                        "full,crop,warp, or full,undistort,warp where the data has non-pinhole cameras")
    e.add_argument("--patch-size", type=_parse_size, default=None, metavar="HxW",
                   help="patch size for crop and warp; default: the adapter's input size")
    e.add_argument("--num-patches", type=_positive_int, default=None,
                   help="patches per row; default: enough to cover the image")
    e.add_argument("--focal", type=float, default=None,
                   help="patch focal f' for warp and undistort; default: the image fy (a non-pinhole camera: its "
                        "on-axis pixels per radian)")
    e.add_argument("--undistort-fov", type=_parse_fov, default=UNDISTORT_FOV_DEG, metavar="DEG",
                   help="field of view of the rectified view of method undistort, degrees")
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


EVAL_METHODS = ("full", "crop", "warp", "undistort")


def _has_other_cameras(data: Path) -> bool:
    """Whether a data set's manifest holds a camera that is not pinhole (what ``--methods`` defaults on)."""
    from ..data.manifest import ManifestError, read_manifest

    path = Path(data)
    try:
        manifest, _ = read_manifest(path / "manifest.json" if path.is_dir() else path)
    except (ManifestError, OSError):  # the data set has read it already: a reader of its own may know more
        return False
    return any(e.camera_model != "pinhole" for e in manifest)


def run_eval(args: argparse.Namespace) -> dict:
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
    from ..model.registry import get_adapter

    options = dict(method=args.method, patch_size=args.patch_size, num_patches=args.num_patches, focal=args.focal,
                   rows=args.rows, padding=args.padding, rotation=args.rotation, batch_size=args.batch_size,
                   device=args.device, max_patch_pixels=args.max_patch_pixels, invalid_depth=args.invalid_depth,
                   align=getattr(args, "align", "none"), depth_kind=getattr(args, "depth_kind", None),
                   down=getattr(args, "down", (0.0, 1.0, 0.0)),
                   undistort_fov=getattr(args, "undistort_fov", UNDISTORT_FOV_DEG))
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


def _save(out: Path, stem: str, rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray, layout,
          depth_kind: str = "z") -> int:
    write_npy(out / f"{stem}_depth.npy", depth.astype(np.float32))
    clipped = write_depth_png(out / f"{stem}_depth.png", depth)
    from patchwrap.evals.figures import predict_figure

    what = "predicted distance along each ray" if depth_kind == "distance" else "predicted depth"
    write_image(out / f"{stem}_color.png", predict_figure(rgb, depth, valid, layout, title=f"{stem}: {what}",
                                                         depth_kind=depth_kind))
    return clipped


def _read_jobs(files: Sequence[tuple[str, Path, Any, str]]) -> Iterator[tuple[str, Any, np.ndarray, None, Any, str, Path]]:
    """One image at a time, read when its turn comes: a folder is never held in memory whole."""
    for stem, f, camera, label in files:
        image, rgb = _read_image(f)
        yield stem, image, rgb, None, camera, label, f


def _load_manifest(path: Path, what: str) -> tuple[list[ManifestEntry], Path]:
    from ..data.manifest import ManifestError, read_manifest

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


_KITTI_CAMERA_NUMBER = re.compile(r"\d{1,2}")
GIVE_CAMERA = ("give the camera: --K fx,fy,cx,cy, --calib FILE, --camera FILE, --colmap cameras.txt:ID or --manifest "
               "FILE (or a folder holding a manifest.json, or a <stem>.camera.json / .camera.yaml beside each image)")


def _one_line(exc: BaseException) -> str:
    """An exception's message on one line (a YAML parser's spans several)."""
    return " ".join(str(exc).split())


def _camera_option(args: argparse.Namespace) -> tuple[Optional[Path], str]:
    """``--camera`` has two meanings: (the camera file, or None; the KITTI camera number of ``--calib``). A value of
    one or two digits that names no file is the KITTI camera number (``--calib calib_cam_to_cam.txt --camera 03``)."""
    value = getattr(args, "camera", None)
    if value is None:
        return None, "02"
    if _KITTI_CAMERA_NUMBER.fullmatch(value) and not Path(value).exists():
        if args.calib is None:
            raise UsageError(f"--camera: no camera file {value} (a number such as {value} chooses the camera of a "
                             "KITTI --calib file)")
        return None, value
    return Path(value), "02"


def _check_one_camera(args: argparse.Namespace, camera_file: Optional[Path]) -> None:
    given = [name for name, value in (("--K", args.K), ("--calib", args.calib), ("--camera", camera_file),
                                      ("--colmap", args.colmap)) if value is not None]
    if len(given) > 1:
        raise UsageError(f"{given[0]} and {given[1]} both give the camera: give one of --K, --calib, --camera FILE "
                         "and --colmap cameras.txt:ID")


def _read_camera_arg(path: Path, what: str) -> Camera:
    """The camera of a camera file (``--camera FILE``, or the file beside an image), named ``what`` in errors."""
    from ..cameras.files import read_camera_file

    try:
        return read_camera_file(path)
    except FileNotFoundError:
        raise MissingInputError(f"{what}: no file {path}") from None
    except (ValueError, TypeError) as exc:  # a COLMAP file of several cameras: choose on the command line
        raise UsageError(f"{what}: " + _one_line(exc).replace("choose one with camera_id",
                                                                "choose one with --colmap FILE:ID")) from None


def _read_colmap_arg(spec: str) -> Camera:
    from ..cameras.files import read_colmap_camera

    try:
        return read_colmap_camera(spec)
    except FileNotFoundError as exc:
        raise MissingInputError(f"--colmap: {_one_line(exc)}") from None
    except (ValueError, TypeError) as exc:
        raise UsageError(f"--colmap: {_one_line(exc)}") from None


def _command_camera(args: argparse.Namespace) -> tuple[Any, Optional[str]]:
    """The camera the command line gives every image (a Camera, a 3x3 K or None) and how it was given."""
    camera_file, kitti_camera = _camera_option(args)
    _check_one_camera(args, camera_file)
    if camera_file is not None:
        return _read_camera_arg(camera_file, "--camera"), f"--camera {camera_file}"
    if args.colmap is not None:
        return _read_colmap_arg(args.colmap), f"--colmap {args.colmap}"
    if args.K is not None:
        return args.K, "--K"
    if args.calib is not None and Path(args.calib).suffix.lower() != ".json":
        return read_calibration(args.calib, kitti_camera), f"--calib {args.calib}"
    return None, None


def _entry_camera(entry: ManifestEntry, root: Path, where: str) -> Any:
    """The camera of a manifest entry: its K (pinhole without a mask), else its source camera (any
    model, with its valid mask: ``ManifestEntry.source_camera``)."""
    if entry.camera_model == "pinhole" and entry.valid_mask is None:
        return _entry_K(entry, where)
    try:
        return entry.source_camera(root, where=f"{where}: {entry.image}")
    except FileNotFoundError as exc:
        raise MissingInputError(f"{where}: {entry.image}: {_one_line(exc)}") from None
    except (ValueError, TypeError) as exc:  # ManifestError: the message names the entry and the key
        raise UsageError(_one_line(exc)) from None


def _sidecar(image: Path) -> Optional[Path]:
    """The camera file beside an image: ``<stem>.camera.json``, ``.camera.yaml`` or ``.camera.yml``."""
    found = [q for q in (image.with_name(image.stem + s) for s in CAMERA_SIDECAR_SUFFIXES) if q.is_file()]
    if len(found) > 1:
        raise UsageError(f"{image}: {len(found)} camera files beside it ({', '.join(q.name for q in found)}): keep one")
    return found[0] if found else None


def _predict_inputs(args: argparse.Namespace) -> list[tuple[str, Path, Any, str]]:
    """(output name, image file, camera, where the camera comes from) of every image to predict, all checked before
    the model is built. The camera is a 3x3 K (pinhole: as given) or a ``patchwrap.cameras`` camera."""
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
    if args.calib is not None and not Path(args.calib).is_file():
        raise UsageError(f"--calib: no file {args.calib}")
    command_camera, command_label = _command_camera(args)
    calib_entries: dict[Path, ManifestEntry] = {}
    calib_manifest: Optional[tuple[list[ManifestEntry], Path]] = None
    if args.calib is not None and Path(args.calib).suffix.lower() == ".json":
        found = _json_calibration(Path(args.calib))
        if isinstance(found, tuple):
            calib_manifest = (list(found[0]), found[1])
            calib_entries = {(found[1] / e.image).resolve(): e for e in found[0]}
        else:
            command_camera, command_label = found, f"--calib {args.calib}"
    if plain and command_camera is None and calib_manifest is None \
            and any(not p.exists() and _sidecar(p) is None for p in plain):
        raise UsageError(GIVE_CAMERA)

    def given(path: Path) -> tuple[Any, Optional[str]]:
        """The camera the command line gives an image: one for all, or its --calib manifest entry's."""
        if command_camera is not None:
            return command_camera, command_label
        if path.resolve() in calib_entries:
            assert calib_manifest is not None
            where = f"--calib {args.calib}"
            return _entry_camera(calib_entries[path.resolve()], calib_manifest[1], where), where
        return None, None

    jobs: list[tuple[Path, Any, str]] = []
    for entries, root, where in manifests:
        chosen = [e for e in entries if pattern is None or fnmatch.fnmatch(e.image, pattern)]
        for e in chosen:
            path = root / e.image
            if not path.is_file():
                raise MissingInputError(f"{where}: no image {path}")
            camera, label = given(path)
            if camera is None:
                camera, label = _entry_camera(e, root, where), where
            jobs.append((path, camera, label))
    if plain:
        files = _image_files(plain, pattern)
        fallback: Optional[np.ndarray] = None
        uncamera: list[Path] = []
        for f in files:
            beside = _sidecar(f)
            if beside is not None:  # the image's own camera wins over the command line's
                jobs.append((f, _read_camera_arg(beside, f"camera file beside {f}"), str(beside)))
                continue
            camera, label = given(f)
            if camera is None and calib_manifest is not None:
                if fallback is None:
                    fallback = _single_K(calib_manifest[0], Path(args.calib), f"to {f}, which it does not list")
                camera, label = fallback, f"--calib {args.calib}"
            if camera is None:
                uncamera.append(f)
                continue
            jobs.append((f, camera, str(label)))
        if uncamera:
            names = ", ".join(str(f) for f in uncamera[:4]) + (", ..." if len(uncamera) > 4 else "")
            raise UsageError(f"{GIVE_CAMERA}; no camera for {_plural(len(uncamera), 'image')}: {names}")
    if not jobs:
        raise MissingInputError("no images to predict" + (f" matching --glob {pattern!r}" if pattern else ""))
    stems = _stems([p for p, _, _ in jobs])
    return [(stem, path, camera, label) for stem, (path, camera, label) in zip(stems, jobs)]


def _check_camera_fits(camera: Any, label: str, path: Any, size: tuple[int, int]) -> None:
    """A camera of another image size is the user's mistake: a UsageError naming the image and both sizes."""
    if isinstance(camera, Camera):
        if camera.image_size != size:
            raise UsageError(f"{label}: the camera is for images of {camera.width} x {camera.height} (W x H), but "
                             f"{path} is {size[1]} x {size[0]}; give the camera of this image (a resized image needs "
                             "camera.scaled)")
        return
    try:  # a K given on the command line (or in a manifest) for an image of another size
        check_intrinsics_fit(np.asarray(camera, dtype=np.float64), size)
    except ValueError as exc:
        raise UsageError(f"{path}: {exc}") from None


def _camera_record(camera: Any, size: tuple[int, int]) -> tuple[Optional[list], dict[str, Any]]:
    """(K as a list where the camera is pinhole, else None; the camera dict, as camera_from_dict reads it)."""
    if not isinstance(camera, Camera):
        K = np.asarray(camera, dtype=float)
        return K.tolist(), Pinhole.from_matrix(K, size).to_dict()
    return (camera.pinhole_K().tolist() if camera.is_pinhole else None), camera.to_dict()


def _finite_or_none(values: Iterable[float]) -> list[Optional[float]]:
    return [float(v) if math.isfinite(float(v)) else None for v in values]


def run_predict(args: argparse.Namespace) -> dict:
    _load_heavy()
    if args.demo == bool(args.images or args.manifest is not None):
        raise UsageError("give image files or folders (or --manifest), or --demo (not both)")
    if args.demo:
        from ..synthetic import demo_camera, render_scene

        if args.calib is not None:
            raise UsageError("--demo renders its own scene: give its camera with --K, --camera FILE or --colmap, "
                             "not --calib")
        camera, label = _command_camera(args)
        wrapper = _wrapper(args)
        if camera is None:
            camera, label = demo_camera(DEMO_SIZE, DEMO_HFOV_DEG), "demo"
        size = camera.image_size if isinstance(camera, Camera) else DEMO_SIZE
        kind = args.depth_kind or (camera.default_depth_kind if isinstance(camera, Camera) else "z")
        image_t, truth = render_scene(size, camera, depth_kind=kind)
        rgb = (image_t.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        jobs: Iterable[tuple[str, Any, np.ndarray, Optional[np.ndarray], Any, str, Any]] = [
            ("demo", image_t, rgb, truth.numpy(), camera, str(label), "the demo scene")]
        total = 1
        write_image(args.out / "demo_image.png", rgb)
    else:
        inputs = _predict_inputs(args)
        wrapper = _wrapper(args)
        jobs, total = _read_jobs(inputs), len(inputs)
    from tqdm import tqdm

    results = []
    for stem, image, rgb, truth, camera, label, path in tqdm(jobs, total=total, desc="predict", unit="image",
                                                            disable=total < 2):
        size = (int(rgb.shape[0]), int(rgb.shape[1]))
        _check_camera_fits(camera, label, path, size)
        t0 = time.perf_counter()
        pred = wrapper.predict(image, camera)
        seconds = time.perf_counter() - t0
        depth = np.asarray(pred.depth.cpu() if torch.is_tensor(pred.depth) else pred.depth)
        valid = np.asarray(pred.valid.cpu() if torch.is_tensor(pred.valid) else pred.valid)
        clipped = _save(args.out, stem, rgb, depth, valid, pred.layout, pred.depth_kind)
        K, camera_dict = _camera_record(camera, size)
        entry = {"image": stem, "K": K, "camera": camera_dict, "camera_source": label, "depth_kind": pred.depth_kind,
                 "layout": pred.layout.describe(), "valid_fraction": float(valid.mean()),
                 "predict_seconds": round(seconds, 4), "clipped_above_255.99m": clipped,
                 "patch_centers": [_finite_or_none(p.center) for p in pred.layout.patches]}
        if getattr(pred.layout, "is_ray", False):
            entry["patch_directions"] = [[float(v) for v in p.direction] for p in pred.layout.patches]
        if pred.patch_scales is not None:
            sc = pred.patch_scales
            entry["patch_scales"] = [float(v) for v in sc.scales]
            entry["overlaps"] = [{"patches": [int(i), int(j)] if j < len(sc.scales) else [int(i), "anchor"],
                                  "median_abs_log_difference_before": float(b), "after": float(a)}
                                 for (i, j), b, a in zip(sc.pairs, sc.before, sc.residuals)]
        if truth is not None:
            ok = valid & (truth > 0)
            rel = np.abs(depth[ok] - truth[ok]) / truth[ok]
            entry["abs_rel_vs_exact_depth"] = {"median": float(np.median(rel)), "p99": float(np.percentile(rel, 99))}
        results.append(entry)
    Ks = [r["K"] for r in results]
    kinds = {r["depth_kind"] for r in results}
    # "K": the one K of the run, or None where the images had different K or are not pinhole (each entry holds its
    # own camera); "depth_kind" likewise
    summary = {"K": Ks[0] if all(k == Ks[0] for k in Ks) else None,
               "depth_kind": next(iter(kinds)) if len(kinds) == 1 else None, "adapter": args.adapter,
               "method": args.method, "images": results}
    write_json(args.out / "summary.json", summary)
    return summary


def list_adapter_rows() -> list[tuple[str, str, str]]:
    """(name, first docstring line, default constraints) of every registered adapter."""
    from ..model.registry import get_adapter, list_adapters, plugin_errors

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

            # the pinhole demo takes run_demo's defaults; another camera is its camera= (evals.demo, issue 12)
            options = {} if args.camera == "pinhole" else {"camera": args.camera}
            if args.out is None:
                args.out = Path("outputs/demo" if args.camera == "pinhole" else f"outputs/demo_{args.camera}")
            summary = run_demo(args.out, seed_index=args.frame, **options)
            print(summary["report"])
            print(f"frame {summary['frame']} in {summary['seconds']:.1f} s; wrote {args.out}/report.md, summary.json, "
                  f"per_image.csv, figure_000_{summary['frame']}.png")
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
        print(_singular_counts(f"{entry['image']}: {entry['layout']}; {DEPTH_KIND_WORDS[entry['depth_kind']]}, "
                               f"valid {100 * entry['valid_fraction']:.1f}%, predict {entry['predict_seconds']:.2f} s"))
        if entry["clipped_above_255.99m"]:
            print(f"  {_plural(entry['clipped_above_255.99m'], 'pixel')} above 255.99 m clipped in the 16-bit PNG")
        if "abs_rel_vs_exact_depth" in entry:
            e = entry["abs_rel_vs_exact_depth"]
            print(f"  relative error vs the scene's exact depth: median {e['median']:.2e}, p99 {e['p99']:.2e}")
    kind = summary["depth_kind"]
    what = DEPTH_KIND_WORDS[kind] if kind else "each image's depth kind in summary.json"
    print(f"{_plural(len(summary['images']), 'image')}; wrote {args.out}/: <image>_depth.png (uint16, metres x 256; "
          f"{what}), <image>_depth.npy, <image>_color.png (layout drawn), summary.json (with each image's camera and "
          "depth kind)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
