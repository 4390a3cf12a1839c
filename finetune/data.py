"""Training patches: random patch cameras over a depth data set, image and ground truth seen the same way.

``PatchDataset`` turns any data set of the evaluation readers (items ``{"image": (H, W, 3) uint8, "depth":
(H, W) metres, 0 = invalid, "K": (3, 3), "name"}``, optionally ``"camera"``, any ``patchwrap.cameras``
camera, and ``"depth_kind"``, "z" or "distance") into patches extracted exactly as at inference
(docs/finetuning.md; docs/conventions.md "Any camera"). Pinhole sources (a K, or a camera with ``is_pinhole``): a centre
drawn uniformly over the admissible ones (the layout's rule with its padding margin, so side views are
drawn), colour bilinearly through H^-1, ground truth by z' = z r_z. Other cameras (fisheye, MEI,
panoramas), method "warp": a patch direction drawn uniformly over the sphere cap within the camera's
``max_angle`` and kept when admissible (``patchwrap.planning.fov.admissible_directions``: at most ``padding`` of the
patch off the camera's valid pixels), so patches look sideways, and backward on a fisheye wider than 180
degrees or a panorama; the patch camera is upright about ``down`` (``patchwrap.planning.fov.make_ray_patch``), colour
is sampled through the source camera's projection, ground truth is z' = rho q_z from the item's depth of
either kind. Either way ground truth is splatted when sparse (``patchwrap.extract_depth``). Augmentations
keep that exact: a roll about the optical axis is composed into the patch rotation (one resampling), a
horizontal flip mirrors the finished patch (a pixel permutation; the sample is then the patch of the
mirrored image, whose K is ``K.flipped(W)``, whose camera is ``camera.flipped()``), colour jitter touches
only colours. Every draw comes from a generator seeded by (seed, epoch, index): the same samples for any
number of ``DataLoader`` workers.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, Optional

import numpy as np
import torch

from patchwrap.cameras import Camera, as_camera, camera_cache_key
from patchwrap.cameras.intrinsics import Intrinsics
from patchwrap.options import DEFAULT_DOWN, DEFAULT_FOV_PADDING, DEPTH_KINDS, Rotation
from patchwrap.planning.fov import admissible_directions, make_ray_patch
from patchwrap.planning.intervals import admissible
from patchwrap.planning.patch import PatchCamera, PatchLayout, make_patch
from patchwrap.sampling.extract import extract_depth, extract_patch_batch

__all__ = ["PatchDataset", "PatchDraw", "TrainMethod"]

TrainMethod = Literal["warp", "crop", "full"]

_CANDIDATES = 256
_TRIES = 16
#: Ray patches: candidates tested for admissibility in these slices, in order, until one is admissible.
_CHUNKS = ((0, 16), (16, 64), (64, _CANDIDATES))
#: Cameras (by content) whose per-pixel geometry, rays and valid mask, a PatchDataset keeps computed.
_CAMERA_CACHE = 8


@dataclass(frozen=True)
class PatchDraw:
    """What one sample drew: image ``index`` in the base data set, the patch camera (``center`` in image
    pixels, ``roll`` radians; ``patch.direction`` its optical axis in the source frame), whether the patch is
    mirrored, and the colour jitter (gamma, brightness, per-channel gains)."""

    index: int
    patch: PatchCamera
    roll: float
    flip: bool
    gamma: float
    brightness: float
    gains: tuple[float, float, float]


@dataclass(frozen=True, eq=False)
class _Source:
    """One base item as the patches read it: ``image`` (3, H, W) float, ``depth`` (H, W) of ``depth_kind``,
    ``K`` the pinhole K (``camera.pinhole_K()`` of a non-pinhole camera), ``camera`` None for pinhole sources
    (drawn through K) or the shared instance of a non-pinhole camera."""

    image: torch.Tensor
    depth: np.ndarray
    K: np.ndarray
    camera: Optional[Camera]
    depth_kind: str
    name: str


def _camera_key(camera: Camera) -> tuple:
    """A content key (``patchwrap.cameras.camera_cache_key``, exact): two equal cameras share one instance."""
    exact, arrays = camera_cache_key(camera)
    return exact, tuple(a.tobytes() for a in arrays)


class PatchDataset(torch.utils.data.Dataset):
    """Random training patches of a depth data set, ``len = len(dataset) * patches_per_image``.

    ``patch_size`` (h, w) is the patch the network sees (no resize follows, so it must already satisfy
    the model's constraints); ``focal`` the patch focal f' (warp; default the image fy, and for a non-pinhole
    camera its ``focal_per_radian``); ``method`` ``"warp"`` (rotated patch cameras), ``"crop"``
    (integer-offset crops, f' = f) or ``"full"`` (the whole image; ``patch_size`` must then be the image
    size or None). ``padding`` is the largest share of a patch outside the image (pinhole sources; default 0)
    or off the camera's valid pixels (warp patches of other cameras; default
    ``patchwrap.options.DEFAULT_FOV_PADDING``). ``augment`` switches on the flip (probability
    ``flip_probability``), the roll (uniform in +-``max_roll_deg``, warp only) and the colour jitter (gamma,
    brightness and per-channel gains in 1 +- ``jitter``). ``fill`` is the RGB in [0, 1] of patch pixels
    outside the image (the model's pad value); those pixels are not ``valid`` and carry no ground truth.
    ``down`` is the source-frame "down" direction that warp patches of non-pinhole cameras stand upright
    about (docs/conventions.md "Any camera"; their ``rotation`` is always upright).

    Items may carry ``"camera"`` (a ``patchwrap.cameras`` camera or its dict, of the image's size; it
    replaces ``"K"``) and ``"depth_kind"`` (``"z"`` or ``"distance"``: what ``"depth"`` holds; default the
    camera's ``default_depth_kind``, "z" with a K). A pinhole camera (``is_pinhole``) is drawn exactly as its
    K. A non-pinhole camera's per-pixel geometry is computed once per camera (by content, shared by items).

    A sample: ``image`` (3, h, w) float32 RGB in [0, 1], ``depth`` (h, w) float32 z-depth of the patch
    camera (0 = invalid), ``valid`` (h, w) bool (patch pixel inside the image, on a valid pixel of a
    non-pinhole camera), ``K`` (3, 3) float32 K' of the patch as fed (for camera-aware models), ``center``
    (2,) the drawn centre in image pixels of the unflipped image, ``direction`` (3,) the patch's optical axis
    in the unflipped source frame, ``roll``, ``flip``, ``index`` and ``name``.
    """

    def __init__(
        self,
        dataset: Sequence[dict[str, Any]],
        *,
        method: TrainMethod = "warp",
        patch_size: Optional[tuple[int, int]] = None,
        focal: Optional[float] = None,
        patches_per_image: int = 1,
        padding: Optional[float] = None,
        rotation: Rotation = "upright",
        augment: bool = True,
        flip_probability: float = 0.5,
        max_roll_deg: float = 5.0,
        jitter: float = 0.1,
        fill: Sequence[float] = (0.0, 0.0, 0.0),
        seed: int = 0,
        cache_size: int = 4,
        down: Sequence[float] = DEFAULT_DOWN,
    ) -> None:
        if not hasattr(dataset, "__getitem__") or not hasattr(dataset, "__len__"):
            raise TypeError(f"dataset must be indexable with a length (a patchwrap.evals.datasets reader), got "
                            f"{type(dataset).__name__}")
        if len(dataset) == 0:
            raise ValueError("dataset is empty: there is nothing to draw patches from")
        if method not in ("warp", "crop", "full"):
            raise ValueError(f"method must be 'warp', 'crop' or 'full', got {method!r}")
        if method != "full":
            if (patch_size is None or len(patch_size) != 2 or any(isinstance(v, bool) or int(v) != v or v < 1
                                                                  for v in patch_size)):
                raise ValueError(f"patch_size must be (h, w) positive integers for method={method!r}, got {patch_size!r}")
            patch_size = (int(patch_size[0]), int(patch_size[1]))
        if focal is not None and (method != "warp" or not (math.isfinite(focal) and focal > 0)):
            raise ValueError(f"focal must be a positive number and needs method='warp', got {focal!r} with {method!r}")
        if isinstance(patches_per_image, bool) or not isinstance(patches_per_image, int) or patches_per_image < 1:
            raise ValueError(f"patches_per_image must be a positive integer, got {patches_per_image!r}")
        if padding is not None and not 0.0 <= padding < 1.0:
            raise ValueError(f"padding must be in [0, 1) (the largest fraction of a patch outside the image), got {padding!r}")
        if not 0.0 <= flip_probability <= 1.0:
            raise ValueError(f"flip_probability must be in [0, 1], got {flip_probability!r}")
        if not 0.0 <= max_roll_deg < 90.0:
            raise ValueError(f"max_roll_deg must be in [0, 90) degrees, got {max_roll_deg!r}")
        if not 0.0 <= jitter < 1.0:
            raise ValueError(f"jitter must be in [0, 1), got {jitter!r}")
        if len(fill) != 3 or not all(0.0 <= float(c) <= 1.0 for c in fill):
            raise ValueError(f"fill must be RGB in [0, 1], got {fill!r}")
        g = np.asarray(down, np.float64).reshape(-1)
        if g.shape != (3,) or not np.all(np.isfinite(g)) or not np.linalg.norm(g) > 0:
            raise ValueError(f"down must be a finite non-zero 3-vector (the source frame's gravity direction), got {down!r}")
        self.dataset = dataset
        self.method, self.patch_size, self.focal = method, patch_size, focal
        self.patches_per_image, self.rotation = patches_per_image, rotation
        self.padding = None if padding is None else float(padding)
        self.augment, self.flip_probability = augment, float(flip_probability)
        self.max_roll = math.radians(max_roll_deg) if method == "warp" else 0.0
        self.jitter, self.fill, self.seed = float(jitter), tuple(float(c) for c in fill), int(seed)
        self.down = tuple(float(v) for v in g)
        self.epoch = 0
        self._cache: OrderedDict[int, _Source] = OrderedDict()
        self._cache_size = cache_size
        self._cameras: OrderedDict[tuple, Camera] = OrderedDict()

    def __len__(self) -> int:
        return len(self.dataset) * self.patches_per_image

    def set_epoch(self, epoch: int) -> None:
        """Draw the patches of ``epoch`` (call before each epoch, like ``DistributedSampler.set_epoch``)."""
        self.epoch = int(epoch)

    def _shared_camera(self, camera: Camera) -> Camera:
        """One instance per camera content (the ``_CAMERA_CACHE`` most recent kept): a reader that builds a new
        camera object on every read still pays for its valid pixels and rays once (``patchwrap.sampling.rays`` keeps
        them on the camera)."""
        key = _camera_key(camera)
        if key in self._cameras:
            self._cameras.move_to_end(key)
            return self._cameras[key]
        self._cameras[key] = camera
        if len(self._cameras) > _CAMERA_CACHE:
            self._cameras.popitem(last=False)
        return camera

    def _item(self, index: int) -> _Source:
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        item = self.dataset[index]
        rgb = np.asarray(item["image"])
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"dataset item {index}: image must be (H, W, 3) RGB, got {rgb.shape}")
        image = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)
        image = image.float() / 255.0 if rgb.dtype == np.uint8 else image.float()
        depth = np.asarray(item["depth"], np.float32)
        if depth.shape != rgb.shape[:2]:
            raise ValueError(f"dataset item {index}: depth {depth.shape} and image {rgb.shape[:2]} differ in size")
        camera = item.get("camera")
        if camera is not None:
            camera = as_camera(camera, rgb.shape[:2], f"dataset item {index}: camera")
            K = camera.pinhole_K()
            if camera.is_pinhole:
                if camera.mask is not None:  # a pinhole's mask only removes ground truth
                    depth = np.where(np.asarray(camera.mask, bool), depth, np.float32(0.0))
                camera = None
            else:
                camera = self._shared_camera(camera)
        elif "K" in item:
            K = Intrinsics.from_matrix(item["K"]).numpy()
        else:
            raise ValueError(f"dataset item {index} has neither 'camera' nor 'K'")
        kind = item.get("depth_kind")
        if kind is None:
            kind = "z" if camera is None else camera.default_depth_kind
        if kind not in DEPTH_KINDS:
            raise ValueError(f"dataset item {index}: depth_kind must be 'z' or 'distance', got {kind!r}")
        entry = _Source(image, depth, K, camera, kind, str(item.get("name", index)))
        self._cache[index] = entry
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return entry

    def _rng(self, i: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.seed, self.epoch, i]))

    def _padding(self, source: _Source) -> float:
        """The padding of a source: the given one, else 0 (pinhole, crop, full) or DEFAULT_FOV_PADDING (rays)."""
        if self.padding is not None:
            return self.padding
        return DEFAULT_FOV_PADDING if self._is_ray(source) else 0.0

    def _is_ray(self, source: _Source) -> bool:
        """Whether the source's patches are ray patches (warp patches of a non-pinhole camera)."""
        return source.camera is not None and self.method == "warp"

    def draw(self, i: int) -> PatchDraw:
        """The patch camera and augmentation of sample ``i`` in the current epoch (what ``__getitem__`` uses)."""
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} out of range for {len(self)} samples")
        index = i // self.patches_per_image
        source = self._item(index)
        image, K = source.image, source.K
        H_img, W_img = image.shape[-2:]
        padding = self._padding(source)
        rng = self._rng(i)
        # the same numbers are drawn whatever is switched on, so one setting never moves another's draws
        u_flip, u_colour = rng.random(), rng.uniform(-1.0, 1.0, 5)
        flip = bool(self.augment and u_flip < self.flip_probability)
        if self.augment and self.jitter > 0:
            gamma, brightness, *gains = (float(v) for v in 1.0 + self.jitter * u_colour)
        else:
            gamma, brightness, gains = 1.0, 1.0, [1.0, 1.0, 1.0]
        if self.method == "full":
            if self.patch_size is not None and tuple(self.patch_size) != (H_img, W_img):
                raise ValueError(f"method='full' feeds the whole {H_img}x{W_img} image; patch_size {self.patch_size} "
                                 "differs (leave it None)")
            patch = make_patch(K, ((W_img - 1) / 2, (H_img - 1) / 2), (H_img, W_img), method="crop")
            return PatchDraw(index, patch, 0.0, flip, gamma, brightness, tuple(gains))
        if self._is_ray(source):
            patch, roll = self._draw_ray_patch(rng, source, index, padding)
            return PatchDraw(index, patch, roll, flip, gamma, brightness, tuple(gains))
        h, w = self.patch_size
        for _ in range(_TRIES):
            centers = np.stack([rng.uniform(-0.5, W_img - 0.5, _CANDIDATES), rng.uniform(-0.5, H_img - 0.5, _CANDIDATES)], 1)
            u_roll = rng.uniform(-1.0, 1.0, _CANDIDATES)
            rolls = u_roll * self.max_roll if self.augment and self.max_roll > 0 else None
            ok = admissible(K, (H_img, W_img), centers, (h, w), method=self.method, focal=self.focal,
                            rotation=self.rotation, padding=padding, roll=rolls)
            hits = np.flatnonzero(ok)
            if len(hits):
                k = int(hits[0])
                roll = 0.0 if rolls is None else float(rolls[k])
                patch = make_patch(K, (float(centers[k, 0]), float(centers[k, 1])), (h, w), method=self.method,
                                   focal=self.focal, rotation=self.rotation, roll=roll)
                return PatchDraw(index, patch, roll, flip, gamma, brightness, tuple(gains))
        f = K[1, 1] if self.focal is None or self.method == "crop" else self.focal
        raise ValueError(f"no admissible centre for {self.method} patches of {h}x{w} at f'={f:.1f} in the "
                         f"{H_img}x{W_img} image {index} (padding {padding}): use a smaller patch_size, a "
                         "larger focal (a narrower patch) or a larger padding")

    def _draw_ray_patch(self, rng: np.random.Generator, source: _Source, index: int, padding: float
                        ) -> tuple[PatchCamera, float]:
        """A warp patch of a non-pinhole camera: directions uniform over the sphere cap within ``max_angle``
        (z = cos theta uniform), the first admissible one (with its roll) taken."""
        camera = source.camera
        h, w = self.patch_size
        f = float(self.focal if self.focal is not None else camera.focal_per_radian)
        if self.rotation != "upright":
            raise ValueError(f"rotation={self.rotation!r} applies to pinhole sources: warp patches of the "
                             f"{camera.model} camera of item {index} stand upright about down={self.down}")
        cos_max = math.cos(min(float(camera.max_angle), math.pi))
        for _ in range(_TRIES):
            u = rng.random((_CANDIDATES, 2))
            z = 1.0 - u[:, 0] * (1.0 - cos_max)
            r, phi = np.sqrt(np.clip(1.0 - z * z, 0.0, None)), 2.0 * math.pi * u[:, 1]
            directions = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
            u_roll = rng.uniform(-1.0, 1.0, _CANDIDATES)
            rolls = u_roll * self.max_roll if self.augment and self.max_roll > 0 else None
            # the first admissible candidate, tested in growing chunks (the same pick as testing all at once)
            for a, b in _CHUNKS:
                ok = admissible_directions(camera, directions[a:b], (h, w), f, padding=padding, down=self.down,
                                           roll=None if rolls is None else rolls[a:b])
                hits = np.flatnonzero(ok)
                if len(hits):
                    k = a + int(hits[0])
                    roll = 0.0 if rolls is None else float(rolls[k])
                    return make_ray_patch(camera, directions[k], (h, w), f, down=self.down, roll=roll), roll
        H_img, W_img = camera.image_size
        raise ValueError(f"no admissible direction for warp patches of patch_size={h}x{w} at focal f'={f:.1f} in the "
                         f"{H_img}x{W_img} {camera.model} camera of image {index} (padding={padding}: the largest share "
                         "of a patch off the camera's valid pixels): use a smaller patch_size, a larger focal (a narrower "
                         "patch) or a larger padding")

    def layout(self, draw: PatchDraw) -> PatchLayout:
        """The one-patch layout of a draw, for ``extract_patches`` / ``extract_depth``."""
        source = self._item(draw.index)
        size = tuple(source.image.shape[-2:])
        padding = self._padding(source)
        if source.camera is None:
            return PatchLayout(size, source.K, (draw.patch,), self.method, self.rotation, padding)
        layout = PatchLayout(size, source.K, (draw.patch,), self.method, "upright" if self._is_ray(source) else
                             self.rotation, padding, camera=source.camera, down=self.down)
        return layout

    def __getitem__(self, i: int) -> dict[str, Any]:
        d = self.draw(i)
        source = self._item(d.index)
        layout = self.layout(d)
        batch = extract_patch_batch(source.image.unsqueeze(0), [layout], fill=self.fill, cache=False)
        patch, valid = batch.patches[0], batch.valid[0]
        if source.camera is None and source.depth_kind == "z":
            gt = extract_depth(source.depth, layout).depth[0]
        else:
            gt = extract_depth(source.depth, layout, depth_kind=source.depth_kind).depth[0]
        if d.gamma != 1.0 or d.brightness != 1.0 or d.gains != (1.0, 1.0, 1.0):
            gains = torch.tensor(d.gains, dtype=patch.dtype).view(3, 1, 1)
            jittered = (patch.clamp(0, 1) ** d.gamma * d.brightness * gains).clamp(0, 1)
            fill = torch.tensor(self.fill, dtype=patch.dtype).view(3, 1, 1)
            patch = torch.where(valid, jittered, fill)
        K_patch = Intrinsics.from_matrix(d.patch.K)
        if d.flip:
            # K' of a warp patch is symmetric ((w - 1) / 2): the mirrored patch keeps it; a crop's is mirrored
            patch, valid, gt = patch.flip(-1), valid.flip(-1), gt.flip(-1)
            K_patch = K_patch.flipped(patch.shape[-1])
        return {
            "image": patch.contiguous(),
            "depth": gt.float().contiguous(),
            "valid": valid.contiguous(),
            "K": torch.as_tensor(K_patch.numpy(), dtype=torch.float32),
            "center": torch.tensor(d.patch.center, dtype=torch.float64),
            "direction": torch.as_tensor(d.patch.direction, dtype=torch.float64),
            "roll": d.roll,
            "flip": d.flip,
            "index": d.index,
            "name": source.name,
        }
