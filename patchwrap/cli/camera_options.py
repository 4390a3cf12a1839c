"""The camera of each image ``predict`` reads, from the command line (``--K``, ``--calib``, ``--camera FILE``,
``--colmap``), from a manifest entry or from the camera file beside the image.

The files are read by ``patchwrap.cameras.files`` and ``patchwrap.data.manifest``; this module picks which
applies and turns their errors into ``UsageError`` (``MissingInputError`` for a missing file) worded for the
command line. A camera is a 3x3 K (a pinhole as given) or a ``patchwrap.cameras`` camera.
"""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..cameras import Camera
from ..cameras.files import (
    intrinsics_from_json,
    kitti_camera_numbers,
    read_camera_file,
    read_colmap_camera,
    read_kitti_calibration,
)
from ..data.manifest import ManifestEntry, ManifestError, UnsupportedCameraError, read_manifest
from .common import MissingInputError, UsageError, one_line, plural

__all__ = ["GIVE_CAMERA", "read_calibration", "json_calibration", "single_K", "entry_K", "entry_camera",
           "load_manifest", "command_camera", "read_camera_arg"]

#: what a usage error says when an image has no camera
GIVE_CAMERA = ("give the camera: --K fx,fy,cx,cy, --calib FILE, --camera FILE, --colmap cameras.txt:ID or --manifest "
               "FILE (or a folder holding a manifest.json, or a <stem>.camera.json / .camera.yaml beside each image)")
#: a ``--camera`` value that names a KITTI camera of ``--calib`` (when no file has that name)
_KITTI_CAMERA_NUMBER = re.compile(r"\d{1,2}")


