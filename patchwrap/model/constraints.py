"""What a depth model accepts: sizes, focal, camera input. Read by the planner and the pre/post-processing."""

from __future__ import annotations

from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

__all__ = ["InputConstraints"]


class InputConstraints(BaseModel):
    """Input rules of one depth model; validated once, then trusted by the core.

    - ``stride``: input sides must be multiples of it.
    - ``render_focal``: the focal (px) the network must see, for models whose metric scale belongs
      to their training camera; None = any f'.
    - ``canonical_focal``: the network's output is depth in a canonical camera of that focal; the core
      rescales it by f_effective / canonical_focal exactly once. It does not constrain f'.
    - ``aspect_range``: (min, max) of W / H, or None.
    - ``pixel_range``: (min, max) of h * w, or None.
    - ``pixel_budget``: the pixel count (h * w) the model was trained at, or None; when no ``patch_size`` is
      given, the planner keeps patches at or under it (and may lower f' to cover the image with them). An
      explicit ``patch_size`` or ``max_patch_pixels`` overrides it.
    - ``input_size``: a fixed (h, w) the network needs (inputs are resized keeping aspect and padded).
    - ``pad_value``: RGB in [0, 1] written where an input must be padded.
    - ``camera_input``: whether the network uses the patch K.

    How the network's output becomes metric z-depth, in this order (``patchwrap.model.model_input``; the
    adapters never resize or rescale depth themselves):

    - ``output_resize``: the output may have another size than the input while covering the same view
      (DPT on a 14-pixel ViT gives 16/14 of it, Depth Pro twice); it is interpolated to the input size
      with this mode, the family's own post-processing. None: any other size is an error.
    - ``output``: ``"depth"``, or ``"inverse"``: depth = 1 / max(inverse_scale x + inverse_shift, 1e-8).
    - ``canonical_focal``: then rescaled by f_in / canonical_focal (above).
    - ``depth_clamp``: (min, max) metric depth the family clamps its result to, or None.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    stride: int = Field(1, ge=1)
    render_focal: Optional[float] = Field(None, gt=0, allow_inf_nan=False)
    canonical_focal: Optional[float] = Field(None, gt=0, allow_inf_nan=False)
    aspect_range: Optional[tuple[float, float]] = None
    pixel_range: Optional[tuple[int, int]] = None
    pixel_budget: Optional[int] = Field(None, ge=1)
    input_size: Optional[tuple[int, int]] = None
    pad_value: tuple[float, float, float] = (0.0, 0.0, 0.0)
    camera_input: bool = False
    output_resize: Optional[Literal["bilinear", "bicubic"]] = None
    output: Literal["depth", "inverse"] = "depth"
    inverse_scale: float = Field(1.0, gt=0, allow_inf_nan=False)
    inverse_shift: float = Field(0.0, ge=0, allow_inf_nan=False)
    depth_clamp: Optional[tuple[float, float]] = None

    @field_validator("aspect_range")
    @classmethod
    def _check_aspect(cls, v: Optional[tuple[float, float]]) -> Optional[tuple[float, float]]:
        if v is not None and not (0 < v[0] <= v[1] < float("inf")):
            raise ValueError(f"aspect_range must be (min, max) with 0 < min <= max, got {v}")
        return v

    @field_validator("pixel_range")
    @classmethod
    def _check_pixels(cls, v: Optional[tuple[int, int]]) -> Optional[tuple[int, int]]:
        if v is not None and not (0 < v[0] <= v[1]):
            raise ValueError(f"pixel_range must be (min, max) pixel counts with 0 < min <= max, got {v}")
        return v

    @field_validator("depth_clamp")
    @classmethod
    def _check_clamp(cls, v: Optional[tuple[float, float]]) -> Optional[tuple[float, float]]:
        if v is not None and not (0 < v[0] < v[1] < float("inf")):
            raise ValueError(f"depth_clamp must be (min, max) metres with 0 < min < max < inf, got {v}")
        return v

    @field_validator("input_size")
    @classmethod
    def _check_input_size(cls, v: Optional[tuple[int, int]]) -> Optional[tuple[int, int]]:
        if v is not None and not (v[0] >= 1 and v[1] >= 1):
            raise ValueError(f"input_size must be (h, w) with positive sides, got {v}")
        return v

    @field_validator("pad_value")
    @classmethod
    def _check_pad(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(0.0 <= c <= 1.0 for c in v):
            raise ValueError(f"pad_value must be RGB in [0, 1], got {v}")
        return v

    @model_validator(mode="after")
    def _check_input_size_stride(self) -> InputConstraints:
        if self.input_size is not None and (self.input_size[0] % self.stride or self.input_size[1] % self.stride):
            raise ValueError(f"input_size {self.input_size} is not a multiple of stride {self.stride}")
        return self

    def size_violations(self, size: tuple[int, int]) -> list[str]:
        """Why a patch of size (h, w) cannot be fed as it is (empty when it can)."""
        h, w = size
        reasons = []
        if self.input_size is not None:
            if self.render_focal is not None and tuple(size) != tuple(self.input_size):
                reasons.append(f"a model with a fixed input_size {tuple(self.input_size)} and a render_focal sees that "
                               "focal only in patches of exactly input_size (a resize would change it)")
            return reasons
        if h % self.stride or w % self.stride:
            reasons.append(f"sides must be multiples of stride {self.stride}")
        if self.aspect_range is not None and not (self.aspect_range[0] - 1e-9 <= w / h <= self.aspect_range[1] + 1e-9):
            reasons.append(f"W/H = {w / h:.3f} outside aspect_range {self.aspect_range}")
        if self.pixel_range is not None and not (self.pixel_range[0] <= h * w <= self.pixel_range[1]):
            reasons.append(f"h*w = {h * w} outside pixel_range {self.pixel_range}")
        return reasons
