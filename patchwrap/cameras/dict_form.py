"""Cameras by name and in dict form: the model table, ``camera_from_dict`` (the manifests' camera blocks),
``as_camera`` (a K, dict or camera at the public boundary) and the cache key of a camera."""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Hashable, Mapping
from typing import Any, Optional

import numpy as np
import torch

from . import _checks
from .base import Camera
from .equirectangular import Equirectangular
from .fisheye import Fisheye
from .intrinsics import Intrinsics
from .mei import Mei
from .opencv import OpenCV
from .pinhole import Pinhole

#: Model name (``Camera.model``, the dict's "model") -> camera class.
CAMERA_MODELS: dict[str, type[Camera]] = {
    cls.model: cls for cls in (Pinhole, OpenCV, Fisheye, Mei, Equirectangular)
}


def camera_dict_fields(cls: type[Camera]) -> tuple[set[str], set[str]]:
    """(required, optional) keys of a camera dict of that model (besides "model").

    Convention: the model's dataclass fields without a default are required; equirectangular windows and
    max_angle are given in degrees (``lon_min_deg``, ..., ``max_angle_deg``); a mask is never a key.
    """
    if cls is Equirectangular:
        return {"width", "height"}, {f"{n}_deg" for n in cls._params} | {"max_angle_deg"}
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in ("mask", "max_angle")}
    required = {n for n, f in fields.items() if f.default is dataclasses.MISSING}
    return required, (set(fields) - required) | {"max_angle_deg"}


def _check_keys(model: str, d: Mapping[str, Any], required: set[str], optional: set[str]) -> None:
    unknown = sorted(set(d) - required - optional - {"model"})
    if model == "opencv_fisheye" and "alpha" in unknown:
        raise ValueError("camera dict key 'alpha' (skew) is not supported by model 'opencv_fisheye'; it must be absent")
    if unknown:
        raise ValueError(
            f"camera dict for model {model!r} has unknown key(s) {unknown}; expected keys: "
            f"{sorted(required)} and optionally {sorted(optional)}"
        )
    missing = sorted(required - set(d))
    if missing:
        raise ValueError(f"camera dict for model {model!r} is missing {missing} (finite numbers; width, height ints)")


def camera_from_dict(d: Mapping[str, Any]) -> Camera:
    """The camera of a dict {"model": name, "width", "height", parameters..., "max_angle_deg"?}.

    Convention: parameters named as the model's fields (pixels; distortion coefficients default to 0);
    angles in degrees: ``max_angle_deg`` and, for equirectangular, ``lon_min_deg``, ``lon_max_deg``,
    ``lat_min_deg``, ``lat_max_deg``. Reads the camera blocks of the data manifests. A mask is not a
    key (masks come from files). Unknown model or key, missing or non-finite parameter, fx <= 0 ->
    ValueError naming it.

    >>> import math
    >>> cam = camera_from_dict({"model": "opencv_fisheye", "width": 640, "height": 480, "fx": 200.0,
    ...                         "fy": 200.0, "cx": 319.5, "cy": 239.5, "k1": 0.01, "max_angle_deg": 95})
    >>> type(cam).__name__, cam.image_size, round(math.degrees(cam.max_angle), 6)
    ('Fisheye', (480, 640), 95.0)
    >>> camera_from_dict(cam.to_dict()).to_dict() == cam.to_dict()
    True
    """
    if not isinstance(d, Mapping):
        raise TypeError(f"camera dict must be a mapping with a 'model' key, got {type(d).__name__}")
    model = d.get("model")
    if model not in CAMERA_MODELS:
        raise ValueError(f"camera dict 'model' must be one of {', '.join(CAMERA_MODELS)}, got {model!r}")
    cls = CAMERA_MODELS[model]
    _check_keys(model, d, *camera_dict_fields(cls))
    kwargs: dict[str, Any] = {}
    for key, value in d.items():
        if key == "model":
            continue
        if key.endswith("_deg"):
            kwargs[key[: -len("_deg")]] = math.radians(_checks.real(value, f"camera dict {key!r}"))
        else:
            kwargs[key] = value
    return cls(**kwargs)


def as_camera(camera_or_K: Any, image_size: Optional[tuple[int, int]] = None, name: str = "camera") -> Camera:
    """A Camera from a Camera, a dict (``camera_from_dict``) or a 3x3 K / Intrinsics / tensor (-> Pinhole).

    Convention: image_size is (H, W); a K needs it; a camera or dict must match it when it is given.

    >>> cam = as_camera([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]], (480, 640))
    >>> type(cam).__name__, cam.image_size, cam.principal_point
    ('Pinhole', (480, 640), (319.5, 239.5))
    """
    size = None if image_size is None else _checks.image_size(image_size, "image_size")
    if isinstance(camera_or_K, Camera):
        camera = camera_or_K
    elif isinstance(camera_or_K, Mapping):
        camera = camera_from_dict(camera_or_K)
    elif isinstance(camera_or_K, (Intrinsics, np.ndarray, torch.Tensor, list, tuple)):
        if size is None:
            raise ValueError(f"{name}: a 3x3 K or Intrinsics needs image_size=(H, W) to become a camera")
        return Pinhole.from_matrix(camera_or_K, size)
    else:
        raise TypeError(f"{name} must be a Camera, a camera dict or a 3x3 K, got {type(camera_or_K).__name__}")
    if size is not None and camera.image_size != size:
        raise ValueError(f"{name} is for images of (H, W) = {camera.image_size}, but image_size is {size}")
    return camera


_INTRINSICS = ("fx", "fy", "cx", "cy")


def camera_cache_key(camera: Camera) -> tuple[Hashable, tuple[np.ndarray, ...]]:
    """(exact part, float arrays) of a camera for ``ToleranceCache``: the model, size, parameter names and a
    hash of the mask are exact; focal lengths and principal point are one array, the other parameters (xi,
    distortion, max_angle, a window) another, so each is compared relative to its own scale."""
    d = camera.to_dict()
    mask = camera.mask
    digest = None if mask is None else hashlib.blake2b(np.packbits(np.asarray(mask, bool)).tobytes() +
                                                       str(np.shape(mask)).encode(), digest_size=16).hexdigest()
    numeric = {k: float(v) for k, v in d.items() if k not in ("model", "width", "height") and
               isinstance(v, (int, float)) and not isinstance(v, bool)}
    intrinsics = [k for k in _INTRINSICS if k in numeric]
    others = sorted(k for k in numeric if k not in intrinsics)
    exact = (d["model"], camera.width, camera.height, tuple(intrinsics), tuple(others), digest)
    return exact, (np.array([numeric[k] for k in intrinsics]), np.array([numeric[k] for k in others]))
