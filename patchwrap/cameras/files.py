"""Camera files as patchwrap cameras: COLMAP ``cameras.txt``, OpenCV and ROS calibrations, KITTI-360 fisheye yaml.

Every reader turns its file into patchwrap's camera dict form and builds the camera with
:func:`patchwrap.cameras.camera_from_dict`, so the checks on the parameters live in one place; this module
checks the file's own structure and says which file, key or line is wrong. Pixel convention of the result
(docs/conventions.md): pixel centres at integer coordinates, camera frame x right, y down, z forward. A missing file
raises FileNotFoundError, anything malformed ValueError.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Optional, Union

import cv2
import numpy as np
import yaml

from .models import Camera, camera_from_dict

__all__ = [
    "COLMAP_MODELS",
    "read_camera_file",
    "read_colmap_camera",
    "read_colmap_cameras",
    "read_kitti360_calibration",
    "read_opencv_calibration",
]

PathLike = Union[str, os.PathLike]

#: COLMAP model name -> (its parameter names in cameras.txt order, the patchwrap model it maps to exactly).
#: "f" is one focal length for both axes; COLMAP's SIMPLE_RADIAL "k" and RADIAL "k1, k2" are OpenCV's k1, k2;
#: SIMPLE_RADIAL_FISHEYE / RADIAL_FISHEYE (theta_d = theta (1 + k1 theta^2 + k2 theta^4)) are Kannala-Brandt
#: with the higher coefficients 0.
COLMAP_MODELS: dict[str, tuple[tuple[str, ...], str]] = {
    "SIMPLE_PINHOLE": (("f", "cx", "cy"), "pinhole"),
    "PINHOLE": (("fx", "fy", "cx", "cy"), "pinhole"),
    "SIMPLE_RADIAL": (("f", "cx", "cy", "k1"), "opencv"),
    "RADIAL": (("f", "cx", "cy", "k1", "k2"), "opencv"),
    "OPENCV": (("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"), "opencv"),
    "FULL_OPENCV": (("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), "opencv"),
    "OPENCV_FISHEYE": (("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4"), "opencv_fisheye"),
    "SIMPLE_RADIAL_FISHEYE": (("f", "cx", "cy", "k1"), "opencv_fisheye"),
    "RADIAL_FISHEYE": (("f", "cx", "cy", "k1", "k2"), "opencv_fisheye"),
}

_CAMERA_MATRIX_KEYS = ("camera_matrix", "K")
_DISTORTION_KEYS = ("distortion_coefficients", "dist_coeffs", "D")
_DISTORTION_MODEL_KEYS = ("distortion_model", "model")
_WIDTH_KEYS = ("image_width", "width")
_HEIGHT_KEYS = ("image_height", "height")
_RADTAN_NAMES = ("plumb_bob", "rational_polynomial", "opencv", "radtan", "radial-tangential", "pinhole")
_FISHEYE_NAMES = ("equidistant", "fisheye", "opencv_fisheye", "kannala_brandt")
_OPENCV_COEFFICIENTS = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
_ACCEPTED_FORMS = (
    "a patchwrap camera dict with a 'model' key (JSON or YAML), "
    "an OpenCV or ROS calibration with 'camera_matrix' or 'K' (JSON, YAML or OpenCV FileStorage YAML), "
    "a KITTI-360 fisheye yaml with 'model_type: MEI', "
    "or a COLMAP cameras.txt"
)


def read_colmap_cameras(path: PathLike) -> dict[int, Camera]:
    """Every camera of a COLMAP ``cameras.txt``, by camera id.

    Lines are ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``; ``#`` starts a comment. The models of
    :data:`COLMAP_MODELS` map exactly onto pinhole, opencv or opencv_fisheye; any other (FOV,
    THIN_PRISM_FISHEYE, ...) raises ValueError. COLMAP puts the centre of the top-left pixel at (0.5, 0.5)
    (its camera_models.h: the upper-left image corner is (0, 0)), patchwrap at (0, 0): the principal point
    becomes (cx - 0.5, cy - 0.5); focal lengths and distortion are unchanged.
    """
    p = _existing_file(path, "COLMAP cameras file")
    return _parse_colmap(_read_text(p), p)


def read_colmap_camera(spec: PathLike) -> Camera:
    """One camera of a COLMAP ``cameras.txt``, named as on the command line: ``path/cameras.txt:ID``.

    The ``:ID`` suffix may be left out when the file holds a single camera. Pixel convention as in
    :func:`read_colmap_cameras` (principal point shifted by -0.5).
    """
    path, camera_id = _split_colmap_spec(spec)
    p = _existing_file(path, "COLMAP cameras file")
    return _select_colmap(_parse_colmap(_read_text(p), p), p, camera_id, how=f"as {p}:ID")


def read_opencv_calibration(path: PathLike) -> Camera:
    """The camera of an OpenCV-style calibration: camera matrix, distortion coefficients and image size.

    Reads a ROS ``camera_info`` YAML (``image_width``, ``image_height``, ``camera_matrix`` {rows, cols,
    data}, ``distortion_model`` plumb_bob | rational_polynomial | equidistant, ``distortion_coefficients``
    {data}), an OpenCV FileStorage YAML (a ``%YAML:1.0`` header or ``!!opencv-matrix`` nodes, as OpenCV 4
    and 5 write them; read with cv2.FileStorage) and JSON with the same keys. Accepted keys:
    ``camera_matrix`` or ``K`` (3x3 as {rows, cols, data}, nested or flat 9 numbers; no skew);
    ``distortion_coefficients``, ``dist_coeffs`` or ``D``; ``image_width`` and ``image_height`` or
    ``width`` and ``height`` (required); optionally ``distortion_model`` or ``model``. Coefficients are in
    OpenCV's order (k1, k2, p1, p2[, k3[, k4, k5, k6]]) -> model opencv; with a fisheye model (equidistant,
    fisheye, opencv_fisheye, kannala_brandt) exactly 4 are Kannala-Brandt's k1..k4 -> opencv_fisheye. No
    coefficients (key absent or empty) and no fisheye model -> pinhole. OpenCV's 12- and 14-coefficient
    forms are read when their thin-prism and tilt terms are 0. The principal point is taken as written:
    OpenCV and ROS centre pixels at integer coordinates.
    """
    p = _existing_file(path, "OpenCV calibration")
    return _camera_from_calibration(_load_mapping(p, _read_text(p)), p)


def read_kitti360_calibration(path: PathLike, *, max_angle_deg: Optional[float] = None) -> Camera:
    """The MEI (unified omnidirectional) camera of a KITTI-360 fisheye ``image_02.yaml`` / ``image_03.yaml``.

    Keys (OpenCV FileStorage YAML): ``model_type: MEI``, ``image_width``, ``image_height``,
    ``mirror_parameters`` {xi}, ``distortion_parameters`` {k1, k2, p1, p2}, ``projection_parameters``
    {gamma1, gamma2, u0, v0}; gamma1 and gamma2 are fx and fy, (u0, v0) the principal point, taken as
    written (cv2.omnidir's convention: pixel centres at integer coordinates). ``max_angle_deg`` is the
    half-angle of the image circle; None keeps the limit of the calibration itself (the MEI fold at
    arccos(-1/xi), 116.9 deg for image_02), although the real image_02 lens sees nothing beyond 100 deg
    (docs/cameras.md): pass 100 for KITTI-360's own frames.
    """
    p = _existing_file(path, "KITTI-360 calibration")
    return _camera_from_kitti360(_load_mapping(p, _read_text(p)), p, max_angle_deg)


def read_camera_file(path: PathLike, *, camera_id: Optional[int] = None) -> Camera:
    """The camera of a ``--camera FILE``, whatever its form, told apart by content.

    Accepted: a patchwrap camera dict (JSON or YAML with ``model``: see camera_from_dict), an OpenCV or ROS
    calibration (``camera_matrix`` or ``K``: :func:`read_opencv_calibration`), a KITTI-360 fisheye yaml
    (``model_type: MEI``: :func:`read_kitti360_calibration`, with the calibration's own angle limit) or a
    COLMAP ``cameras.txt`` (:func:`read_colmap_cameras`; ``camera_id`` picks one camera, and may be left
    out when the file holds one). Anything else raises ValueError listing these forms.
    """
    p = _existing_file(path, "camera file")
    text = _read_text(p)
    if _looks_like_colmap(text):
        return _select_colmap(_parse_colmap(text, p), p, camera_id, how="with camera_id")
    if camera_id is not None:
        raise ValueError(f"{p}: camera_id={camera_id!r} applies to a COLMAP cameras.txt only, and this file is not one")
    data = _load_mapping(p, text)
    if "model_type" in data:
        return _camera_from_kitti360(data, p, None)
    if any(key in data for key in _CAMERA_MATRIX_KEYS):
        return _camera_from_calibration(data, p)
    if "model" in data:
        return _camera_from_patchwrap_dict(data, p)
    keys = ", ".join(repr(str(k)) for k in data) or "none"
    raise ValueError(f"{p} is not a camera file this reader knows (keys: {keys}); accepted: {_ACCEPTED_FORMS}")


def _existing_file(path: PathLike, what: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what} not found: {p}")
    return p


def _read_text(p: Path) -> str:
    try:
        return p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{p} is not a text file; accepted: {_ACCEPTED_FORMS}") from None


def _build(d: dict[str, Any], p: Path) -> Camera:
    try:
        return camera_from_dict(d)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{p}: {exc}") from None


def _camera_from_patchwrap_dict(data: Mapping[str, Any], p: Path) -> Camera:
    """camera_from_dict on a file's dict; a parameter written as a numeric string (YAML 1.1 reads 1e-5 as one) is a number."""
    d = dict(data)
    for key, value in d.items():
        if key not in ("model", "width", "height") and isinstance(value, str) and _maybe_float(value) is not None:
            d[key] = _maybe_float(value)
    return _build(d, p)


def _looks_like_colmap(text: str) -> bool:
    """True for COLMAP's header comment or a first data line ``<integer id> <MODEL NAME> ...``."""
    if "# Camera list" in text:
        return True
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tokens = line.split()
        return len(tokens) >= 2 and tokens[0].isdigit() and re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", tokens[1]) is not None
    return False


def _parse_colmap(text: str, p: Path) -> dict[int, Camera]:
    supported = ", ".join(COLMAP_MODELS)
    cameras: dict[int, Camera] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        where = f"{p}, line {number}"
        tokens = line.split()
        if len(tokens) < 4:
            raise ValueError(f"{where}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...', got {raw.strip()!r}")
        try:
            camera_id, width, height = int(tokens[0]), int(tokens[2]), int(tokens[3])
        except ValueError:
            raise ValueError(
                f"{where}: CAMERA_ID, WIDTH and HEIGHT must be integers ('CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'), "
                f"got {raw.strip()!r}"
            ) from None
        model = tokens[1].upper()
        if model not in COLMAP_MODELS:
            raise ValueError(f"{where}: COLMAP camera model {tokens[1]!r} is not supported (supported: {supported})")
        names, target = COLMAP_MODELS[model]
        if len(tokens) - 4 != len(names):
            raise ValueError(
                f"{where}: {model} takes {len(names)} parameters ({', '.join(names)}), got {len(tokens) - 4}: {raw.strip()!r}"
            )
        try:
            values = dict(zip(names, (float(t) for t in tokens[4:])))
        except ValueError:
            raise ValueError(f"{where}: {model} parameters must be numbers ({', '.join(names)}), got {raw.strip()!r}") from None
        if camera_id in cameras:
            raise ValueError(f"{where}: camera id {camera_id} appears twice")
        if "f" in values:
            f = values.pop("f")
            values = {"fx": f, "fy": f, **values}
        values["cx"] -= 0.5
        values["cy"] -= 0.5
        try:
            cameras[camera_id] = camera_from_dict({"model": target, "width": width, "height": height, **values})
        except ValueError as exc:
            raise ValueError(f"{where} (camera {camera_id}, {model}): {exc}") from None
    return cameras


def _split_colmap_spec(spec: PathLike) -> tuple[Path, Optional[int]]:
    """``path:ID`` -> (path, ID); a spec that is an existing file, or has no numeric suffix, has no ID."""
    text = os.fspath(spec)
    match = re.fullmatch(r"(.+):(\d+)", text)
    if match is None or Path(text).is_file():
        return Path(text), None
    return Path(match.group(1)), int(match.group(2))


def _select_colmap(cameras: dict[int, Camera], p: Path, camera_id: Optional[int], *, how: str) -> Camera:
    ids = ", ".join(str(i) for i in sorted(cameras))
    if camera_id is None:
        if len(cameras) == 1:
            return next(iter(cameras.values()))
        if not cameras:
            raise ValueError(f"{p} holds no COLMAP camera line ('CAMERA_ID MODEL WIDTH HEIGHT PARAMS...')")
        raise ValueError(f"{p} holds {len(cameras)} COLMAP cameras (ids {ids}); choose one {how}")
    if isinstance(camera_id, bool) or not isinstance(camera_id, (int, np.integer)):
        raise ValueError(f"camera_id must be an integer COLMAP camera id, got {camera_id!r}")
    if int(camera_id) not in cameras:
        raise ValueError(f"{p} has no COLMAP camera {camera_id} (ids: {ids or 'none'})")
    return cameras[int(camera_id)]


def _load_mapping(p: Path, text: str) -> Mapping[str, Any]:
    """The top-level mapping of a JSON, plain YAML or OpenCV FileStorage YAML file."""
    head = text.lstrip()
    if p.suffix.lower() == ".json" or head.startswith("{"):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{p} is not valid JSON: {exc}") from None
    elif head.startswith("%YAML:") or "!!opencv-" in text:
        data = _read_filestorage(p, text)
    else:
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ValueError(f"{p} is not valid YAML: {exc}") from None
    if not isinstance(data, Mapping):
        raise ValueError(f"{p} does not hold a mapping of keys (got {type(data).__name__}); accepted: {_ACCEPTED_FORMS}")
    return data


def _read_filestorage(p: Path, text: str) -> dict[str, Any]:
    """An OpenCV FileStorage YAML as plain Python values; an ``!!opencv-matrix`` becomes {rows, cols, dt, data}."""
    try:
        storage = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except (cv2.error, SystemError) as exc:
        cause = exc.__cause__ if isinstance(exc, SystemError) and exc.__cause__ is not None else exc
        message = str(cause).strip().splitlines()[-1] if str(cause).strip() else type(cause).__name__
        raise ValueError(f"{p} is not a valid OpenCV FileStorage YAML: {message}") from None
    try:
        if not storage.isOpened():
            raise ValueError(f"{p} is not a valid OpenCV FileStorage YAML")
        root = storage.root()
        return _node_value(root) if root.isMap() else {}
    finally:
        storage.release()


def _node_value(node: Any) -> Any:
    if node.isMap():
        return {key: _node_value(node.getNode(key)) for key in node.keys()}
    if node.isSeq():
        return [_node_value(node.at(i)) for i in range(node.size())]
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return node.real()
    if node.isString():
        return node.string()
    return None


def _camera_from_calibration(data: Mapping[str, Any], p: Path) -> Camera:
    k_key = _first_key(data, _CAMERA_MATRIX_KEYS)
    if k_key is None:
        raise ValueError(f"{p} has no camera matrix: give one of {', '.join(_CAMERA_MATRIX_KEYS)} (3x3)")
    K = _numbers(data[k_key], p, k_key)
    if K.size != 9:
        raise ValueError(f"{p}: {k_key} must be a 3x3 matrix (9 numbers), got {K.size} numbers")
    K = K.reshape(3, 3)
    if K[0, 1] != 0.0:
        raise ValueError(
            f"{p}: {k_key} has skew {K[0, 1]} at row 0, column 1; only [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] is supported"
        )
    if K[1, 0] != 0.0 or np.any(K[2] != (0.0, 0.0, 1.0)):
        raise ValueError(f"{p}: {k_key} must have the form [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    width = _size(data, _WIDTH_KEYS, p)
    height = _size(data, _HEIGHT_KEYS, p)
    model_key = _first_key(data, _DISTORTION_MODEL_KEYS)
    model_name = data[model_key] if model_key is not None else None
    if model_name is not None and not isinstance(model_name, str):
        raise ValueError(f"{p}: {model_key} must be a string such as 'plumb_bob' or 'equidistant', got {model_name!r}")
    model_name = (model_name or "").strip().lower()
    if model_name and model_name not in _RADTAN_NAMES + _FISHEYE_NAMES:
        raise ValueError(
            f"{p}: {model_key} {data[model_key]!r} is not supported (radial-tangential: {', '.join(_RADTAN_NAMES)}; "
            f"Kannala-Brandt: {', '.join(_FISHEYE_NAMES)})"
        )
    d_key = _first_key(data, _DISTORTION_KEYS)
    D = np.zeros(0) if d_key is None or data[d_key] is None else _numbers(data[d_key], p, d_key)
    camera: dict[str, Any] = {"model": "pinhole", "width": width, "height": height,
                              "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    if model_name in _FISHEYE_NAMES:
        if D.size not in (0, 4):
            raise ValueError(f"{p}: {d_key} of a {model_name} (Kannala-Brandt) camera must hold 4 numbers k1..k4, got {D.size}")
        camera["model"] = "opencv_fisheye"
        camera.update(zip(("k1", "k2", "k3", "k4"), D.tolist()))
    elif D.size:
        if D.size not in (4, 5, 8, 12, 14):
            raise ValueError(
                f"{p}: {d_key} must hold 4, 5, 8, 12 or 14 numbers in OpenCV's order (k1, k2, p1, p2[, k3[, k4, k5, k6]]), "
                f"got {D.size}"
            )
        if D.size > 8 and np.any(D[8:] != 0.0):
            raise ValueError(
                f"{p}: {d_key} has thin-prism or tilt terms (s1..s4, tauX, tauY) {D[8:].tolist()}; only 0 is supported"
            )
        camera["model"] = "opencv"
        camera.update(zip(_OPENCV_COEFFICIENTS, D[:8].tolist()))
    return _build(camera, p)


def _camera_from_kitti360(data: Mapping[str, Any], p: Path, max_angle_deg: Optional[float]) -> Camera:
    model_type = data.get("model_type")
    if not isinstance(model_type, str) or model_type.strip().upper() != "MEI":
        raise ValueError(f"{p}: model_type must be 'MEI' (KITTI-360's fisheye yaml), got {model_type!r}")
    groups = {"mirror_parameters": ("xi",), "distortion_parameters": ("k1", "k2", "p1", "p2"),
              "projection_parameters": ("gamma1", "gamma2", "u0", "v0")}
    values: dict[str, float] = {}
    for group, names in groups.items():
        block = data.get(group)
        if not isinstance(block, Mapping):
            raise ValueError(f"{p}: {group} must be a mapping with keys {', '.join(names)}, got {block!r}")
        for name in names:
            if name not in block:
                raise ValueError(f"{p}: {group} has no {name} (expected keys {', '.join(names)})")
            values[name] = _number(block[name], p, f"{group}.{name}")
    camera: dict[str, Any] = {
        "model": "mei", "width": _size(data, ("image_width",), p), "height": _size(data, ("image_height",), p),
        "fx": values["gamma1"], "fy": values["gamma2"], "cx": values["u0"], "cy": values["v0"], "xi": values["xi"],
        "k1": values["k1"], "k2": values["k2"], "p1": values["p1"], "p2": values["p2"],
    }
    if max_angle_deg is not None:
        camera["max_angle_deg"] = max_angle_deg
    return _build(camera, p)


def _first_key(data: Mapping[str, Any], keys: tuple[str, ...]) -> Optional[str]:
    return next((key for key in keys if key in data), None)


def _size(data: Mapping[str, Any], keys: tuple[str, ...], p: Path) -> int:
    key = _first_key(data, keys)
    if key is None:
        accepted = "image_width and image_height" + (" (or width and height)" if len(keys) > 1 else "")
        raise ValueError(f"{p} has no image size: give {accepted}; none of {', '.join(keys)} is there")
    value = data[key]
    number = None if isinstance(value, bool) else _maybe_float(value)
    if number is None or not number.is_integer() or number < 1:
        raise ValueError(f"{p}: {key} must be a positive integer number of pixels, got {value!r}")
    return int(number)


def _number(value: Any, p: Path, key: str) -> float:
    number = None if isinstance(value, bool) else _maybe_float(value)
    if number is None or not math.isfinite(number):
        raise ValueError(f"{p}: {key} must be a finite number, got {value!r}")
    return number


def _maybe_float(value: Any) -> Optional[float]:
    """A number, or a numeric string (YAML 1.1 reads 1e-5, without a dot, as a string)."""
    if isinstance(value, (int, float, np.integer, np.floating)):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return None
    return None


def _numbers(value: Any, p: Path, key: str) -> np.ndarray:
    """The flat float64 values of a matrix given as {rows, cols, data}, a nested list or a flat list."""
    if isinstance(value, Mapping):
        if "data" not in value:
            raise ValueError(f"{p}: {key} must be {{rows, cols, data}} or a list of numbers, got keys {sorted(value)}")
        flat = _numbers(value["data"], p, f"{key}.data")
        rows, cols = value.get("rows"), value.get("cols")
        if rows is not None and cols is not None:
            r, c = _maybe_float(rows), _maybe_float(cols)
            if r is None or c is None or r * c != flat.size:
                raise ValueError(f"{p}: {key} says rows={rows!r}, cols={cols!r} but its data holds {flat.size} numbers")
        return flat
    if isinstance(value, (list, tuple)):
        flat_values: list[float] = []
        for item in value:
            if isinstance(item, (list, tuple)):
                flat_values.extend(_numbers(item, p, key).tolist())
            else:
                flat_values.append(_number(item, p, key))
        return np.asarray(flat_values, dtype=np.float64)
    raise ValueError(f"{p}: {key} must be {{rows, cols, data}} or a list of numbers, got {value!r}")
