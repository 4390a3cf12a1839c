"""Patch cameras and layouts: what the planners produce and extraction and merging read, one patch camera of a
pinhole source (``make_patch``) and the image pixels a homography layout sees (``coverage_mask``).

Convention: source pixels with integer centres; patch sizes (h, w); K, R, H float64 3x3 with R =
R_patch_from_image and H = K_patch R K_image^-1 (image to patch pixels) for pinhole sources; a patch of
any other camera (a ray layout) has H = None and is mapped through the source camera's rays.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch

from ..cameras import Camera, Intrinsics, Pinhole
from ..options import Method
from .geometry import (
    DEFAULT_DOWN,
    Rotation,
    footprint,
    homography_image_to_patch,
    patch_border_points,
    patch_intrinsics,
    rotation_toward,
    rotations_z,
)

__all__ = ["Method", "PatchCamera", "PatchLayout", "patch_outline", "make_patch", "coverage_mask", "inside_patch"]



@dataclass(frozen=True, eq=False)
class PatchCamera:
    """One patch: a virtual camera sharing the image camera's optical centre.

    ``center`` (x, y) image pixels; ``size`` (h, w); ``K`` the patch intrinsics; ``R`` =
    R_patch_from_image; ``H`` = K R K_image^-1 (image to patch pixels); ``crop_offset`` (x0, y0),
    the image pixel of the patch's top-left pixel, for crop patches (R = I), else None.
    """

    center: tuple[float, float]
    size: tuple[int, int]
    K: np.ndarray
    R: np.ndarray
    H: Optional[np.ndarray]
    crop_offset: Optional[tuple[int, int]] = None

    @property
    def focal(self) -> float:
        return float(self.K[0, 0])

    @property
    def is_crop(self) -> bool:
        return self.crop_offset is not None

    @property
    def direction(self) -> np.ndarray:
        """The patch's optical axis in the source camera frame, a unit 3-vector (the third row of R)."""
        return np.asarray(self.R[2], np.float64)

    def footprint(self) -> np.ndarray:
        """The patch's four corners in the image, (4, 2), clockwise from the top-left (pinhole sources; a
        patch of another camera has a curved footprint: ``PatchLayout.footprint_outline``)."""
        if self.H is None:
            raise ValueError("a patch of a non-pinhole source has no quadrilateral footprint: use "
                             "PatchLayout.footprint_outline(i)")
        return footprint(self.H, self.size)[0]


