"""An analytic scene with exact depth and a camera-aware oracle model that sees it.

The scene is a smooth distance field over ray directions: distance is rotation-invariant, so a
patch camera rotated toward any centre sees the same distances. The rendered image stores the
distance in its red channel (scaled by ``DISTANCE_SCALE``) and a texture in green and blue; the
oracle reads the distance back and returns the z-depth of its own camera,
z' = distance / |K'^-1 (u, v, 1)|. Fed through PatchWrapper, the merged map must equal the true
image z-depth up to resampling: the end-to-end check of the geometry.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np
import torch

from .options import DEPTH_KINDS
from .planning.geometry import pixel_grid, pixel_rays
from .validation import check_intrinsics

__all__ = ["DISTANCE_SCALE", "scene_distance", "render_scene", "DistanceOracle", "distance_oracle", "demo_camera"]

#: Distances (m) are stored as distance / DISTANCE_SCALE in the red channel.
DISTANCE_SCALE = 64.0


def scene_distance(rays: torch.Tensor) -> torch.Tensor:
    """Distance (m) along unit-normalised directions of rays (..., 3): a smooth field in 8-40 m."""
    n = rays / rays.norm(dim=-1, keepdim=True)
    x, y = n[..., 0], n[..., 1]
    return 22.0 + 8.0 * torch.sin(2.0 * x) + 5.0 * torch.cos(3.0 * y) + 3.0 * x * y - 6.0 * y


def _rays(K: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    return pixel_rays(K, pixel_grid(size, dtype=torch.float64))


def render_scene(image_size: tuple[int, int], camera: Any, depth_kind: Optional[str] = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Image (3, H, W) float32 in [0, 1] and true depth (H, W) float64 of the scene seen by ``camera``.

    ``camera``: a pinhole K or any ``patchwrap.cameras`` camera. ``depth_kind`` "z" (the default for a K) or
    "distance" (default: the camera's own kind); z is 0 at and past 90 degrees off axis, and both are 0 (the
    image black) where the camera sees nothing.
    """
    from .cameras import Camera, as_camera

    if isinstance(camera, Camera):
        cam = as_camera(camera, image_size, "camera")
        rays, valid = cam.pixel_rays(dtype=torch.float64)
        valid = valid & torch.as_tensor(cam.valid_mask())
        kind = depth_kind or cam.default_depth_kind
    else:
        rays = _rays(check_intrinsics(camera, "K"), image_size)
        valid = torch.ones(tuple(image_size), dtype=torch.bool)
        kind = depth_kind or "z"
    if kind not in DEPTH_KINDS:
        raise ValueError(f"depth_kind must be 'z' or 'distance', got {depth_kind!r}")
    dist = scene_distance(rays)
    n = rays / rays.norm(dim=-1, keepdim=True)
    depth = dist if kind == "distance" else dist * n[..., 2]
    depth = torch.where(valid & (depth > 0), depth, torch.zeros_like(depth))
    texture = 0.5 + 0.25 * torch.sin(40.0 * n[..., 0]) * torch.cos(40.0 * n[..., 1])
    image = torch.stack([dist / DISTANCE_SCALE, texture, 1.0 - dist / DISTANCE_SCALE * 0.8]).float()
    return torch.where(valid, image.clamp(0.0, 1.0), torch.zeros_like(image)), depth


class DistanceOracle(torch.nn.Module):
    """Camera-aware oracle: z' = (red channel x DISTANCE_SCALE) / |K'^-1 (u, v, 1)| for every pixel."""

    def forward(self, images: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        b, _, h, w = images.shape
        g = pixel_grid((h, w), dtype=torch.float64, device=images.device)
        Kinv = torch.linalg.inv(K.double())
        r = torch.einsum("bij,hwj->bhwi", Kinv[:, :, :2], g) + Kinv[:, None, None, :, 2]
        return (images[:, 0].double() * DISTANCE_SCALE / r.norm(dim=-1)).float()


def distance_oracle() -> DistanceOracle:
    """Factory for ``patchwrap predict --model patchwrap.synthetic:distance_oracle``."""
    return DistanceOracle()


def demo_camera(image_size: tuple[int, int] = (375, 1242), hfov_deg: float = 100.0) -> np.ndarray:
    """A centred pinhole K of that horizontal field of view for an (H, W) image."""
    H, W = image_size
    f = (W / 2) / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]])
