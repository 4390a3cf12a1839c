"""Checks at the public boundary: clear ValueError/TypeError naming the argument and the expected form."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from .cameras.intrinsics import Intrinsics

__all__ = [
    "check_intrinsics",
    "check_intrinsics_batch",
    "check_cameras_batch",
    "check_source_camera",
    "check_image",
    "check_image_range",
    "check_intrinsics_fit",
]



def check_intrinsics(K: Any, name: str = "K") -> np.ndarray:
    """One camera as a float64 3x3 array, from a 3x3 array/tensor/list or an Intrinsics."""
    if isinstance(K, Intrinsics):
        return K.numpy()
    if isinstance(K, (str, bytes)) or K is None:
        raise TypeError(f"{name} must be a 3x3 matrix or an Intrinsics, got {type(K).__name__}")
    M = _to_numpy(K, name)
    if M.shape != (3, 3):
        raise ValueError(f"{name} must be a 3x3 intrinsics matrix, got shape {tuple(M.shape)}")
    try:
        return Intrinsics.from_matrix(M).numpy()
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: {exc}") from None


def check_intrinsics_fit(K: np.ndarray, image_size: tuple[int, int], name: str = "K") -> None:
    """Refuse a camera that cannot belong to an image of ``image_size`` = (H, W): its principal point must lie
    in the image, [-0.5, W - 0.5] x [-0.5, H - 0.5] (pixel centres at integers); a K given for another image
    size (a 10x10 image with KITTI's K) fails here rather than as a planner error or a silent full-image run."""
    H, W = int(image_size[0]), int(image_size[1])
    for axis, c, extent in (("cx", float(K[0, 2]), W), ("cy", float(K[1, 2]), H)):
        if not (-0.5 <= c <= extent - 0.5):
            side = "W" if axis == "cx" else "H"
            raise ValueError(f"{name} does not match an image of {W} x {H} (W x H): {axis} = {c:.1f} lies outside "
                             f"[-0.5, {side}-0.5] = [-0.5, {extent - 0.5:g}]; give the K of this image (a resized or "
                             "cropped image needs Intrinsics.scaled / .cropped)")


def check_intrinsics_batch(K: Any, batch: int, name: str = "K") -> list[np.ndarray]:
    """A camera per image: one 3x3 (shared), (B, 3, 3), or a sequence of B cameras."""
    if isinstance(K, Intrinsics):
        return [K.numpy()] * batch
    if isinstance(K, (list, tuple)) and K and isinstance(K[0], Intrinsics):
        Ks = [check_intrinsics(k, f"{name}[{i}]") for i, k in enumerate(K)]
    else:
        M = _to_numpy(K, name)
        if M.shape == (3, 3):
            return [check_intrinsics(M, name)] * batch
        if M.ndim != 3 or M.shape[1:] != (3, 3):
            raise ValueError(f"{name} must be 3x3 or (B, 3, 3), got shape {tuple(M.shape)}")
        Ks = [check_intrinsics(m, f"{name}[{i}]") for i, m in enumerate(M)]
    if len(Ks) != batch:
        raise ValueError(f"{name} holds {len(Ks)} cameras but the image batch holds {batch} images")
    return Ks


def _to_numpy(K: Any, name: str) -> np.ndarray:
    if isinstance(K, torch.Tensor):
        if K.is_complex():
            raise TypeError(f"{name} must be real, got a complex tensor")
        return K.detach().to("cpu", torch.float64).numpy()
    try:
        M = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a numeric 3x3 matrix (array, tensor, nested list) or an Intrinsics, "
                        f"got {type(K).__name__}") from None
    return M


