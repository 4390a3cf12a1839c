"""The options of a plan and of a prediction: each name and value written once (plain Python: no torch, numpy or
pydantic, so the command line's help can read the defaults).

The string options are ``Literal`` types; where a tuple of their values is needed it is ``typing.get_args`` of
the type, so a value is never spelled twice. ``patchwrap.planning.options.PlanOptions`` holds a plan's options,
checked once with these checks.
"""

from __future__ import annotations

from typing import Any, Literal, get_args

__all__ = ["Method", "Rotation", "Align", "DepthKind", "InvalidDepth", "METHODS", "ROTATIONS", "ALIGN_MODES",
           "DEPTH_KINDS", "DEFAULT_DOWN", "DEFAULT_FOV_PADDING", "DEFAULT_UNDISTORT_FOV", "check_choice",
           "check_size", "check_max_patch_pixels", "is_int"]

#: How patches are taken: rotated patch cameras (the seed paper's method), integer crops, the whole image, or one
#: rectified pinhole view of a non-pinhole source.
Method = Literal["warp", "crop", "full", "undistort"]
#: How a pinhole source's patch camera is turned toward its centre: yaw then pitch (no roll), or the paper's order.
Rotation = Literal["upright", "paper"]
#: Per-patch scale alignment before the merge.
Align = Literal["none", "overlap", "anchor"]
#: What a depth value measures: z-depth, or the distance along the pixel's ray.
DepthKind = Literal["z", "distance"]
#: What to do with non-finite or non-positive model depth.
InvalidDepth = Literal["raise", "mask"]

METHODS: tuple[str, ...] = get_args(Method)
ROTATIONS: tuple[str, ...] = get_args(Rotation)
ALIGN_MODES: tuple[str, ...] = get_args(Align)
DEPTH_KINDS: tuple[str, ...] = get_args(DepthKind)

#: The source-frame "down" direction patches stand upright about: the camera's +y axis (gravity unknown).
DEFAULT_DOWN = (0.0, 1.0, 0.0)
#: The largest share of a patch allowed off a non-pinhole camera's valid pixels (pinhole sources: 0): at padding 0
#: rectangles cannot follow a fisheye's round edge (94% of the KITTI-360 frame's valid pixels, 99% at 0.25).
DEFAULT_FOV_PADDING = 0.25
#: The field of view, degrees, of the one rectified view of ``method="undistort"`` (the usual workaround).
DEFAULT_UNDISTORT_FOV = 120.0


def check_choice(value: Any, options: tuple[str, ...], name: str) -> str:
    """``value`` if it is one of ``options``, else a ValueError naming ``name`` and the choices."""
    if not isinstance(value, str) or value not in options:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, options))}, got {value!r}")
    return value


def check_size(size: Any, name: str) -> tuple[int, int]:
    """An (h, w) pair of positive integers."""
    try:
        h, w = size
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be an (h, w) pair of positive integers, got {size!r}") from None
    for v in (h, w):
        if isinstance(v, bool) or not is_int(v) or v < 1:
            raise ValueError(f"{name} must be an (h, w) pair of positive integers, got {size!r}")
    return int(h), int(w)


def check_max_patch_pixels(value: Any, name: str = "max_patch_pixels") -> Any:
    """``"auto"``, None (no bound) or a positive pixel count."""
    if value is None or value == "auto":
        return value
    if isinstance(value, bool) or not is_int(value) or value < 1:
        raise ValueError(f"{name} must be 'auto', None (no bound) or a positive pixel count, got {value!r}")
    return int(value)


def is_int(v: Any) -> bool:
    return isinstance(v, int) or type(v).__module__ == "numpy" and hasattr(v, "dtype") and v.dtype.kind in "iu"
