"""Source cameras: a pixel <-> unit-ray model per camera type, their dict form and the calibration readers.

Every camera maps pixels (integer centres) to unit rays of its frame (x right, y down, z forward) and back,
on numpy or torch arrays; a pinhole K becomes a ``Pinhole`` once, at the public boundary (``as_camera``).
"""

from .intrinsics import Intrinsics
from .models import (
    CAMERA_MODELS,
    PINHOLE_MAX_ANGLE,
    Camera,
    Equirectangular,
    Fisheye,
    Mei,
    OpenCV,
    Pinhole,
    as_camera,
    camera_cache_key,
    camera_from_dict,
)

__all__ = ["Camera", "Pinhole", "OpenCV", "Fisheye", "Mei", "Equirectangular", "Intrinsics", "CAMERA_MODELS",
           "PINHOLE_MAX_ANGLE", "camera_from_dict", "as_camera", "camera_cache_key"]
