"""``GEOMETRY_CACHE``: the one cache of what a layout or its source camera fixes, whatever the pixels.

Sampling grids, merge weights, the source camera's rays and valid pixels, the source point of every patch pixel:
none of it depends on the image, so each is built once and kept here, a bounded ``ToleranceCache`` keyed by
content. What depends on the patches is stored under the layout's content (``layout_cache_key``); what depends
on the source camera only under the camera's (``source_camera_key``), so every layout of one camera shares it
(a training set draws a new one-patch layout per sample). Every stored value reports ``nbytes`` (the per-pixel
rays of a camera included), so the byte budget bounds them all.

A camera's content key hashes its mask, about 0.6 ms for a 1400 x 1400 one: it is computed once per camera
object and remembered by identity (``_CAMERA_KEYS``, dropped with the camera); a layout's own part costs
microseconds and is computed on each call.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Callable, Hashable
from typing import Any, Optional

import numpy as np
import torch

from ..cache import ToleranceCache
from ..cameras import Camera, camera_cache_key
from ..planning.patch import PatchLayout

__all__ = ["GEOMETRY_CACHE", "layout_cache_key", "source_camera_key", "cached_geometry", "cached_source_geometry",
           "device_name", "tensor_bytes"]

#: Geometry of recently used layouts and cameras (sampling, merge, source rays), at most 32 entries and 2 GiB (the
#: newest entry always stays).
GEOMETRY_CACHE: ToleranceCache[Any] = ToleranceCache(32, max_bytes=2 << 30)

#: ``camera_cache_key`` of live cameras, by identity (a camera is immutable, so is its key).
_CAMERA_KEYS: weakref.WeakKeyDictionary[Camera, tuple[Hashable, tuple[np.ndarray, ...]]] = weakref.WeakKeyDictionary()
_CAMERA_KEYS_LOCK = threading.Lock()


def _camera_key(camera: Camera) -> tuple[Hashable, tuple[np.ndarray, ...]]:
    with _CAMERA_KEYS_LOCK:
        key = _CAMERA_KEYS.get(camera)
    if key is None:
        key = camera_cache_key(camera)
        with _CAMERA_KEYS_LOCK:
            key = _CAMERA_KEYS.setdefault(camera, key)
    return key


def source_camera_key(layout: PatchLayout) -> tuple[Hashable, tuple[np.ndarray, ...]]:
    """(exact part, float arrays) of a layout's source camera for ``ToleranceCache``: ``camera_cache_key`` of
    ``layout.camera``."""
    return _camera_key(layout.camera)


def layout_cache_key(layout: PatchLayout) -> tuple[Hashable, tuple[np.ndarray, ...]]:
    """(exact part, float arrays) of a layout's content for ``ToleranceCache``: sizes, method, patch count, crop
    offsets and the camera model are exact; K, the patch intrinsics and rotations and the camera's parameters are
    compared within the cache's relative tolerance."""
    cam_exact, cam_arrays = _camera_key(layout.camera)
    crops = tuple(p.crop_offset for p in layout.patches) if layout.patches[0].is_crop else None
    exact = (tuple(layout.image_size), tuple(layout.patch_size), layout.method, len(layout), crops, cam_exact)
    arrays = (np.asarray(layout.K, np.float64), np.stack([p.K for p in layout.patches]),
              np.stack([p.R for p in layout.patches]), *cam_arrays)
    return exact, arrays


def cached_geometry(layout: PatchLayout, what: Hashable, build: Callable[[], Any], cache: bool = True) -> Any:
    """``build()`` of what the patches of ``layout`` fix, kept under ``what`` and the layout's content
    (``cache=False``: built afresh and not stored)."""
    if not cache:
        return build()
    exact, arrays = layout_cache_key(layout)
    return GEOMETRY_CACHE.get((what, exact), arrays, build)


def cached_source_geometry(layout: PatchLayout, what: Hashable, build: Callable[[], Any]) -> Any:
    """``build()`` of what the source camera of ``layout`` fixes, kept under ``what`` and the camera's content:
    shared by every layout of that camera."""
    exact, arrays = source_camera_key(layout)
    return GEOMETRY_CACHE.get(("source", what, exact), arrays, build)


def device_name(device) -> str:
    """The cache's name of a device (None: the CPU)."""
    return str(torch.device(device) if device is not None else torch.device("cpu"))


def tensor_bytes(*tensors: Optional[torch.Tensor]) -> int:
    return sum(t.numel() * t.element_size() for t in tensors if t is not None)
