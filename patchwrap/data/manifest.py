"""The ``manifest.json`` schema of a data folder (docs/evaluation.md, "Data formats"), validated once with pydantic.

A manifest is a JSON list of entries ``{"image", "depth", "depth_scale", "K" | "camera", "depth_kind",
"valid_mask", "source"}``; paths are relative to the manifest's folder. A pinhole entry gives ``K`` (3x3) or
``"camera": {"model": "pinhole", "fx", "fy", "cx", "cy", ...}`` (``width`` and ``height`` optional: the image's
size). Any other camera of ``patchwrap.cameras`` gives a ``camera`` block read by
``patchwrap.cameras.camera_from_dict`` (models ``opencv``, ``opencv_fisheye``, ``mei``, ``equirectangular``;
parameters named as there, angles in degrees, ``width`` and ``height`` required) and usually
``"depth_kind": "distance"``; ``valid_mask`` is a PNG, non-zero where the camera sees the scene (an ego car
removed). ``ManifestEntry.source_camera(root)`` is the entry's camera, mask applied. ``read_manifest`` raises
``ManifestError`` (a ``ValueError``) naming the file, the entry and the key of the first problem; keys outside
the schema are ignored at the entry level, but a camera block holds only its model's keys.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Optional, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, RootModel, ValidationError, field_validator, model_validator

if TYPE_CHECKING:
    from ..cameras import Camera

__all__ = ["ManifestError", "UnsupportedCameraError", "ManifestEntry", "Manifest", "read_manifest",
           "SUPPORTED_CAMERA_MODELS"]

#: camera models a manifest's ``camera`` block may name (every model of ``patchwrap.cameras``)
SUPPORTED_CAMERA_MODELS = ("pinhole", "opencv", "opencv_fisheye", "mei", "equirectangular")

#: what a ``camera`` block becomes a ``Camera`` with when it gives no size (pinhole blocks only): checked only
_PLACEHOLDER_SIZE = 1


class ManifestError(ValueError):
    """A manifest that is not valid JSON or does not follow the schema; the message names entry and key."""


class UnsupportedCameraError(ManifestError):
    """``ManifestEntry.pinhole_K()`` of an entry whose camera is not pinhole: use ``source_camera(root)``."""


_CLASS_NAMES = ("Pinhole", "OpenCV", "Fisheye", "Mei", "Equirectangular")


def _camera_key(message: str) -> str:
    """The camera block's key a ``camera_from_dict`` error is about (``camera.<key>``), else ``camera``."""
    m = re.search(r"\b(?:" + "|".join(_CLASS_NAMES) + r")\.(\w+)", message)
    if m:
        key = m.group(1)
        return "camera." + ("max_angle_deg" if key == "max_angle" else key)
    m = re.search(r"\b(lon_min|lon_max|lat_min|lat_max)\b", message)  # windows: degrees in the block
    if m:
        return f"camera.{m.group(1)}_deg"
    m = re.search(r"camera dict (?:key )?'(\w+)'", message)
    if m:
        return f"camera.{m.group(1)}"
    return "camera"


