"""The ``patchwrap`` argument parser, built by one small function per command, and the one fix argv needs first
(``join_negative_values``: ``--K -721.5,...``). Torch-free: ``patchwrap --help`` imports nothing heavy."""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .common import (
    DEMO_HFOV_DEG,
    DEMO_SIZE,
    FOV_PADDING,
    UNDISTORT_FOV_DEG,
    parse_batch_size,
    parse_device,
    parse_down,
    parse_fov,
    parse_K,
    parse_max_pixels,
    parse_positive_int,
    parse_size,
)

__all__ = ["build_parser", "join_negative_values", "DESCRIPTION", "MODEL_HELP", "DEMO_CAMERAS"]

DESCRIPTION = ("patchwrap: camera-consistent patch-based inference for monocular metric depth models. "
               "Run a depth model patch by patch on images (predict), score full / crop / warp on a data set (eval), "
               "run the bundled demo (demo), fine-tune on warped patches (finetune), or list the adapters (adapters).")

MODEL_HELP = ("model factory as module:factory, called with no arguments (the current directory is on the import "
              "path, as with python -m, so ./mymod.py is found as mymod)")
#: ``demo --camera``: the cameras the bundled street-world frame can be seen by
DEMO_CAMERAS = ("pinhole", "fisheye", "panorama")


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows '(default: X)' where a default means something (not for None, False or an existing mention)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        quiet = action.default is None or action.default is False or action.default == argparse.SUPPRESS
        if quiet or "default" in text or not action.option_strings:
            return text
        return super()._get_help_string(action) or text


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


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``patchwrap`` and its commands (``--help`` shows every default that means something)."""
    parser = argparse.ArgumentParser(prog="patchwrap", description=DESCRIPTION, formatter_class=_Formatter)
    parser.add_argument("--version", action="version", version=f"patchwrap {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_predict(sub)
    _add_adapters(sub)
    _add_demo(sub)
    _add_finetune(sub)
    _add_eval(sub)
    return parser


def _add_predict(sub: Any) -> None:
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
    _add_predict_inputs(p)
    _add_plan_options(p)
    _add_run_options(p)
    p.add_argument("--out", type=Path, default=Path("outputs/predict"), help="output folder")


def _add_predict_inputs(p: argparse.ArgumentParser) -> None:
    """What ``predict`` reads: the images, the model and the camera of each image."""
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
    cam.add_argument("--K", type=parse_K, metavar="FX,FY,CX,CY",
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


def _add_plan_options(p: argparse.ArgumentParser) -> None:
    """How ``predict`` plans the patches: the method, the depth kind and the patch cameras."""
    p.add_argument("--method", choices=["warp", "crop", "full", "undistort"], default="warp",
                   help="warp: rotated patch cameras (over the field of view of a non-pinhole camera); crop: plain "
                        "crops; full: the whole image at once (a non-pinhole image with the K of its on-axis "
                        "resolution); undistort: one rectified square pinhole view of --undistort-fov degrees, "
                        "merged back")
    p.add_argument("--depth-kind", choices=["z", "distance"], default=None,
                   help="depth written: z (along the optical axis) or distance (along each pixel's ray); default: "
                        "the camera's own, z for pinhole and OpenCV, distance for fisheye, MEI and panoramas (z is "
                        "undefined past 90 degrees off axis: such pixels are masked)")
    p.add_argument("--patch-size", type=parse_size, default=None, metavar="HxW",
                   help="patch size; default: the adapter's input size")
    p.add_argument("--num-patches", type=parse_positive_int, default=None,
                   help="patches per row; default: enough to cover the image")
    p.add_argument("--focal", type=float, default=None,
                   help="patch focal f' (warp and undistort); default: the image fy (a non-pinhole camera: its "
                        "on-axis pixels per radian), or the adapter's training focal")
    p.add_argument("--rows", type=parse_positive_int, default=1, help="rows of patches")
    p.add_argument("--padding", type=float, default=None,
                   help="extra overlap between patches, as a fraction (pinhole); for other cameras the share of a "
                        f"warp patch allowed outside the valid pixels; default: 0 for pinhole cameras, {FOV_PADDING} "
                        "for others")
    p.add_argument("--rotation", choices=["upright", "paper"], default="upright",
                   help="patch camera rotation: upright (no roll) or the paper's")
    p.add_argument("--down", type=parse_down, default="0,1,0", metavar="X,Y,Z",
                   help="gravity in the camera frame (x right, y down, z forward), e.g. from extrinsics or an IMU: "
                        "warp patches of a non-pinhole camera are upright with respect to it")
    p.add_argument("--undistort-fov", type=parse_fov, default=UNDISTORT_FOV_DEG, metavar="DEG",
                   help="field of view of the rectified view of --method undistort, degrees")


def _add_adapters(sub: Any) -> None:
    sub.add_parser("adapters", help="list the registered adapters and their default constraints",
                   formatter_class=_Formatter)


def _add_demo(sub: Any) -> None:
    dm = sub.add_parser("demo", help="the bundled street-world model on an unseen world frame: full vs crop vs "
                                     "warp on a 120-degree pinhole camera, or full vs undistort vs warp on a fisheye "
                                     "or a panorama; metrics and a figure", formatter_class=_Formatter)
    dm.add_argument("--out", type=Path, default=None,
                    help="output folder (default: outputs/demo, or outputs/demo_fisheye / outputs/demo_panorama)")
    dm.add_argument("--frame", type=int, default=0, help="which held-out world frame (0, 1, ...)")
    dm.add_argument("--camera", choices=DEMO_CAMERAS, default="pinhole",
                    help="the camera of the frame: the 120-degree pinhole camera the model was trained on, a "
                         "fisheye or a 360-degree panorama (the model never saw either)")


def _add_finetune(sub: Any) -> None:
    t = sub.add_parser("finetune", help="fine-tune a depth model on warped patches (a YAML or JSON config; "
                                        "under torchrun: DDP)", formatter_class=_Formatter)
    t.add_argument("config", type=Path, help="config file (see patchwrap.finetune.config and the README)")
    t.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in the config's out_dir")


def _add_eval(sub: Any) -> None:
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
    e.add_argument("--patch-size", type=parse_size, default=None, metavar="HxW",
                   help="patch size for crop and warp; default: the adapter's input size")
    e.add_argument("--num-patches", type=parse_positive_int, default=None,
                   help="patches per row; default: enough to cover the image")
    e.add_argument("--focal", type=float, default=None,
                   help="patch focal f' for warp and undistort; default: the image fy (a non-pinhole camera: its "
                        "on-axis pixels per radian)")
    e.add_argument("--undistort-fov", type=parse_fov, default=UNDISTORT_FOV_DEG, metavar="DEG",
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


def _add_run_options(parser: argparse.ArgumentParser) -> None:
    """How the model runs: options shared by ``predict`` and ``eval``."""
    parser.add_argument("--batch-size", type=parse_batch_size, default="auto",
                        help="patches per model call, or auto: as many as keep a call under 2 Mpx of network input")
    parser.add_argument("--max-patch-pixels", type=parse_max_pixels, default="auto",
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
    parser.add_argument("--device", type=parse_device, default=None,
                        help="torch device (cpu, cuda, cuda:1, ...); default: where the model is")


_NUMBER_LIST = re.compile(r"^-\s*[\d.][\d.eE+-]*(\s*,\s*-?\s*[\d.][\d.eE+-]*)*$")
_VALUE_OPTIONS_WITH_NUMBERS = ("--K", "--down")


def join_negative_values(argv: Sequence[str]) -> list[str]:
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
