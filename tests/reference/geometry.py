"""References of the patch-camera geometry: the depth ratio of one patch, the share of a patch outside the image,
and the rotation of one patch along a ray (``patchwrap.planning.geometry`` and ``patchwrap.sampling`` compute
them for many patches and pixels at once)."""

from __future__ import annotations

import numpy as np
import torch

from patchwrap.options import DEFAULT_DOWN
from patchwrap.planning.geometry import rotations_toward_rays


def depth_ratio(R_patch_from_image: np.ndarray, K_image: np.ndarray, xy_image: torch.Tensor) -> torch.Tensor:
    """r_z = (R K_image^-1 p)_z for image pixels xy (..., 2): z_patch = z_image * r_z at that pixel.

    Convention: z-depths of one 3D point in the two frames; the point is in front of the patch camera iff
    r_z > 0. Prediction to image is z_image = z_patch / r_z, ground truth to patch z_patch = z_image * r_z.
    """
    row = np.asarray(R_patch_from_image, np.float64)[2] @ np.linalg.inv(np.asarray(K_image, np.float64))
    r = torch.as_tensor(row, dtype=xy_image.dtype, device=xy_image.device)
    return xy_image @ r[:2] + r[2]


def fraction_outside(
    H_image_to_patch: np.ndarray, size: tuple[int, int], image_size: tuple[int, int], samples: int = 48
) -> float:
    """Fraction of an (h, w) patch whose pixels fall outside an (H, W) image (or behind its camera).

    Estimated on a regular ``samples`` x ``samples`` grid of patch points (cell centres).
    """
    h, w = size
    H_img, W_img = image_size
    gy = (np.arange(samples) + 0.5) / samples * h - 0.5
    gx = (np.arange(samples) + 0.5) / samples * w - 0.5
    X, Y = np.meshgrid(gx, gy)
    q = np.stack([X.ravel(), Y.ravel(), np.ones(X.size)], axis=1) @ np.linalg.inv(H_image_to_patch).T
    front = q[:, 2] > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        x = q[:, 0] / q[:, 2]
        y = q[:, 1] / q[:, 2]
    inside = front & (x >= -0.5) & (x <= W_img - 0.5) & (y >= -0.5) & (y <= H_img - 0.5)
    return float(1.0 - inside.mean())


def rotation_toward_ray(direction, down=DEFAULT_DOWN, azimuth: float = 0.0) -> np.ndarray:
    """R_patch_from_source (3, 3) of one upright patch camera looking along the source ray ``direction`` (3,)
    (``rotations_toward_rays`` of one direction, at ``azimuth`` radians)."""
    return rotations_toward_rays(np.asarray(direction, np.float64)[None], down, np.array([azimuth]))[0]
