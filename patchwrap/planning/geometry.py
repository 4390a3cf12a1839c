"""Patch-camera geometry: rotations toward a patch centre or along a ray, homographies, rays and footprints.

Convention (every function here): pixel centres at integer coordinates, an image of width W spans
x in [-0.5, W - 0.5]; camera frames x right, y down, z forward; a patch camera shares the image
camera's optical centre (X_patch = R_patch_from_image X_image). Matrices are float64 numpy arrays;
per-pixel work takes torch tensors of any float dtype. Depth is z-depth in metres. A non-pinhole source
camera (``patchwrap.cameras``) has unit rays instead of K^-1 p; its patch cameras are ``rotations_toward_rays``.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from ..options import DEFAULT_DOWN, Rotation

__all__ = [
    "Rotation",
    "patch_intrinsics",
    "rotation_toward",
    "rotations_toward",
    "homography_image_to_patch",
    "pixel_grid",
    "pixel_rays",
    "patch_corners",
    "footprint",
    "DEFAULT_DOWN",
    "rotations_toward_rays",
    "patch_pixel_rays",
    "patch_border_points",
    "rotations_z",
]

#: Within this angle of g (or -g) the upright x axis is undefined; the patch's planned azimuth decides it.
_POLE_COS = float(np.cos(np.radians(1.0)))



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


def rotations_toward_rays(directions: np.ndarray, down=DEFAULT_DOWN, azimuths: Optional[np.ndarray] = None) -> np.ndarray:
    """R_patch_from_source (M, 3, 3) of upright patch cameras looking along M source rays ``directions`` (M, 3).

    Convention: rows (x', y', d) with d = normalise(direction), x' = normalise(g x d) and y' = d x x',
    g = ``down`` (default the source's +y: for a pinhole source this is the "upright" R of
    ``rotation_toward``). Within 1 degree of +-g, where g x d vanishes, x' is the limit along the
    horizontal direction of the patch's azimuth (``azimuths`` (M,) radians, about g, 0 = the source's +z;
    default 0): the patch still has a defined roll at the poles of a panorama.
    """
    d = np.asarray(directions, np.float64).reshape(-1, 3)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    if not np.all(np.isfinite(d)) or np.any(n <= 0):
        raise ValueError("directions must be finite non-zero 3-vectors")
    d = d / n
    g = _unit_down(down)
    x = np.cross(g, d)
    pole = np.abs(d @ g) > _POLE_COS
    if pole.any():
        az = np.zeros(len(d)) if azimuths is None else np.broadcast_to(np.asarray(azimuths, np.float64), (len(d),))
        e_fwd, e_right = _horizontal_basis(g)
        h = np.cos(az)[:, None] * e_fwd + np.sin(az)[:, None] * e_right
        x[pole] = np.cross(g, h[pole])
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(d, x)
    return np.stack([x, y, d], axis=1)


def _unit_down(down) -> np.ndarray:
    g = np.asarray(down, np.float64).reshape(-1)
    if g.shape != (3,) or not np.all(np.isfinite(g)) or np.linalg.norm(g) == 0:
        raise ValueError(f"down must be a finite non-zero 3-vector (the source frame's gravity direction), got {down!r}")
    return g / np.linalg.norm(g)


def _horizontal_basis(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to g: the source's +z and +x made horizontal (forward, right)."""
    fwd = np.array([0.0, 0.0, 1.0]) - g[2] * g
    if np.linalg.norm(fwd) < 1e-6:
        fwd = np.array([1.0, 0.0, 0.0]) - g[0] * g
    fwd /= np.linalg.norm(fwd)
    return fwd, np.cross(g, fwd)


def patch_pixel_rays(K_patch: np.ndarray, size: tuple[int, int], *, dtype: torch.dtype = torch.float64,
                     device=None) -> torch.Tensor:
    """Rays K_patch^-1 (u, v, 1) of every pixel of an (h, w) patch, (h, w, 3) with z = 1."""
    return pixel_rays(K_patch, pixel_grid(size, dtype=dtype, device=device))


def rotations_z(angle: np.ndarray) -> np.ndarray:
    """Rotations about the optical axis, (M, 3, 3) for M angles (radians): R_z(a) = [[cos a, -sin a, 0],
    [sin a, cos a, 0], [0, 0, 1]]; with y down a positive angle turns the content clockwise on screen."""
    angle = np.asarray(angle, np.float64)
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def patch_border_points(size: tuple[int, int], per_side: int) -> np.ndarray:
    """Points along the outer edge of an (h, w) patch, (4 per_side, 2), clockwise from the top-left.

    Convention: pixel edges, x in [-0.5, w - 0.5] and y in [-0.5, h - 0.5], as ``patch_corners``.
    """
    h, w = size
    t = np.linspace(0.0, 1.0, per_side, endpoint=False)
    x0, x1, y0, y1 = -0.5, w - 0.5, -0.5, h - 0.5
    top = np.stack([x0 + t * (x1 - x0), np.full_like(t, y0)], 1)
    right = np.stack([np.full_like(t, x1), y0 + t * (y1 - y0)], 1)
    bottom = np.stack([x1 - t * (x1 - x0), np.full_like(t, y1)], 1)
    left = np.stack([np.full_like(t, x0), y1 - t * (y1 - y0)], 1)
    return np.concatenate([top, right, bottom, left])
