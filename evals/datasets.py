"""Evaluation data sets: each item is ``{"image": (H, W, 3) uint8 RGB, "depth": (H, W) float32 metres
(0 = invalid), "K": (3, 3) float64, "name": str}``; ``ManifestDataset`` items also carry ``"camera"`` (a
``patchwrap.cameras`` camera, any model) and ``"depth_kind"`` ("z" or "distance"), and have ``"K"`` only for
pinhole entries.

Formats (docs/evaluation.md): KITTI annotated depth PNG uint16 / 256; NYU (BTS layout) PNG / 1000; Cityscapes
depth = baseline fx / d with d = (p - 1) / 256 for p > 1; ``manifest.json`` lists image, depth,
depth_scale and K or a camera block per sample (``patchwrap.data.manifest``). A missing or unreadable file raises
an error naming the path; a KITTI image without annotated depth is skipped and counted (``skipped``), never
scored as zeros. ``names()`` lists
the items' names without reading them and ``fingerprint()`` what identifies the set (evaluate's ``run.json``).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Optional, Union

import cv2
import numpy as np

from patchwrap.cameras.files import read_kitti_calibration
from patchwrap.cameras.intrinsics import Intrinsics

__all__ = ["ManifestDataset", "KITTIEigen", "NYUv2", "Cityscapes", "read_rgb", "read_depth_png", "read_kitti_calib",
           "NYU_K"]

PathLike = Union[str, Path]

#: NYU Depth v2 colour camera (the BTS code's constants).
NYU_K = np.array([[518.8579, 0.0, 325.58245], [0.0, 519.46961, 253.73617], [0.0, 0.0, 1.0]])


def _existing(path: PathLike, what: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what} not found: {p}")
    return p


def read_rgb(path: PathLike) -> np.ndarray:
    """An image file as (H, W, 3) uint8 RGB."""
    p = _existing(path, "image")
    bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot read image {p}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_depth_png(path: PathLike, scale: float) -> np.ndarray:
    """A 16-bit depth PNG as float32 metres: value / scale, 0 = invalid."""
    p = _existing(path, "depth map")
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise ValueError(f"cannot read {p} as a single-channel 16-bit depth PNG")
    return raw.astype(np.float32) / np.float32(scale)


#: K from KITTI raw's ``calib_cam_to_cam.txt`` (``P_rect_02``) or an object calibration (``P2``): the core's reader.
read_kitti_calib = read_kitti_calibration


class _Dataset:
    samples: list[dict[str, Any]]
    skipped: list[str]
    #: attributes naming the folders read (what ``fingerprint`` records)
    _roots: tuple[str, ...] = ("root",)

    def __len__(self) -> int:
        return len(self.samples)

    def names(self) -> list[str]:
        """Every item's ``"name"``, in order, without reading an image."""
        return [self._name(s) for s in self.samples]

    def _name(self, sample: dict[str, Any]) -> str:
        return str(sample["name"])

    def fingerprint(self) -> dict[str, Any]:
        """What identifies this data set in an evaluation's ``run.json``: its type, folders, item count and names."""
        out: dict[str, Any] = {"type": type(self).__name__}
        for attr in self._roots:
            out[attr] = str(Path(getattr(self, attr)).resolve())
        names = self.names()
        return {**out, "count": len(names), "names": names}

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, i: int) -> dict[str, Any]:
        raise NotImplementedError


