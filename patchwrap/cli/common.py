"""What the commands of ``patchwrap`` share: their errors, the parsers of option values and a few words.

Torch-free, as ``patchwrap --help`` needs: the two parsers that need numpy or torch (``--K``, ``--device``)
import them when they run, which is when a command runs.
"""

from __future__ import annotations

import argparse
import math
import re
from typing import TYPE_CHECKING, Optional

from ..options import DEFAULT_FOV_PADDING, DEFAULT_UNDISTORT_FOV

if TYPE_CHECKING:
    import numpy as np

__all__ = ["UsageError", "MissingInputError", "UNDISTORT_FOV_DEG", "FOV_PADDING", "DEMO_SIZE", "DEMO_HFOV_DEG",
           "plural", "singular_counts", "one_line", "parse_size", "parse_batch_size", "parse_max_pixels",
           "parse_positive_int", "parse_down", "parse_fov", "parse_device", "parse_K"]

#: ``--undistort-fov`` default.
UNDISTORT_FOV_DEG = DEFAULT_UNDISTORT_FOV
#: ``--padding`` default of non-pinhole cameras (shown in the help only).
FOV_PADDING = DEFAULT_FOV_PADDING
#: ``predict --demo``: the generated scene's (H, W) and horizontal field of view, degrees.
DEMO_SIZE = (375, 1242)
DEMO_HFOV_DEG = 100.0


class UsageError(ValueError):
    """An argument of the command that cannot be used: ``main`` reports it as ``patchwrap: error: ...``
    and returns 2, without a traceback. Nothing else is turned into an exit status."""


class MissingInputError(UsageError, FileNotFoundError):
    """An input image or folder (or data set) named on the command line does not exist."""


def plural(n: int, word: str, many: Optional[str] = None) -> str:
    """'1 image', '2 images', '1 patch', '3 patches'."""
    if n == 1:
        return f"{n} {word}"
    if many is None:
        many = word + ("es" if word.endswith(("ch", "sh", "s", "x")) else "s")
    return f"{n} {many}"


def singular_counts(text: str) -> str:
    """'1 patches' -> '1 patch' in a message built elsewhere (the layout's description)."""
    return re.sub(r"(?<![\d.])1 (patch|image|pixel)e?s\b", r"1 \1", text)


def one_line(exc: BaseException) -> str:
    """An exception's message on one line (a YAML parser's spans several)."""
    return " ".join(str(exc).split())


def parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().replace(",", "x").split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW, e.g. 300x450, got {text!r}") from None
    return h, w


def parse_batch_size(text: str) -> int | str:
    if text.strip().lower() == "auto":
        return "auto"
    return parse_positive_int(text)


def parse_max_pixels(text: str) -> int | str | None:
    t = text.strip().lower()
    if t in ("auto", "none"):
        return None if t == "none" else "auto"
    return parse_positive_int(text)


def parse_positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def parse_down(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(math.isfinite(v) for v in values) or not any(values):
        raise argparse.ArgumentTypeError(f"--down must be X,Y,Z: a finite non-zero gravity direction in the camera "
                                         f"frame (x right, y down, z forward), got {text!r}")
    return values  # type: ignore[return-value]


def parse_fov(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 1.0 <= value < 179.0:
        raise argparse.ArgumentTypeError(f"--undistort-fov must be degrees in [1, 179), got {text!r}")
    return value


def parse_device(text: str) -> str:
    import torch

    try:
        torch.device(text)
    except (RuntimeError, ValueError):
        raise argparse.ArgumentTypeError(f"not a torch device (cpu, cuda, cuda:1, mps, ...): {text!r}") from None
    return text


def parse_K(text: str) -> np.ndarray:
    """``--K``: fx,fy,cx,cy or the 9 values of a 3x3 matrix, row-major -> K (3, 3) float64, checked by Intrinsics."""
    import numpy as np

    from ..cameras.intrinsics import Intrinsics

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
