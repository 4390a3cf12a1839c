"""The ``manifest.json`` schema of a data folder (``../shared/data/README.md``), validated once with pydantic.

A manifest is a JSON list of entries ``{"image", "depth", "depth_scale", "K" | "camera", "depth_kind",
"valid_mask", "source"}``; paths are relative to the manifest's folder. A pinhole entry gives ``K`` (3x3) or
``"camera": {"model": "pinhole", "fx", "fy", "cx", "cy", ...}``; other cameras give a ``camera`` block
(``"mei"``: unified model with ``xi``, ``k1``, ``k2``, ``p1``, ``p2``; ``"equirectangular"``: full sphere) and
usually ``"depth_kind": "distance"``. ``read_manifest`` raises ``ManifestError`` (a ``ValueError``) naming the
file, the entry and the key of the first problem; keys outside the schema are ignored.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, RootModel, ValidationError, field_validator, model_validator

__all__ = ["ManifestError", "UnsupportedCameraError", "PinholeCamera", "MeiCamera", "EquirectangularCamera",
           "ManifestEntry", "Manifest", "read_manifest", "SUPPORTED_CAMERA_MODELS"]

#: camera models the patch wrapper can run on today (the others are parsed, then refused by ``pinhole_K``)
SUPPORTED_CAMERA_MODELS = ("pinhole",)


class ManifestError(ValueError):
    """A manifest that is not valid JSON or does not follow the schema; the message names entry and key."""


class UnsupportedCameraError(ManifestError):
    """A valid entry whose camera model the wrapper does not support yet (only pinhole)."""


class _Camera(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)
    width: Optional[int] = Field(default=None, gt=0)
    height: Optional[int] = Field(default=None, gt=0)
    max_angle_deg: Optional[float] = Field(default=None, gt=0, le=180)


class PinholeCamera(_Camera):
    model: Literal["pinhole"]
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float


class MeiCamera(_Camera):
    """The unified (Mei) model of KITTI-360's fisheyes: a unit-sphere point shifted by ``xi``, then radial
    ``k1``, ``k2`` and tangential ``p1``, ``p2`` distortion, then the pinhole ``fx, fy, cx, cy``."""

    model: Literal["mei"]
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    xi: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0


class EquirectangularCamera(_Camera):
    """A full-sphere panorama: longitude along the width, latitude along the height."""

    model: Literal["equirectangular"]
    width: int = Field(gt=0)
    height: int = Field(gt=0)


Camera = Annotated[Union[PinholeCamera, MeiCamera, EquirectangularCamera], Field(discriminator="model")]


class ManifestEntry(BaseModel):
    """One sample of a manifest."""

    model_config = ConfigDict(extra="ignore", frozen=True, populate_by_name=True)
    image: str = Field(min_length=1)
    depth: Optional[str] = None
    depth_scale: Optional[float] = Field(default=None, gt=0)
    K_: Optional[tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]] = Field(
        default=None, alias="K")
    camera: Optional[Camera] = None
    depth_kind: Optional[Literal["z", "distance"]] = None
    valid_mask: Optional[str] = None
    source: Optional[str] = None

    @field_validator("K_")
    @classmethod
    def _check_K(cls, value: Any) -> Any:
        if value is None:
            return value
        from .camera import Intrinsics

        Intrinsics.from_matrix(np.asarray(value, dtype=np.float64))  # ValueError: focal <= 0, skew, last row
        return value

    @model_validator(mode="after")
    def _check_camera(self) -> ManifestEntry:
        if self.K_ is None and self.camera is None:
            raise ValueError("give 'K' (3x3) or a 'camera' block")
        if self.K_ is not None and self.camera is not None and self.camera.model != "pinhole":
            raise ValueError(f"'K' and a {self.camera.model!r} camera block contradict each other: give one")
        return self

    @property
    def K(self) -> Optional[np.ndarray]:
        """The 3x3 matrix as given (``None`` where the entry has a camera block only)."""
        return None if self.K_ is None else np.asarray(self.K_, dtype=np.float64)

    @property
    def camera_model(self) -> str:
        return "pinhole" if self.camera is None else self.camera.model

    @property
    def kind_of_depth(self) -> str:
        """``depth_kind``, defaulting to "z" (pinhole folders)."""
        return self.depth_kind or "z"

    def pinhole_K(self) -> np.ndarray:
        """K (3, 3) float64 of a pinhole entry; any other camera model raises ``UnsupportedCameraError``."""
        if self.K_ is not None:
            return np.asarray(self.K_, dtype=np.float64)
        cam = self.camera
        if isinstance(cam, PinholeCamera):
            return np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])
        assert cam is not None
        raise UnsupportedCameraError(
            f"{self.image}: camera model {cam.model!r} is not supported yet: only pinhole; "
            f"supported models: {', '.join(SUPPORTED_CAMERA_MODELS)} (non-pinhole cameras come with a later release)")


class Manifest(RootModel[list[ManifestEntry]]):
    """A whole manifest; ``root`` is the folder its paths are relative to (set by ``read_manifest``)."""

    def __iter__(self):  # type: ignore[override]
        return iter(self.root)

    def __len__(self) -> int:
        return len(self.root)

    def __getitem__(self, index: int) -> ManifestEntry:
        return self.root[index]


def _format_error(path: Path, data: Any, exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = list(err["loc"])
    where = str(path)
    if loc and isinstance(loc[0], int):
        index = loc.pop(0)
        image = data[index].get("image") if isinstance(data[index], dict) else None
        where += f": entry {index}" + (f" ({image})" if isinstance(image, str) else "")
    # drop the discriminator's tag ('camera', 'mei', 'xi' -> camera.xi) and tuple indices of K
    keys = [str(k) for k in loc if not isinstance(k, int)]
    if len(keys) >= 2 and keys[0] == "camera" and keys[1] in ("pinhole", "mei", "equirectangular"):
        keys.pop(1)
    key = ".".join(keys).replace("K_", "K")
    msg = err["msg"].removeprefix("Value error, ")
    more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
    return f"{where}: " + (f"key '{key}': " if key else "") + msg + more


def read_manifest(path: Union[str, Path]) -> tuple[Manifest, Path]:
    """The manifest at ``path`` (a ``manifest.json`` or the folder holding one) and the folder its paths are
    relative to. A missing file raises ``FileNotFoundError``; bad JSON or schema ``ManifestError``."""
    p = Path(path)
    if p.is_dir():
        p = p / "manifest.json"
    if not p.is_file():
        raise FileNotFoundError(f"no manifest {p}")
    try:
        data = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise ManifestError(f"{p} is not valid JSON: {exc}") from None
    if not isinstance(data, list) or not data:
        raise ManifestError(f"{p}: a manifest is a non-empty JSON list of entries, got {type(data).__name__}")
    for index, item in enumerate(data):
        if not isinstance(item, dict):
            raise ManifestError(f"{p}: entry {index} must be an object, got {type(item).__name__}")
    try:
        manifest = Manifest.model_validate(data)
    except ValidationError as exc:
        raise ManifestError(_format_error(p, data, exc)) from None
    return manifest, p.parent