class ManifestDataset(_Dataset):
    """A folder with ``manifest.json`` (``patchwrap.data.manifest``): a list of ``{"image", "depth", "depth_scale",
    "K" | "camera", "depth_kind", "valid_mask"}`` (paths relative to the folder): the generic way to bring any data.

    Items: ``{"image", "depth", "camera", "depth_kind", "name"}`` and, for pinhole entries, ``"K"`` (3, 3) as
    before. ``camera`` is the entry's ``patchwrap.cameras`` camera (a ``Pinhole`` for a K), its ``valid_mask``
    PNG applied (``Camera.with_mask``); ``depth_kind`` what ``depth`` holds, "z" (default) or "distance" (along
    each pixel's ray). Ground truth where the camera sees nothing (outside the image circle, on a masked ego
    car) is set to 0 (invalid), so it is never scored. Entries sharing a camera block, mask and image size share
    one camera object: its per-pixel rays are computed once. A bad manifest raises ``ManifestError`` (a
    ValueError) naming the entry and key.
    """

    def __init__(self, path: PathLike) -> None:
        from patchwrap.data.manifest import read_manifest

        p = Path(path)
        manifest = p / "manifest.json" if p.is_dir() else p
        manifest = _existing(manifest, "manifest")
        parsed, self.root = read_manifest(manifest)
        self.entries = list(parsed)
        self.samples = []
        for i, e in enumerate(self.entries):
            missing = [k for k in ("depth", "depth_scale") if getattr(e, k) is None]
            if missing:
                raise ValueError(f"{manifest}: sample {i} ({e.image}) lacks {', '.join(missing)}")
            self.samples.append(e.model_dump(by_alias=True, exclude_none=True))
        self.skipped = []
        self.manifest = manifest
        self._manifest_sha256 = hashlib.sha256(manifest.read_bytes()).hexdigest()
        self._cameras: dict[tuple, Any] = {}

    def _name(self, sample: dict[str, Any]) -> str:
        return Path(sample["image"]).stem

    def fingerprint(self) -> dict[str, Any]:
        # the manifest holds each sample's camera and depth scale: its hash tells an edited one; the cameras, depth
        # kinds and mask files are listed as well (a mask PNG edited in place changes its hash)
        cameras: dict[str, dict[str, Any]] = {}
        for e in self.entries:
            block = {"model": "pinhole", "K": e.K.tolist()} if e.camera is None else dict(e.camera)
            desc = {"camera": block, "depth_kind": e.kind_of_depth}
            if e.valid_mask is not None:
                mask = self.root / e.valid_mask
                desc["valid_mask"] = e.valid_mask
                desc["valid_mask_sha256"] = hashlib.sha256(mask.read_bytes()).hexdigest() if mask.is_file() else None
            key = json.dumps(desc, sort_keys=True)
            cameras.setdefault(key, {**desc, "count": 0})["count"] += 1
        return {**super().fingerprint(), "manifest_sha256": self._manifest_sha256, "cameras": list(cameras.values())}

    def camera(self, i: int, image_size: Optional[tuple[int, int]] = None) -> Any:
        """The camera of item ``i`` (``ManifestEntry.source_camera``), shared by entries of the same camera."""
        e = self.entries[i]
        block = e.K.tolist() if e.camera is None else e.camera
        key = (json.dumps(block, sort_keys=True), e.valid_mask, e.camera_size or image_size)
        if key not in self._cameras:
            self._cameras[key] = e.source_camera(self.root, image_size, where=f"{self.manifest}: sample {i}")
        return self._cameras[key]

    def __getitem__(self, i: int) -> dict[str, Any]:
        e = self.entries[i]
        image = read_rgb(self.root / e.image)
        depth = read_depth_png(self.root / e.depth, float(e.depth_scale))
        size = image.shape[:2]
        if depth.shape != size:
            raise ValueError(f"{self.manifest}: sample {i}: depth {e.depth} is {depth.shape[1]}x{depth.shape[0]}, "
                             f"image {e.image} is {size[1]}x{size[0]}")
        camera = self.camera(i, size)
        if camera.mask is not None or not camera.is_pinhole:
            depth = np.where(camera.valid_mask(), depth, np.float32(0.0))
        item: dict[str, Any] = {"image": image, "depth": depth}
        if e.is_pinhole:
            item["K"] = Intrinsics.from_matrix(e.pinhole_K()).numpy()
        item.update({"camera": camera, "depth_kind": e.kind_of_depth, "name": self._name(self.samples[i])})
        return item


class KITTIEigen(_Dataset):
    """KITTI raw images with the annotated depth of the KITTI depth benchmark, on the Eigen test split.

    ``raw_root``: ``<date>/<drive>/image_02/data/<frame>.png`` and ``<date>/calib_cam_to_cam.txt`` (K from
    ``P_rect_02``). ``depth_root``: ``[train|val/]<drive>/proj_depth/groundtruth/image_02/<frame>.png``
    (uint16 / 256). ``split_file``: lines ``<date>/<drive>/image_02/data/<frame>.png ...`` (BTS) or
    ``<date>/<drive> <frame> l`` (Monodepth). Images without annotated depth are skipped and listed in
    ``skipped`` (652 of the 697 Eigen test images have it).
    """

    _roots = ("raw_root", "depth_root")

    def __init__(self, raw_root: PathLike, depth_root: PathLike, split_file: PathLike) -> None:
        self.raw_root, self.depth_root = Path(raw_root), Path(depth_root)
        split = _existing(split_file, "split file")
        self.samples, self.skipped = [], []
        for line in split.read_text().splitlines():
            parts = line.split()
            if not parts:
                continue
            if parts[0].endswith(".png"):
                rel = Path(parts[0])
                date, drive, frame = rel.parts[0], rel.parts[1], rel.stem
            else:
                date, drive = Path(parts[0]).parts[:2]
                frame = f"{int(parts[1]):010d}"
            image = self.raw_root / date / drive / "image_02" / "data" / f"{frame}.png"
            depth = self._find_depth(drive, frame)
            name = f"{drive}/{frame}"
            if depth is None:
                self.skipped.append(name)
                continue
            self.samples.append({"image": image, "depth": depth, "calib": self.raw_root / date / "calib_cam_to_cam.txt",
                                 "name": name})
        self._calib: dict[Path, np.ndarray] = {}

    def _find_depth(self, drive: str, frame: str) -> Optional[Path]:
        rel = Path(drive) / "proj_depth" / "groundtruth" / "image_02" / f"{frame}.png"
        for base in (self.depth_root, self.depth_root / "val", self.depth_root / "train"):
            if (base / rel).is_file():
                return base / rel
        return None

    def __getitem__(self, i: int) -> dict[str, Any]:
        s = self.samples[i]
        if s["calib"] not in self._calib:
            self._calib[s["calib"]] = read_kitti_calibration(s["calib"])
        return {"image": read_rgb(s["image"]), "depth": read_depth_png(s["depth"], 256.0),
                "K": self._calib[s["calib"]], "name": s["name"]}


