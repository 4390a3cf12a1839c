"""Patch-camera geometry: rotations toward a patch centre, homographies, rays and depth between frames.

Convention (every function here): pixel centres at integer coordinates, an image of width W spans
x in [-0.5, W - 0.5]; camera frames x right, y down, z forward; a patch camera shares the image
camera's optical centre (X_patch = R_patch_from_image X_image). Matrices are float64 numpy arrays;
per-pixel work takes torch tensors of any float dtype. Depth is z-depth in metres.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

__all__ = [
    "Rotation",
    "patch_intrinsics",
    "rotation_toward",
    "rotations_toward",
    "homography_image_to_patch",
    "pixel_grid",
    "pixel_rays",
    "depth_ratio",
    "patch_corners",
    "footprint",
    "fraction_outside",
]

Rotation = Literal["upright", "paper"]


def patch_intrinsics(size: tuple[int, int], focal: float) -> np.ndarray:
    """K_patch of a warp patch of size (h, w) at focal f'.

    Convention: principal point at the patch's geometric centre ((w - 1) / 2, (h - 1) / 2) under
    integer pixel centres (the paper writes w / 2); square pixels.
    """
    h, w = size
    return np.array([[focal, 0.0, (w - 1) / 2.0], [0.0, focal, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


def rotation_toward(K_image: np.ndarray, center: tuple[float, float], rotation: Rotation = "upright") -> np.ndarray:
    """R_patch_from_image that turns the image camera toward the image point ``center`` = (x, y).

    Convention: d = K_image^-1 (x, y, 1). ``"upright"``: R = R_x(psi) R_y(phi), phi = atan(d_x),
    psi = atan(d_y / sqrt(1 + d_x^2)), so the patch x axis stays horizontal. ``"paper"``: eq. 9-10,
    R = R_y(theta_x) R_x(theta_y), theta_y = atan(d_y), theta_x = atan(d_x / sqrt(1 + d_y^2)).
    Both give R d parallel to +z and det R = 1.
    """
    return rotations_toward(K_image, np.array([center], dtype=np.float64), rotation)[0]


def rotations_toward(K_image: np.ndarray, centers: np.ndarray, rotation: Rotation = "upright") -> np.ndarray:
    """``rotation_toward`` for M centres (M, 2) at once: (M, 3, 3)."""
    K_image = np.asarray(K_image, dtype=np.float64)
    centers = np.asarray(centers, dtype=np.float64)
    dx = (centers[:, 0] - K_image[0, 2]) / K_image[0, 0]
    dy = (centers[:, 1] - K_image[1, 2]) / K_image[1, 1]
    if rotation == "upright":
        return _rotations_x(np.arctan(dy / np.sqrt(1 + dx * dx))) @ _rotations_y(np.arctan(dx))
    if rotation == "paper":
        return _rotations_y(np.arctan(dx / np.sqrt(1 + dy * dy))) @ _rotations_x(np.arctan(dy))
    raise ValueError(f"rotation must be 'upright' or 'paper', got {rotation!r}")


def _rotations_x(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    R[:, 0, 0] = 1.0
    R[:, 1, 1], R[:, 1, 2], R[:, 2, 1], R[:, 2, 2] = c, -s, s, c
    return R


def _rotations_y(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    R[:, 1, 1] = 1.0
    R[:, 0, 0], R[:, 0, 2], R[:, 2, 0], R[:, 2, 2] = c, -s, s, c
    return R


def homography_image_to_patch(K_patch: np.ndarray, R_patch_from_image: np.ndarray, K_image: np.ndarray) -> np.ndarray:
    """H = K_patch R K_image^-1: image pixels (x, y, 1) to patch pixels, up to scale.

    Convention: the third row of H is that of R K_image^-1, so (H p)_z = r_z, the z of the
    patch-frame ray of pixel p with unit image depth (K_patch's last row is (0, 0, 1)).
    """
    return np.asarray(K_patch, np.float64) @ np.asarray(R_patch_from_image, np.float64) @ np.linalg.inv(
        np.asarray(K_image, np.float64)
    )


def pixel_grid(size: tuple[int, int], *, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """Pixel-centre coordinates of an (h, w) grid, (h, w, 2) as (x, y): pixel (i, j) at (i, j)."""
    h, w = size
    ys = torch.arange(h, dtype=dtype, device=device)
    xs = torch.arange(w, dtype=dtype, device=device)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack((gx, gy), dim=-1)


def pixel_rays(K: np.ndarray, xy: torch.Tensor) -> torch.Tensor:
    """Rays K^-1 (x, y, 1) of pixels xy (..., 2), (..., 3) with z = 1 (points at unit z-depth)."""
    Kinv = torch.as_tensor(np.linalg.inv(np.asarray(K, np.float64)), dtype=xy.dtype, device=xy.device)
    return xy @ Kinv[:, :2].T + Kinv[:, 2]


def depth_ratio(R_patch_from_image: np.ndarray, K_image: np.ndarray, xy_image: torch.Tensor) -> torch.Tensor:
    """r_z = (R K_image^-1 p)_z for image pixels xy (..., 2): z_patch = z_image * r_z at that pixel.

    Convention: z-depths of one 3D point in the two frames; the point is in front of the patch
    camera iff r_z > 0. Prediction to image is z_image = z_patch / r_z, ground truth to patch
    z_patch = z_image * r_z (DESIGN.md, depth between frames).
    """
    row = np.asarray(R_patch_from_image, np.float64)[2] @ np.linalg.inv(np.asarray(K_image, np.float64))
    r = torch.as_tensor(row, dtype=xy_image.dtype, device=xy_image.device)
    return xy_image @ r[:2] + r[2]


def patch_corners(size: tuple[int, int]) -> np.ndarray:
    """The four outer corners of an (h, w) patch, (4, 2), clockwise from the top-left.

    Convention: pixel edges, so x in {-0.5, w - 0.5} and y in {-0.5, h - 0.5}.
    """
    h, w = size
    return np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])


def footprint(H_image_to_patch: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, bool]:
    """Footprint of an (h, w) patch in the image: its corners mapped by H^-1, (4, 2) image pixels.

    Returns (corners, in_front); in_front is False when a corner's ray points behind the image
    camera, and then the footprint is unbounded and the corners meaningless.
    """
    Hinv = np.linalg.inv(H_image_to_patch)
    c = patch_corners(size)
    q = np.concatenate([c, np.ones((4, 1))], axis=1) @ Hinv.T
    in_front = bool(np.all(q[:, 2] > 0))
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[:, :2] / q[:, 2:3], in_front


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