def read_calibration(path: Path, camera: str = "02") -> np.ndarray:
    """One K from a ``--calib`` file: KITTI ``calib_cam_to_cam.txt`` (``P_rect_<camera>``) or KITTI object
    calibration (``P<camera>:``) through ``patchwrap.cameras.files.read_kitti_calibration``, or JSON with ``"K"``
    (a dict, or a manifest whose entries all share one K). A file holding several cameras without the one asked
    for, a manifest with different K, or any other problem with the file raises ``UsageError``."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"--calib: no file {path}")
    if path.suffix.lower() == ".json":
        found = json_calibration(path)
        if isinstance(found, tuple):
            return single_K(list(found[0]), path, "to these images")
        return found
    try:
        return read_kitti_calibration(path, camera)
    except ValueError as exc:
        cameras = kitti_camera_numbers(path)
        wanted = f"{int(camera):02d}" if str(camera).isdigit() else str(camera)
        if cameras and wanted not in cameras:
            raise UsageError(f"--calib: {path} has no camera {camera!r}: it holds "
                             f"{plural(len(cameras), 'camera')} ({', '.join(cameras)}); choose one with --camera") from None
        raise UsageError(f"--calib: {exc}, and is not JSON with 'K'") from None


def json_calibration(path: Path) -> Any:
    """A ``--calib`` JSON: a list of entries with ``image`` -> a validated manifest (with its folder); else K (3, 3)
    of a dict / bare 3x3 / list of ``{"K"}`` entries that all share one (``cameras.files.intrinsics_from_json``)."""
    try:
        data = json.loads(path.read_text())
    except ValueError as exc:
        raise UsageError(f"--calib: {path} is not JSON with a 3x3 'K' ({type(exc).__name__}: {exc})") from None
    if isinstance(data, list) and data and all(isinstance(d, dict) and "image" in d for d in data):
        try:
            return read_manifest(path)
        except ManifestError as exc:
            raise UsageError(f"--calib: {exc}") from None
    try:
        Ks = intrinsics_from_json(data, path)
    except ValueError as exc:
        raise UsageError(f"--calib: {exc}") from None
    if not all(np.allclose(K, Ks[0]) for K in Ks[1:]):
        raise UsageError(f"--calib: {path} holds {len(Ks)} different K and does not say which applies "
                         "(no 'image' keys): give one with --K, or a manifest with 'image' per entry")
    return Ks[0]


def single_K(entries: Sequence[ManifestEntry], path: Path, why: str) -> np.ndarray:
    """The one K of a manifest used for images it does not list; refused when its entries differ."""
    Ks = [entry_K(e, f"--calib {path}") for e in entries]
    if all(np.allclose(K, Ks[0]) for K in Ks[1:]):
        return Ks[0]
    raise UsageError(f"--calib: {path} holds {len(entries)} cameras with different K and does not say which applies "
                     f"{why}: {_describe_choices(entries)}. Predict the manifest's own images (--manifest {path}, "
                     "or give the folder holding it), or give one K with --K")


def _describe_choices(entries: Sequence[ManifestEntry]) -> str:
    shown = [f"{e.image} (fx={e.pinhole_K()[0, 0]:.1f})" for e in entries[:8]]
    return ", ".join(shown) + (f", ... ({len(entries)} in all)" if len(entries) > 8 else "")


def entry_K(entry: ManifestEntry, where: str) -> np.ndarray:
    """The K of a pinhole manifest entry; another camera model is a UsageError (it has none)."""
    try:
        return entry.pinhole_K()
    except UnsupportedCameraError as exc:
        raise UsageError(f"{where}: {exc}") from None


def entry_camera(entry: ManifestEntry, root: Path, where: str) -> Any:
    """The camera of a manifest entry: its K where it is pinhole without a mask, else its source camera (any
    model, with its valid mask: ``ManifestEntry.source_camera``)."""
    if entry.camera_model == "pinhole" and entry.valid_mask is None:
        return entry_K(entry, where)
    try:
        return entry.source_camera(root, where=f"{where}: {entry.image}")
    except FileNotFoundError as exc:
        raise MissingInputError(f"{where}: {entry.image}: {one_line(exc)}") from None
    except (ValueError, TypeError) as exc:  # ManifestError: the message names the entry and the key
        raise UsageError(one_line(exc)) from None


def load_manifest(path: Path, what: str) -> tuple[list[ManifestEntry], Path]:
    """The entries of a manifest named on the command line (``what`` in errors) and the folder they are relative to."""
    try:
        manifest, root = read_manifest(path)
    except FileNotFoundError as exc:
        raise MissingInputError(f"{what}: {exc}") from None
    except ManifestError as exc:
        raise UsageError(f"{what}: {exc}") from None
    return list(manifest), root


def command_camera(args: argparse.Namespace) -> tuple[Any, Optional[str]]:
    """The camera the command line gives every image (a Camera, a 3x3 K or None) and how it was given."""
    camera_file, kitti_camera = _camera_option(args)
    _check_one_camera(args, camera_file)
    if camera_file is not None:
        return read_camera_arg(camera_file, "--camera"), f"--camera {camera_file}"
    if args.colmap is not None:
        return _read_colmap_arg(args.colmap), f"--colmap {args.colmap}"
    if args.K is not None:
        return args.K, "--K"
    if args.calib is not None and Path(args.calib).suffix.lower() != ".json":
        return read_calibration(args.calib, kitti_camera), f"--calib {args.calib}"
    return None, None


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
    """At most one of --K, --calib, --camera FILE and --colmap (argparse sees only --K and --calib as exclusive)."""
    given = [name for name, value in (("--K", args.K), ("--calib", args.calib), ("--camera", camera_file),
                                      ("--colmap", args.colmap)) if value is not None]
    if len(given) > 1:
        raise UsageError(f"{given[0]} and {given[1]} both give the camera: give one of --K, --calib, --camera FILE "
                         "and --colmap cameras.txt:ID")


def read_camera_arg(path: Path, what: str) -> Camera:
    """The camera of a camera file (``--camera FILE``, or the file beside an image), named ``what`` in errors."""
    try:
        return read_camera_file(path)
    except FileNotFoundError:
        raise MissingInputError(f"{what}: no file {path}") from None
    except (ValueError, TypeError) as exc:  # a COLMAP file of several cameras: choose on the command line
        raise UsageError(f"{what}: " + one_line(exc).replace("choose one with camera_id",
                                                             "choose one with --colmap FILE:ID")) from None


def _read_colmap_arg(spec: str) -> Camera:
    try:
        return read_colmap_camera(spec)
    except FileNotFoundError as exc:
        raise MissingInputError(f"--colmap: {one_line(exc)}") from None
    except (ValueError, TypeError) as exc:
        raise UsageError(f"--colmap: {one_line(exc)}") from None