def check_image_range(lo: float, hi: float, name: str = "image") -> None:
    """Refuse float images with non-finite values or values outside [0, 1] (``lo``, ``hi``: their min and max)."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{name} has non-finite values (NaN or inf)")
    if lo < -1e-3 or hi > 1.0 + 1e-3:
        raise ValueError(f"{name} as floats must be RGB in [0, 1], got values in [{lo:.3g}, {hi:.3g}] "
                         "(divide 0-255 images by 255, or pass uint8)")


def check_image(image: Any, name: str = "image", *, check_range: bool = True) -> tuple[torch.Tensor, bool, bool]:
    """Normalise an image or batch to float32 (B, 3, H, W) in [0, 1].

    Accepts numpy (H, W, 3) uint8 RGB (or float in [0, 1]), (B, H, W, 3); torch (3, H, W) or
    (B, 3, H, W), uint8 or float in [0, 1]. Returns (batch, was_numpy, was_batched). ``check_range=False``
    leaves the float range to the caller (``check_image_range``), who may read it later in one device
    synchronisation with other checks.
    """
    if isinstance(image, np.ndarray):
        if image.ndim not in (3, 4) or image.shape[-1] != 3:
            raise ValueError(f"{name} as a numpy array must be (H, W, 3) or (B, H, W, 3) RGB, got shape {image.shape}")
        batched = image.ndim == 4
        t = torch.from_numpy(np.ascontiguousarray(image))
        t = t.permute(0, 3, 1, 2) if batched else t.permute(2, 0, 1)
        was_numpy = True
    elif isinstance(image, torch.Tensor):
        if image.ndim not in (3, 4) or image.shape[-3] != 3:
            raise ValueError(f"{name} as a tensor must be (3, H, W) or (B, 3, H, W) RGB, got shape {tuple(image.shape)}")
        batched = image.ndim == 4
        t = image
        was_numpy = False
    else:
        raise TypeError(f"{name} must be a numpy array (H, W, 3) or a torch tensor (3, H, W) / (B, 3, H, W), "
                        f"got {type(image).__name__}")
    if not batched:
        t = t.unsqueeze(0)
    if t.dtype == torch.uint8:
        t = t.float() / 255.0
    elif t.is_floating_point():
        t = t.float()
        if check_range:
            check_image_range(*torch.stack(torch.aminmax(t)).tolist(), name)
    else:
        raise TypeError(f"{name} must be uint8 or floating point in [0, 1], got dtype {t.dtype}")
    if t.shape[-2] < 1 or t.shape[-1] < 1:
        raise ValueError(f"{name} is empty, shape {tuple(t.shape)}")
    return t, was_numpy, batched


def check_source_camera(camera: Any, image_size: tuple[int, int], name: str = "camera") -> Any:
    """The one camera of an image of size (H, W), as a ``patchwrap.cameras`` camera: a pinhole K (3x3, tensor,
    nested list, ``Intrinsics``) becomes a ``Pinhole`` (checked to fit the image), a camera or its dict is checked
    to have the image's size."""
    from .cameras import Camera, Pinhole, as_camera

    if isinstance(camera, (Camera, dict)):
        return as_camera(camera, image_size, name)
    K = check_intrinsics(camera, name)
    check_intrinsics_fit(K, image_size, name)
    return Pinhole.from_matrix(K, image_size)


def check_cameras_batch(camera: Any, batch: int, image_size: tuple[int, int], name: str = "camera") -> list[Any]:
    """A camera per image of size (H, W), each a ``patchwrap.cameras`` camera (``check_source_camera``: a pinhole
    K becomes a ``Pinhole``). One camera (shared), a (B, 3, 3) K, or a sequence of B of either."""
    from .cameras import Camera, Pinhole, as_camera

    if isinstance(camera, Camera):
        return [as_camera(camera, image_size, name)] * batch
    if isinstance(camera, (list, tuple)) and camera and any(isinstance(c, Camera) for c in camera):
        if len(camera) != batch:
            raise ValueError(f"{name} must be one camera or one per image ({batch}), got {len(camera)}")
        return [check_cameras_batch(c, 1, image_size, f"{name}[{i}]")[0] for i, c in enumerate(camera)]
    if isinstance(camera, dict):
        return [as_camera(camera, image_size, name)] * batch
    Ks = check_intrinsics_batch(camera, batch, name)
    cameras: dict[int, Any] = {}
    for i, K in enumerate(Ks):
        if id(K) not in cameras:
            check_intrinsics_fit(K, image_size, name if len(Ks) == 1 or Ks[0] is K else f"{name}[{i}]")
            cameras[id(K)] = Pinhole.from_matrix(K, image_size)
    return [cameras[id(K)] for K in Ks]