class NYUv2(_Dataset):
    """NYU Depth v2 in the BTS layout: ``rgb_XXXXX.jpg`` beside ``sync_depth_XXXXX.png`` (PNG / 1000).

    With ``split_file`` (lines ``<rgb path> <depth path> [focal]``, relative to ``root``) those pairs;
    otherwise every pair found under ``root``. K is NYU's (``NYU_K``); evaluate inside the
    ``"nyu_eigen"`` crop.
    """

    def __init__(self, root: PathLike, split_file: Optional[PathLike] = None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"NYU root folder not found: {self.root}")
        self.samples, self.skipped = [], []
        if split_file is not None:
            for line in _existing(split_file, "split file").read_text().splitlines():
                parts = line.split()
                if len(parts) >= 2:
                    self.samples.append({"image": self.root / parts[0], "depth": self.root / parts[1]})
        else:
            for rgb in sorted(self.root.rglob("rgb_*.jpg")):
                depth = rgb.with_name(rgb.name.replace("rgb_", "sync_depth_").replace(".jpg", ".png"))
                if depth.is_file():
                    self.samples.append({"image": rgb, "depth": depth})
                else:
                    self.skipped.append(str(rgb.relative_to(self.root)))

    def _name(self, sample: dict[str, Any]) -> str:
        return str(Path(sample["image"]).relative_to(self.root).with_suffix(""))

    def __getitem__(self, i: int) -> dict[str, Any]:
        s = self.samples[i]
        return {"image": read_rgb(s["image"]), "depth": read_depth_png(s["depth"], 1000.0), "K": NYU_K.copy(),
                "name": self._name(s)}


class Cityscapes(_Dataset):
    """Cityscapes: ``leftImg8bit/<split>/<city>/<name>_leftImg8bit.png``, ``disparity/...<name>_disparity.png``
    and ``camera/...<name>_camera.json``; depth = baseline fx / d with d = (p - 1) / 256 for p > 1
    (p <= 1 invalid); K and baseline from the camera JSON."""

    def __init__(self, root: PathLike, split: str = "val") -> None:
        self.root = Path(root)
        images = self.root / "leftImg8bit" / split
        if not images.is_dir():
            raise FileNotFoundError(f"Cityscapes images not found: {images}")
        self.samples, self.skipped = [], []
        for img in sorted(images.rglob("*_leftImg8bit.png")):
            stem = img.name[: -len("_leftImg8bit.png")]
            rel = img.parent.relative_to(images)
            self.samples.append({
                "image": img,
                "disparity": self.root / "disparity" / split / rel / f"{stem}_disparity.png",
                "camera": self.root / "camera" / split / rel / f"{stem}_camera.json",
                "name": f"{rel}/{stem}",
            })

    def __getitem__(self, i: int) -> dict[str, Any]:
        s = self.samples[i]
        cam_path = _existing(s["camera"], "Cityscapes camera file")
        try:
            cam = json.loads(cam_path.read_text())
            fx, fy = float(cam["intrinsic"]["fx"]), float(cam["intrinsic"]["fy"])
            u0, v0 = float(cam["intrinsic"]["u0"]), float(cam["intrinsic"]["v0"])
            baseline = float(cam["extrinsic"]["baseline"])
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as exc:
            raise ValueError(f"cannot read intrinsics and baseline from {cam_path}: {exc}") from None
        p = read_depth_png(s["disparity"], 1.0)
        d = (p - 1.0) / 256.0
        depth = np.where(p > 1, baseline * fx / np.where(p > 1, d, 1.0), 0.0).astype(np.float32)
        K = Intrinsics(fx, fy, u0, v0).numpy()
        return {"image": read_rgb(s["image"]), "depth": depth, "K": K, "name": s["name"]}
