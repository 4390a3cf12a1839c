"""Source cameras: a pixel <-> unit-ray model per camera type, their dict form and the calibration readers.

Every camera maps pixels (integer centres) to unit rays of its frame (x right, y down, z forward) and back,
on numpy or torch arrays; a pinhole K becomes a ``Pinhole`` once, at the public boundary (``as_camera``).
``base`` holds the interface, one module per model (``pinhole``, ``opencv``, ``fisheye``, ``mei``,
``equirectangular``) its parameters, ``distortion`` the lens maths as functions and ``dict_form`` the
model table, the dict form and the cache key.
"""

from .base import PINHOLE_MAX_ANGLE, Camera
from .dict_form import CAMERA_MODELS, as_camera, camera_cache_key, camera_from_dict
from .equirectangular import Equirectangular
from .fisheye import Fisheye
from .intrinsics import Intrinsics
from .mei import Mei
from .opencv import OpenCV
from .pinhole import Pinhole

__all__ = ["Camera", "Pinhole", "OpenCV", "Fisheye", "Mei", "Equirectangular", "Intrinsics", "CAMERA_MODELS",
           "PINHOLE_MAX_ANGLE", "camera_from_dict", "as_camera", "camera_cache_key"]