class _CameraBlockError(ValueError):
    """A bad ``camera`` block: ``key`` is the dotted key (``camera.xi``) the message is about."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(message)
        self.key = key


def _build_camera(block: dict[str, Any], image_size: Optional[tuple[int, int]] = None) -> Camera:
    """The Camera of a ``camera`` block; a pinhole block without a size takes ``image_size`` (H, W)."""
    # _dict_fields: the keys each model takes (the table camera_from_dict checks them with)
    from ..cameras.models import CAMERA_MODELS, _dict_fields, camera_from_dict

    model = block.get("model")
    if model not in CAMERA_MODELS:
        raise _CameraBlockError("camera", f"'model' must be one of {', '.join(SUPPORTED_CAMERA_MODELS)}, got {model!r}")
    required, optional = _dict_fields(CAMERA_MODELS[model])
    d = dict(block)
    if model == "pinhole":  # a pinhole block may leave the size to the image
        for key, n in (("width", 1), ("height", 0)):
            if key not in d:
                d[key] = _PLACEHOLDER_SIZE if image_size is None else int(image_size[n])
    order = [f for f in CAMERA_MODELS[model]._params if f in required] + ["width", "height"]
    missing = [k for k in order if k in required and k not in d] + sorted(required - set(d) - set(order))
    if missing:
        more = f" (also missing: {', '.join('camera.' + k for k in missing[1:])})" if len(missing) > 1 else ""
        raise _CameraBlockError(f"camera.{missing[0]}", f"Field required for camera model {model!r}{more}")
    unknown = sorted(set(d) - required - optional - {"model"})
    if unknown:
        raise _CameraBlockError(f"camera.{unknown[0]}", f"not a key of camera model {model!r} (it takes "
                                                        f"{', '.join(sorted(required | optional))})")
    try:
        return camera_from_dict(d)
    except (TypeError, ValueError) as exc:
        raise _CameraBlockError(_camera_key(str(exc)), str(exc)) from None


class ManifestEntry(BaseModel):
    """One sample of a manifest."""

    model_config = ConfigDict(extra="ignore", frozen=True, populate_by_name=True)
    image: str = Field(min_length=1)
    depth: Optional[str] = None
    depth_scale: Optional[float] = Field(default=None, gt=0)
    K_: Optional[tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]] = Field(
        default=None, alias="K")
    camera: Optional[dict[str, Any]] = None
    depth_kind: Optional[Literal["z", "distance"]] = None
    valid_mask: Optional[str] = None
    source: Optional[str] = None

    @field_validator("K_")
    @classmethod
    def _check_K(cls, value: Any) -> Any:
        if value is None:
            return value
        from ..cameras.intrinsics import Intrinsics

        Intrinsics.from_matrix(np.asarray(value, dtype=np.float64))  # ValueError: focal <= 0, skew, last row
        return value

    @model_validator(mode="after")
    def _check_camera(self) -> ManifestEntry:
        if self.K_ is None and self.camera is None:
            raise ValueError("give 'K' (3x3) or a 'camera' block")
        if self.camera is not None:
            camera = _build_camera(self.camera)  # _CameraBlockError: read_manifest names its key
            if self.K_ is not None:
                if not camera.is_pinhole or camera.model != "pinhole":
                    raise ValueError(f"'K' and a {camera.model!r} camera block contradict each other: give one")
                if not np.allclose(camera.pinhole_K(), np.asarray(self.K_), rtol=1e-9, atol=1e-9):
                    raise ValueError("'K' and the pinhole camera block differ: give one")
        return self

    @property
    def K(self) -> Optional[np.ndarray]:
        """The 3x3 matrix as given (``None`` where the entry has a camera block only)."""
        return None if self.K_ is None else np.asarray(self.K_, dtype=np.float64)

    @property
    def camera_model(self) -> str:
        """The camera model's name ("pinhole" for a K)."""
        return "pinhole" if self.camera is None else str(self.camera["model"])

    @property
    def is_pinhole(self) -> bool:
        return self.camera_model == "pinhole"

    @property
    def kind_of_depth(self) -> str:
        """``depth_kind``, defaulting to "z" (pinhole folders)."""
        return self.depth_kind or "z"

    @property
    def camera_size(self) -> Optional[tuple[int, int]]:
        """(H, W) the camera block gives, or None (a K, or a pinhole block without a size: the image's)."""
        if self.camera is None or "width" not in self.camera or "height" not in self.camera:
            return None
        return int(self.camera["height"]), int(self.camera["width"])

    def pinhole_K(self) -> np.ndarray:
        """K (3, 3) float64 of a pinhole entry; any other camera model raises ``UnsupportedCameraError`` (use
        ``source_camera(root)``: every model works through it)."""
        if self.K_ is not None:
            return np.asarray(self.K_, dtype=np.float64)
        assert self.camera is not None
        if self.camera_model == "pinhole":
            c = self.camera
            return np.array([[float(c["fx"]), 0.0, float(c["cx"])], [0.0, float(c["fy"]), float(c["cy"])],
                             [0.0, 0.0, 1.0]])
        raise UnsupportedCameraError(
            f"{self.image}: camera model {self.camera_model!r} has no pinhole K: pinhole_K() is for pinhole entries; "
            "use ManifestEntry.source_camera(root) (a patchwrap.cameras camera that PatchWrapper.predict takes)")

    def source_camera(self, root: Union[str, Path], image_size: Optional[tuple[int, int]] = None,
                      where: Optional[str] = None) -> Camera:
        """The entry's ``patchwrap.cameras`` camera (a ``Pinhole`` for a K), with its ``valid_mask`` PNG applied.

        ``root``: the folder the entry's paths are relative to (``read_manifest``'s second value). ``image_size``
        (H, W): the image's size when the caller has read it; a K or a pinhole block without a size needs it (it
        is read from the image file otherwise), and a camera block of another size is refused. ``where`` names
        the entry in errors (default: its image). Raises ``ManifestError`` naming the key (``camera.width``,
        ``valid_mask``), ``FileNotFoundError`` for a missing file.
        """
        from ..cameras import Pinhole

        root = Path(root)
        where = where or self.image
        size = self.camera_size
        if image_size is not None:
            image_size = (int(image_size[0]), int(image_size[1]))
            if size is not None and size != image_size:
                raise ManifestError(f"{where}: key 'camera.width'/'camera.height': the camera block is for "
                                    f"{size[1]}x{size[0]} images, but the image is {image_size[1]}x{image_size[0]}")
        elif size is None:
            image_size = _read_size(root / self.image)
        size = size or image_size
        assert size is not None
        if self.camera is None:
            camera: Camera = Pinhole.from_matrix(self.pinhole_K(), size)
        else:
            try:
                camera = _build_camera(self.camera, size)
            except _CameraBlockError as exc:
                raise ManifestError(f"{where}: key '{exc.key}': {exc}") from None
        if self.valid_mask is not None:
            mask = _read_mask(root / self.valid_mask)
            if mask.shape != size:
                raise ManifestError(f"{where}: key 'valid_mask': {self.valid_mask} is {mask.shape[1]}x{mask.shape[0]}, "
                                    f"the camera's images are {size[1]}x{size[0]}")
            camera = camera.with_mask(mask)
        return camera


def _read_size(path: Path) -> tuple[int, int]:
    import cv2

    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot read image {path}")
    return int(img.shape[0]), int(img.shape[1])


def _read_mask(path: Path) -> np.ndarray:
    """A mask PNG as (H, W) bool: non-zero where the camera sees the scene (any channel)."""
    import cv2

    if not path.is_file():
        raise FileNotFoundError(f"valid mask not found: {path}")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"cannot read the valid mask {path}")
    return (raw > 0) if raw.ndim == 2 else (raw > 0).any(axis=-1)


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
    keys = [str(k) for k in loc if not isinstance(k, int)]  # tuple indices of K dropped
    key = ".".join(keys).replace("K_", "K")
    cause = (err.get("ctx") or {}).get("error")
    if isinstance(cause, _CameraBlockError):
        key, msg = cause.key, str(cause)
    else:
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
