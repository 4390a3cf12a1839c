"""Depth kinds: z-depth or distance along the ray (docs/conventions.md "Depth kinds"), and conversions between them.

The quantity every camera shares is the distance rho = ||X|| along a pixel's unit ray rhat; a pinhole's
z-depth is rho * rhat_z, undefined at or past 90 degrees off axis. A merge returns z of ``layout.K`` for
homography layouts and rho for ray layouts (``PatchLayout.depth_kind``); ``depth_kind_factor`` turns it into
what the caller asked for, keeps only the pixels the source camera sees, and masks z where rhat_z <= 0.

Convention: source pixels with integer centres; camera frame x right, y down, z forward; metres.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Optional

import numpy as np
import torch

from ..cameras import Camera
from ..options import DEPTH_KINDS, DepthKind
from ..planning.geometry import pixel_grid, pixel_rays

if TYPE_CHECKING:
    from ..planning.patch import PatchLayout

__all__ = ["DepthKind", "DEPTH_KINDS", "default_depth_kind", "depth_kind_factor", "point_map"]



def default_depth_kind(layout: PatchLayout) -> DepthKind:
    """The source camera's own kind: "z" for a pinhole K, pinhole and OpenCV cameras, else "distance"."""
    return layout.camera.default_depth_kind


def _pinhole_ray_norm(K: np.ndarray, size: tuple[int, int], device) -> torch.Tensor:
    """||K^-1 (x, y, 1)|| of every pixel, (H, W) float64: distance = z * this along a pinhole's rays."""
    return pixel_rays(K, pixel_grid(size, dtype=torch.float64, device=device)).norm(dim=-1)


def depth_kind_factor(layout: PatchLayout, kind: DepthKind, device=None
                      ) -> tuple[Optional[torch.Tensor], Optional[torch.Tensor]]:
    """What turns a merge of ``layout.depth_kind`` into depth of ``kind``: (factor (H, W) float64 or None for 1,
    seen (H, W) bool or None for all), with depth of ``kind`` = merged depth * factor where ``seen`` (the source
    camera sees the pixel and the factor is positive: z is undefined at or past 90 degrees off axis).

    Homography layouts of a non-pinhole source (``crop``, ``full``) saw it as the pinhole ``layout.K``: their
    distance is z ||K^-1 p|| along that pinhole's rays, as the model believed; z is then taken along the
    camera's true rays.
    """
    from ..sampling.rays import source_rays, source_valid

    if kind not in DEPTH_KINDS:
        raise ValueError(f"depth_kind must be 'z' or 'distance', got {kind!r}")
    camera = layout.camera
    pinhole_z = layout.depth_kind == "z" and camera.is_pinhole  # z of layout.K is the truth
    factor = None
    if layout.depth_kind == "z" and not (pinhole_z and kind == "z"):
        factor = _pinhole_ray_norm(layout.K, layout.image_size, device)  # z of layout.K -> distance
    if kind == "z" and not pinhole_z:
        rz = source_rays(layout, device)[0][..., 2]  # distance -> z along the camera's true rays
        factor = torch.where(rz > 0, rz if factor is None else factor * rz, torch.zeros_like(rz))
    plain = camera.is_pinhole and camera.mask is None  # every pixel sees the scene
    if factor is None and plain:
        return None, None
    seen = None
    if not plain:
        seen = torch.as_tensor(source_valid(layout), device=device)
    if factor is not None:
        seen = factor > 0 if seen is None else seen & (factor > 0)
    return factor, seen


def point_map(depth: torch.Tensor, valid: torch.Tensor, camera: Camera, kind: DepthKind) -> torch.Tensor:
    """3D points (H, W, 3) float32 in the source frame of a depth map of ``kind``, 0 where not valid."""
    rays, ok = camera.pixel_rays(dtype=torch.float64)
    d = depth.double()
    if kind == "z":
        rz = rays[..., 2]
        ok = ok & (rz > 0)
        d = d / torch.where(ok, rz, torch.ones_like(rz))
    ok = ok & valid.bool()
    return torch.where(ok[..., None], rays * d[..., None], 0.0).float()