@dataclass(frozen=True, eq=False)
class PatchLayout:
    """The patch cameras of one image: what extraction and merging read.

    ``coverage`` is the fraction of image pixels at least one patch sees. ``model_view`` = (resized,
    input_size, focal): what the network sees of each patch, when that is not the patch itself (the whole
    image resized to the render focal for ``method="full"``, a fixed input size, padding to the stride).
    ``notes``: what the planner decided for the caller to know (a default pixel bound that applied).
    """

    image_size: tuple[int, int]
    K: np.ndarray
    patches: tuple[PatchCamera, ...]
    method: Method
    rotation: Rotation = "upright"
    padding: float = 0.0
    coverage: float = field(default=float("nan"))
    model_view: Optional[tuple[tuple[int, int], tuple[int, int], float]] = None
    notes: tuple[str, ...] = ()
    camera: Optional[Camera] = None
    down: tuple[float, float, float] = DEFAULT_DOWN
    solid_angle_coverage: float = field(default=float("nan"))

    def __post_init__(self) -> None:
        # the one place a pinhole K becomes its camera: every layout holds its source camera
        if self.camera is None:
            object.__setattr__(self, "camera", Pinhole.from_matrix(self.K, image_size=self.image_size))

    @property
    def source_camera(self) -> Camera:
        """The source camera (``camera``: given, or the pinhole of ``K`` and ``image_size`` when built from a K)."""
        return self.camera

    @property
    def is_ray(self) -> bool:
        """Whether the patches are mapped through the source camera's rays (a non-pinhole source, or an
        ``undistort`` view) rather than through homographies ``H`` (pinhole sources, crops, ``full``)."""
        return self.patches[0].H is None

    @property
    def depth_kind(self) -> str:
        """What ``merge_patches`` returns for this layout: "z" (homography layouts: z-depth of the camera ``K``)
        or "distance" (ray layouts: distance along each source pixel's ray)."""
        return "distance" if self.is_ray else "z"

    def footprint_outline(self, i: int, samples: int = 16) -> np.ndarray:
        """Patch i's border in the image, (P, 2) pixels: its corners for pinhole sources, else ``samples`` points
        per side projected through the source camera (points the camera cannot see are left out)."""
        p = self.patches[i]
        if p.H is not None:
            return p.footprint()
        return patch_outline(self.source_camera, p, samples)

    def __len__(self) -> int:
        return len(self.patches)

    def __iter__(self) -> Iterator[PatchCamera]:
        return iter(self.patches)

    def __getitem__(self, i: int) -> PatchCamera:
        return self.patches[i]

    @property
    def patch_size(self) -> tuple[int, int]:
        return self.patches[0].size

    @property
    def focal(self) -> float:
        return self.patches[0].focal

    def K_patches(self, *, dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
        """Patch intrinsics stacked, (N, 3, 3)."""
        return torch.as_tensor(np.stack([p.K for p in self.patches]), dtype=dtype, device=device)

    def homographies(self, *, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
        """Image-to-patch homographies stacked, (N, 3, 3)."""
        return torch.as_tensor(np.stack([p.H for p in self.patches]), dtype=dtype, device=device)

    def describe(self) -> str:
        """One line on what the model saw: patches, their size and focal, and any resize or padding on the way in."""
        h, w = self.patch_size
        H_img, W_img = self.image_size
        seen = ""
        if self.model_view is not None:
            (hr, wr), (hi, wi), f_in = self.model_view
            resized = (hr, wr) != (h, w)
            padded = (hi, wi) != (hr, wr)
            parts = []
            if resized:
                parts.append(f"resized to {hr}x{wr} at f'={f_in:.1f}")
            if padded:
                parts.append(f"padded to {hi}x{wi}")
            if parts:
                each = "" if self.method == "full" or len(self) == 1 else "each "
                seen = f", {each}{' and '.join(parts)} for the model"
        if self.method == "full":
            if not seen:
                seen = f" at f'={self.focal:.1f}"
            return f"full layout: 1 patch: the whole {H_img}x{W_img} image{seen}"
        n = len(self)
        what = f"the {H_img}x{W_img} image"
        if not self.camera.is_pinhole:
            what = f"the valid pixels of the {H_img}x{W_img} {self.camera.model} image"
            if self.is_ray and self.solid_angle_coverage == self.solid_angle_coverage:
                what += f" ({100 * self.solid_angle_coverage:.1f}% of its solid angle)"
        return (f"{self.method} layout: {n} {'patch' if n == 1 else 'patches'} of {h}x{w} at f'={self.focal:.1f}"
                f"{seen} covering {100 * self.coverage:.1f}% of {what}")


def patch_outline(camera: Camera, patch: PatchCamera, samples: int = 16) -> np.ndarray:
    """The border of a patch in the source image, (P, 2) pixels (points the camera cannot see left out)."""
    pts = patch_border_points(patch.size, samples)
    r = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ np.linalg.inv(patch.K).T @ patch.R
    xy, ok = camera.project(r)
    return xy[ok]


def make_patch(
    K_image: np.ndarray, center: tuple[float, float], size: tuple[int, int], *, method: Method = "warp",
    focal: Optional[float] = None, rotation: Rotation = "upright", roll: float = 0.0,
) -> PatchCamera:
    """The patch camera of one patch centred at image point ``center``.

    Convention: warp patches get K_patch = ``patch_intrinsics`` (principal point ((w-1)/2, (h-1)/2),
    focal f', default the image fy) and R = R_z(roll) R_toward: ``roll`` (radians) turns the patch about its
    optical axis after it is aimed at the centre (R_z(a) = [[cos a, -sin a, 0], [sin a, cos a, 0],
    [0, 0, 1]]; with y down a positive roll turns the content clockwise on screen), a training
    augmentation that keeps one resampling. Crop patches snap the centre so that the patch's top-left
    pixel is the integer image pixel (x0, y0), with K_patch = K.cropped(x0, y0), R = I (no roll).
    """
    K_image = np.asarray(K_image, np.float64)
    h, w = size
    if method == "warp":
        f = float(K_image[1, 1]) if focal is None else float(focal)
        K_patch = patch_intrinsics(size, f)
        R = rotations_z(np.array([float(roll)]))[0] @ rotation_toward(K_image, center, rotation)
        return PatchCamera((float(center[0]), float(center[1])), (h, w), K_patch, R,
                           homography_image_to_patch(K_patch, R, K_image))
    if roll != 0.0:
        raise ValueError(f"roll needs method='warp' (a crop has R = I), got roll={roll!r} with method={method!r}")
    x0 = int(math.floor(center[0] - (w - 1) / 2 + 0.5))
    y0 = int(math.floor(center[1] - (h - 1) / 2 + 0.5))
    K_patch = Intrinsics.from_matrix(K_image).cropped(x0, y0).numpy()
    H = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])  # = K_patch K_image^-1, exactly
    return PatchCamera((x0 + (w - 1) / 2, y0 + (h - 1) / 2), (h, w), K_patch, np.eye(3), H, crop_offset=(x0, y0))


def coverage_mask(layout: PatchLayout, step: int = 1) -> np.ndarray:
    """Boolean map of the image pixels (every ``step``-th) that some patch sees, (H // step, W // step)."""
    H_img, W_img = layout.image_size
    ys = np.arange(0, H_img, step, dtype=np.float64)
    xs = np.arange(0, W_img, step, dtype=np.float64)
    X, Y = np.meshgrid(xs, ys)
    pts = np.stack([X, Y, np.ones_like(X)], axis=-1)
    seen = np.zeros(X.shape, dtype=bool)
    for p in layout.patches:
        seen |= inside_patch(pts @ p.H.T, p.size)
    return seen


def inside_patch(q: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Whether homogeneous patch points q (..., 3) (H times image points) fall inside an (h, w) patch, in front of
    the camera: the rasterising rule of ``coverage_mask`` and of the planner's coverage. (...) bool."""
    h, w = size
    z = q[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = q[..., 0] / z
        v = q[..., 1] / z
    return (z > 0) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
