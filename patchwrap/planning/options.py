"""``PlanOptions``: what a layout is planned from besides the image size, the camera and the model's constraints.

Built and checked once at the public boundary (``plan_layout``, ``PatchWrapper``, the CLI) and passed down as it
is; ``patchwrap.run.WrapperSettings`` extends it with the run's settings, so a wrapper holds one settings object.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field, field_validator

from ..options import (
    DEFAULT_DOWN,
    DEFAULT_FOV_PADDING,
    DEFAULT_UNDISTORT_FOV,
    METHODS,
    ROTATIONS,
    Method,
    Rotation,
    check_choice,
    check_max_patch_pixels,
    check_size,
    is_int,
)

if TYPE_CHECKING:
    from ..model.constraints import InputConstraints

__all__ = ["PlanOptions"]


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
        if num_patches is not None and (isinstance(num_patches, bool) or not is_int(num_patches) or num_patches < 1):
            raise ValueError(f"num_patches must be a positive integer or None, got {num_patches!r}")
        if focal is not None:
            if isinstance(focal, bool) or not isinstance(focal, (int, float)) or not math.isfinite(focal) or focal <= 0:
                raise ValueError(f"focal must be a finite number > 0 or None, got {focal!r}")
            if method == "crop":
                raise ValueError("focal is refused with method='crop': a crop keeps the image focal (f' = f); "
                                 "resize the image explicitly to change scale")
        if isinstance(rows, bool) or not is_int(rows) or rows < 1:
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
