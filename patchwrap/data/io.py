"""Atomic file writing and depth maps as images."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, Optional

import cv2
import numpy as np

__all__ = ["atomic_write", "write_depth_png", "write_json", "write_npy", "colorize_depth", "inverse_depth_range",
           "write_image"]


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` then move the finished file onto ``path``: readers never see half a file.

    The file gets the mode a plain ``open(path, "w")`` would give it, 0o666 & ~umask (``tempfile`` creates
    its files 0o600).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _umask() -> int:
    """The process umask: from /proc where Linux gives it, else by setting it and putting it back (Python
    has no plain getter)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _imwrite(image: np.ndarray) -> Callable[[str], None]:
    def write(tmp: str) -> None:
        if not cv2.imwrite(tmp, image):
            raise OSError(f"OpenCV could not write {tmp}")

    return write


def write_depth_png(path, depth: np.ndarray, scale: float = 256.0) -> int:
    """Depth (H, W) metres as a 16-bit PNG of value depth x scale (KITTI: 256), 0 = invalid.

    Depths above 65535 / scale (255.99 m for KITTI's 256) are clipped; returns how many were.
    """
    value = np.nan_to_num(depth, nan=0.0, posinf=0.0) * scale + 0.5
    clipped = int((value > 65535).sum())
    atomic_write(path, _imwrite(np.clip(value, 0, 65535).astype(np.uint16)))
    return clipped


def write_image(path, rgb: np.ndarray) -> Path:
    """An (H, W, 3) uint8 RGB image (PNG or JPEG by suffix)."""
    return atomic_write(path, _imwrite(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)))


def write_npy(path, array: np.ndarray) -> Path:
    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            np.save(fh, array)

    return atomic_write(path, write)


def write_json(path, data: Any) -> Path:
    def write(tmp: str) -> None:
        with open(tmp, "w") as fh:
            json.dump(data, fh, indent=2)
            fh.write("\n")

    return atomic_write(path, write)


def inverse_depth_range(depth: np.ndarray, valid: np.ndarray) -> Optional[tuple[float, float]]:
    """The 2nd and 98th percentiles of inverse depth (1/m) over the valid pixels, None when none is valid:
    ``colorize_depth``'s default scale, and the shared scale of maps drawn beside one another."""
    if not valid.any():
        return None
    inv = (1.0 / np.maximum(depth[valid], 1e-6)).astype(np.float32)
    lo, hi = np.percentile(inv, [2, 98])
    return lo, hi  # numpy float64 scalars: the colour map is computed in float64 with them


def colorize_depth(depth: np.ndarray, valid: np.ndarray, *,
                   inv_range: Optional[tuple[float, float]] = None) -> np.ndarray:
    """Inverse-depth colour map (near = bright, OpenCV's MAGMA) as (H, W, 3) uint8 RGB, black where not valid.

    ``inv_range`` = (lo, hi) in 1/m maps lo to dark and hi to bright (values beyond are clipped); by default
    ``inverse_depth_range`` of the map itself. Give several maps one ``inv_range`` to draw them on one scale.
    """
    out = np.zeros((*depth.shape, 3), np.uint8)
    if not valid.any():
        return out
    if inv_range is None:
        inv_range = inverse_depth_range(depth, valid)
    lo, hi = inv_range
    inv = np.zeros(depth.shape, dtype=np.float32)
    inv[valid] = 1.0 / np.maximum(depth[valid], 1e-6)
    norm = np.clip((inv - lo) / max(hi - lo, 1e-12), 0, 1)
    colored = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    out[valid] = cv2.cvtColor(colored, cv2.COLOR_BGR2RGB)[valid]
    return out
