"""The images ``predict`` reads: files and folders of photos (not depth maps), the camera file beside an image,
the images themselves and the names of their outputs."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Optional

import numpy as np

from .common import MissingInputError, UsageError, plural

__all__ = ["IMAGE_SUFFIXES", "CAMERA_SIDECAR_SUFFIXES", "image_files", "is_sidecar", "sidecar", "read_image",
           "output_stems"]

#: the picture files of a folder (single-channel 16-bit PNGs among them are depth maps, and skipped)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
#: A camera file beside an image: ``<stem>.camera.json`` (or .yaml / .yml) is the camera of ``<stem>.<ext>``.
CAMERA_SIDECAR_SUFFIXES = (".camera.json", ".camera.yaml", ".camera.yml")


def image_files(inputs: Sequence[Path], pattern: Optional[str] = None) -> list[Path]:
    """The images of files and folders named on the command line: a folder's picture files, without its depth maps
    (with a notice on stderr), or those matching ``pattern``; never the camera files beside them. A missing input,
    or none found, raises MissingInputError."""
    files: list[Path] = []
    skipped: list[Path] = []
    for item in inputs:
        if item.is_dir():
            if pattern is not None:  # the user chose: no filter (but the camera files beside the images)
                files += sorted(p for p in item.glob(pattern) if p.is_file() and not is_sidecar(p))
                continue
            for p in sorted(q for q in item.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES):
                (skipped if _is_depth_map(p) else files).append(p)
        elif item.is_file():
            if not is_sidecar(item):  # a shell glob (frames/*) names the camera files too: they are cameras
                files.append(item)
        else:
            raise MissingInputError(f"no image or folder {item}")
    if skipped:
        names = ", ".join(p.name for p in skipped[:4]) + (", ..." if len(skipped) > 4 else "")
        print(f"patchwrap: skipped {plural(len(skipped), 'single-channel 16-bit file')} (depth maps, not photos: "
              f"{names}); choose files with --glob PATTERN", file=sys.stderr)
    if not files:
        raise MissingInputError(f"no images found in {', '.join(map(str, inputs))}"
                                + (f" matching --glob {pattern!r}" if pattern else ""))
    return files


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


def is_sidecar(path: Path) -> bool:
    """A camera file beside an image (``<stem>.camera.json``, ...), never an image itself."""
    return path.name.lower().endswith(CAMERA_SIDECAR_SUFFIXES)


def sidecar(image: Path) -> Optional[Path]:
    """The camera file beside an image: ``<stem>.camera.json``, ``.camera.yaml`` or ``.camera.yml``."""
    found = [q for q in (image.with_name(image.stem + s) for s in CAMERA_SIDECAR_SUFFIXES) if q.is_file()]
    if len(found) > 1:
        raise UsageError(f"{image}: {len(found)} camera files beside it ({', '.join(q.name for q in found)}): keep one")
    return found[0] if found else None


def read_image(path: Path) -> tuple[np.ndarray, np.ndarray]:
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


def output_stems(paths: Sequence[Path]) -> list[str]:
    """Output names: the file stems, or (where two images share a stem) their paths joined by '_'."""
    stems = [p.stem for p in paths]
    if len(set(stems)) == len(stems):
        return stems
    return [str(p.with_suffix("")).strip("/").replace("/", "_") for p in paths]
