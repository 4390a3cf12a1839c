"""The options of a plan and of a prediction, each name and value written once, validated once (torch-free).

The string options are ``Literal`` types; where a tuple of their values is needed it is ``typing.get_args`` of
the type, so a value is never spelled twice. ``PlanOptions`` holds what a layout is planned from besides the
image size, the camera and the model's constraints: it is built (and checked) once, at the public boundary
(``plan_layout``, ``PatchWrapper``, the CLI, the training data set), and passed down as it is.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Literal, Optional, Union, get_args

from pydantic import BaseModel, ConfigDict, Field, field_validator

if TYPE_CHECKING:
    from .model.constraints import InputConstraints

__all__ = ["Method", "Rotation", "Align", "DepthKind", "InvalidDepth", "METHODS", "ROTATIONS", "ALIGN_MODES",
           "DEPTH_KINDS", "DEFAULT_DOWN", "DEFAULT_FOV_PADDING", "DEFAULT_UNDISTORT_FOV", "PlanOptions",
           "check_choice", "check_size", "check_max_patch_pixels"]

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
        if isinstance(v, bool) or not _is_int(v) or v < 1:
            raise ValueError(f"{name} must be an (h, w) pair of positive integers, got {size!r}")
    return int(h), int(w)


def check_max_patch_pixels(value: Any, name: str = "max_patch_pixels") -> Any:
    """``"auto"``, None (no bound) or a positive pixel count."""
    if value is None or value == "auto":
        return value
    if isinstance(value, bool) or not _is_int(value) or value < 1:
        raise ValueError(f"{name} must be 'auto', None (no bound) or a positive pixel count, got {value!r}")
    return int(value)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) or type(v).__module__ == "numpy" and hasattr(v, "dtype") and v.dtype.kind in "iu"


class PlanOptions(BaseModel):
    """What a layout is planned from besides the image size, the camera and the model's constraints.

    ``method``: see ``Method``; ``patch_size`` (h, w) or None (the planner chooses); ``num_patches`` per row or
    None; ``focal`` the patch focal f' or None; ``rows`` of patch centres (pinhole sources); ``padding`` the
    largest share of a patch outside the image (pinhole: default 0) or off the camera's valid pixels (other
    cameras: default ``DEFAULT_FOV_PADDING``); ``rotation`` (pinhole sources); ``max_patch_pixels`` the bound on a
    planned patch (``"auto"``: the constraints' pixel budget, else 0.5 Mpx with a note; None lifts it); ``down``
    the source-frame direction patches of non-pinhole sources stand upright about; ``undistort_fov`` degrees.

    Build it with ``PlanOptions.create(...)``, whose errors name the argument at fault and the expected form.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    method: Method = "warp"
    patch_size: Optional[tuple[int, int]] = None
    num_patches: Optional[int] = Field(None, ge=1)
    focal: Optional[float] = Field(None, gt=0, allow_inf_nan=False)
    rows: int = Field(1, ge=1)
    padding: Optional[float] = Field(None, ge=0.0, lt=1.0)
    rotation: Rotation = "upright"
    max_patch_pixels: Union[Literal["auto"], int, None] = "auto"
    down: tuple[float, float, float] = DEFAULT_DOWN
    undistort_fov: float = Field(DEFAULT_UNDISTORT_FOV, ge=1.0, lt=179.0)

    @field_validator("down")
    @classmethod
    def _down(cls, v):
        if not all(math.isfinite(x) for x in v) or not any(v):
            raise ValueError(f"down must be a finite non-zero 3-vector (gravity in the source frame), got {v!r}")
        return v

    @field_validator("max_patch_pixels")
    @classmethod
    def _max_pixels(cls, v):
        return check_max_patch_pixels(v)

    @field_validator("patch_size")
    @classmethod
    def _positive(cls, v):
        if v is not None and (v[0] < 1 or v[1] < 1):
            raise ValueError(f"patch_size must be (h, w) with positive sides, got {v}")
        return v

    @classmethod
    def create(cls, *, method: Any = "warp", patch_size: Any = None, num_patches: Any = None, focal: Any = None,
               rows: Any = 1, padding: Any = None, rotation: Any = "upright", max_patch_pixels: Any = "auto",
               down: Any = DEFAULT_DOWN, undistort_fov: Any = DEFAULT_UNDISTORT_FOV, **more: Any) -> PlanOptions:
        """Checked and normalised options (``more``: the fields of a subclass): a ValueError or TypeError names the
        argument and the expected form."""
        check_choice(method, METHODS, "method")
        check_choice(rotation, ROTATIONS, "rotation")
        if patch_size is not None:
            patch_size = check_size(patch_size, "patch_size")
        if num_patches is not None and (isinstance(num_patches, bool) or not _is_int(num_patches) or num_patches < 1):
            raise ValueError(f"num_patches must be a positive integer or None, got {num_patches!r}")
        if focal is not None:
            if isinstance(focal, bool) or not isinstance(focal, (int, float)) or not math.isfinite(focal) or focal <= 0:
                raise ValueError(f"focal must be a finite number > 0 or None, got {focal!r}")
            if method == "crop":
                raise ValueError("focal is refused with method='crop': a crop keeps the image focal (f' = f); "
                                 "resize the image explicitly to change scale")
        if isinstance(rows, bool) or not _is_int(rows) or rows < 1:
            raise ValueError(f"rows must be a positive integer, got {rows!r}")
        if padding is not None and (isinstance(padding, bool) or not isinstance(padding, (int, float))
                                    or not (0.0 <= padding < 1.0)):
            raise ValueError(f"padding must be a fraction in [0, 1) or None (0 for pinhole sources, "
                             f"{DEFAULT_FOV_PADDING} for other cameras), got {padding!r}")
        if method == "full" and any(v is not None for v in (patch_size, num_patches, focal)):
            raise ValueError("method='full' runs the model on the whole image: patch_size, num_patches and focal "
                             "must be None")
        return cls(method=method, patch_size=patch_size, num_patches=num_patches, focal=focal, rows=rows,
                   padding=padding, rotation=rotation, max_patch_pixels=max_patch_pixels, down=tuple(down),
                   undistort_fov=undistort_fov, **more)

    def check_constraints(self, constraints: InputConstraints) -> None:
        """Refuse a fixed ``patch_size`` that the model's constraints do not admit."""
        if self.patch_size is not None:
            problems = constraints.size_violations(self.patch_size)
            if problems:
                raise ValueError(f"patch_size {self.patch_size} breaks the model's constraints: {'; '.join(problems)}")

    def plan_options(self) -> PlanOptions:
        """Only the planning fields (a subclass's settings without the rest)."""
        if type(self) is PlanOptions:
            return self
        return PlanOptions(**{k: getattr(self, k) for k in PlanOptions.model_fields})
