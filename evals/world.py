"""A procedural street world with exact metric depth, rendered by vectorised ray casting through a pinhole K
or any camera of ``patchwrap.cameras`` (fisheye, MEI, panorama).

A street (``make_street``) is a list of primitives: axis-aligned rectangles (road, sidewalks, kerb faces,
the ground beyond), axis-aligned boxes (buildings, car bodies and cabins, the building closing the
street), vertical cylinders (poles, tree trunks, pedestrians) and spheres (tree crowns), each with a
material and an albedo. ``cast`` intersects the ray of every pixel with them and keeps the nearest hit;
``render`` shades it (Lambertian sun + ambient, metric textures, sky gradient where nothing is hit).
``StreetWorld`` serves frames in the evaluation item format of ``patchwrap.evals.datasets``; ``write_manifest``
writes them as a ``manifest.json`` folder.

Convention: world axes are camera-like: x right (across the street), y down, z forward along the street.
The road is the plane y = 0 between x = -half_width and x = +half_width; things above it have y < 0. The
camera sits at C = (pose.x, -pose.height, pose.z); its camera-to-world rotation is R = R_x(pitch) R_z(roll),
R_x(a) = [[1, 0, 0], [0, cos a, -sin a], [0, sin a, cos a]], R_z(a) = [[cos a, -sin a, 0], [sin a, cos a, 0],
[0, 0, 1]]: a positive pitch looks up (the optical axis gains a negative y), a positive roll turns the
camera's x axis toward +y. Pixel (column i, row j) is centred at (i, j). Through a pinhole K its ray is
d = R K^-1 (i, j, 1), so the hit parameter t of the world point C + t d is the camera z-depth (metres) and
the distance is t ||K^-1 (i, j, 1)||. Through a ``Camera`` its ray is d = R r with r the camera's unit ray of
the pixel (``Camera.pixel_rays``), so t is the distance ||X|| and the z-depth is t r_z, undefined (0) at or
beyond 90 degrees off axis; pixels the camera does not see (outside the image circle, ``Camera.valid_mask``)
hit nothing and are marked invalid. Depth 0 = sky (or no valid depth).
"""

from __future__ import annotations

import json
import math
import weakref
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

import cv2
import numpy as np
import torch

from patchwrap.cameras import Camera, Equirectangular, Fisheye, Mei, Pinhole, camera_from_dict
from patchwrap.data.io import atomic_write, write_depth_png, write_image, write_json
from patchwrap.options import DEPTH_KINDS

__all__ = ["PRESETS", "MATERIALS", "preset_camera", "preset_source_camera", "preset_pose", "CameraPose", "Street",
           "make_street", "random_pose", "cast", "render", "render_frame", "StreetWorld", "TRAIN_SEEDS", "TEST_SEEDS",
           "write_manifest", "camera_rotation", "DEPTH_KINDS"]

PathLike = Union[str, Path]


def _pinhole(f: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


#: Camera presets: name -> ((H, W), K) for the pinhole presets ("kitti": KITTI's P2 camera; "wide": 120 degrees
#: of horizontal FOV), a ``patchwrap.cameras`` Camera for the others: "fisheye190" (Kannala-Brandt, 1024 x 1024,
#: 190 degrees: image circle of max_angle 95 degrees, radius 497.5 px, inside the image), "kitti360" (MEI with the
#: calibration of KITTI-360's image_02, 1400 x 1400, max_angle 100 degrees, no ego mask; looking forward here)
#: and "panorama" (full-sphere equirectangular, 1024 x 512, horizon on the middle row for a level camera).
#: ``preset_source_camera`` gives every preset as a Camera.
PRESETS: dict[str, Union[tuple[tuple[int, int], np.ndarray], Camera]] = {
    "kitti": ((375, 1242), np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])),
    "wide": ((375, 1242), _pinhole(621.0 / math.tan(math.radians(60.0)), 620.5, 187.0)),
    "fisheye190": Fisheye(fx=295.0, fy=295.0, cx=512.8, cy=510.6, k1=0.02, k2=-0.005, k3=0.0, k4=0.0, width=1024,
                          height=1024, max_angle=math.radians(95.0)),
    # /work/shared/data/kitti360_fisheye/manifest.json (KITTI-360 image_02.yaml), without its ego-car mask
    "kitti360": Mei(fx=1336.3220825849971, fy=1335.7883350012958, cx=716.9432351012632, cy=705.7649830822158,
                    xi=2.213404750785489, k1=0.01679823566011368, k2=1.6548773243373522, p1=0.00042223943394772046,
                    p2=0.00042462134260997584, width=1400, height=1400, max_angle=math.radians(100.0)),
    "panorama": Equirectangular(width=1024, height=512),
}

#: Depth kinds of ``render``: camera z-depth or distance along the ray (docs/conventions.md "Depth kinds").

#: Material ids of ``cast``'s "material" map (0 = sky, nothing hit).
MATERIALS: dict[str, int] = {
    "sky": 0, "road": 1, "marking": 2, "kerb": 3, "sidewalk": 4, "ground": 5, "building": 6, "window": 7,
    "car": 8, "car_glass": 9, "pole": 10, "trunk": 11, "crown": 12, "pedestrian": 13,
}
_M = MATERIALS

#: Disjoint seed splits: held-out frames are streets never generated for training.
TRAIN_SEEDS = range(0, 10_000)
TEST_SEEDS = range(1_000_000, 1_010_000)

_SUN = np.array([-0.45, -0.75, 0.48]) / np.linalg.norm([-0.45, -0.75, 0.48])
_SKY_HORIZON = np.array([0.80, 0.86, 0.93])
_SKY_ZENITH = np.array([0.33, 0.52, 0.84])
_TINY = 1e-15


def _preset(name: str) -> Union[tuple[tuple[int, int], np.ndarray], Camera]:
    if name not in PRESETS:
        raise ValueError(f"unknown camera preset {name!r}; presets: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]


def preset_camera(name: str) -> tuple[tuple[int, int], np.ndarray]:
    """((H, W), K) of a pinhole preset (a copy of K); ValueError naming the presets for an unknown name, and
    for a preset that is no pinhole camera (``preset_source_camera`` gives those)."""
    preset = _preset(name)
    if isinstance(preset, Camera):
        raise ValueError(f"camera preset {name!r} is a {preset.model} camera, not a pinhole K: use "
                         f"preset_source_camera({name!r}); pinhole presets: "
                         f"{', '.join(sorted(n for n, p in PRESETS.items() if not isinstance(p, Camera)))}")
    size, K = preset
    return size, K.copy()


def preset_source_camera(name: str) -> Camera:
    """Any preset as a ``patchwrap.cameras`` Camera (``Pinhole.from_matrix(K, image_size=(H, W))`` for the pinhole
    presets); ValueError naming the presets for an unknown name."""
    preset = _preset(name)
    if isinstance(preset, Camera):
        return preset
    size, K = preset
    return Pinhole.from_matrix(K.copy(), image_size=size)


@dataclass(frozen=True)
class CameraPose:
    """The camera in the street: height above the road (m), pitch and roll (radians), lateral offset x (m),
    position z along the street (m).

    Convention: camera centre (x, -height, z) in world coordinates, rotation R = R_x(pitch) R_z(roll)
    (module docstring); positive pitch looks up.
    """

    height: float = 1.65
    pitch: float = 0.0
    roll: float = 0.0
    x: float = 0.0
    z: float = 0.0


@dataclass(frozen=True, eq=False)
class Street:
    """One generated street, deterministic from its seed.

    Primitives, in the global object order rects, boxes, cylinders, spheres (``material``, ``albedo`` and
    ``bay`` are indexed by that order):

    - ``rects`` (Nr, 6): axis-aligned rectangles [x0, y0, z0, x1, y1, z1]; exactly one axis has lo == hi
      (the rectangle's plane);
    - ``boxes`` (Nb, 6): axis-aligned boxes [x0, y0, z0, x1, y1, z1] with lo < hi;
    - ``cylinders`` (Nc, 5): vertical cylinders [cx, cz, radius, y_top, y_bottom] (y_top < y_bottom, y down)
      with a top cap;
    - ``spheres`` (Ns, 4): [cx, cy, cz, radius];
    - ``material`` (N,) material ids (``MATERIALS``); ``albedo`` (N, 3) RGB in [0, 1]; ``bay`` (N,) window bay
      width of buildings (m), 0 for other primitives.

    Convention: world frame of the module docstring (road plane y = 0, y down, street along +z).
    """

    seed: int
    half_width: float
    sidewalk_width: float
    kerb_height: float
    length: float
    rects: np.ndarray
    boxes: np.ndarray
    cylinders: np.ndarray
    spheres: np.ndarray
    material: np.ndarray
    albedo: np.ndarray
    bay: np.ndarray

    @property
    def count(self) -> int:
        """Number of primitives."""
        return len(self.material)


class _Builder:
    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.items: dict[str, list[tuple[list[float], int, np.ndarray, float]]] = {
            "rects": [], "boxes": [], "cylinders": [], "spheres": []}

    def add(self, kind: str, geometry: list[float], material: str, albedo: Sequence[float], vary: float = 0.06,
            bay: float = 0.0) -> None:
        colour = np.clip(np.asarray(albedo, dtype=np.float64) * (1.0 + self.rng.uniform(-vary, vary, 3)), 0.0, 1.0)
        self.items[kind].append((list(map(float, geometry)), _M[material], colour, bay))

    def box(self, x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, material: str,
            albedo: Sequence[float], vary: float = 0.06, bay: float = 0.0) -> None:
        self.add("boxes", [x0, y0, z0, x1, y1, z1], material, albedo, vary, bay)

    def arrays(self) -> dict[str, np.ndarray]:
        widths = {"rects": 6, "boxes": 6, "cylinders": 5, "spheres": 4}
        out: dict[str, np.ndarray] = {}
        materials, albedos, bays = [], [], []
        for kind, width in widths.items():
            rows = self.items[kind]
            out[kind] = np.array([r[0] for r in rows], dtype=np.float64).reshape(len(rows), width)
            materials += [r[1] for r in rows]
            albedos += [r[2] for r in rows]
            bays += [r[3] for r in rows]
        out["material"] = np.array(materials, dtype=np.int16)
        out["albedo"] = np.array(albedos, dtype=np.float64).reshape(-1, 3)
        out["bay"] = np.array(bays, dtype=np.float64)
        return out


_FACADES = [(0.72, 0.62, 0.50), (0.80, 0.76, 0.68), (0.62, 0.42, 0.34), (0.70, 0.70, 0.72), (0.86, 0.82, 0.70),
            (0.55, 0.52, 0.48), (0.78, 0.66, 0.56), (0.60, 0.64, 0.66)]
_CARS = [(0.75, 0.75, 0.77), (0.12, 0.12, 0.14), (0.60, 0.08, 0.08), (0.10, 0.20, 0.48), (0.85, 0.85, 0.85),
         (0.40, 0.42, 0.45), (0.20, 0.35, 0.25), (0.70, 0.55, 0.20)]
_CLOTHES = [(0.15, 0.15, 0.20), (0.55, 0.20, 0.20), (0.20, 0.30, 0.55), (0.45, 0.40, 0.30), (0.70, 0.70, 0.65),
            (0.25, 0.45, 0.30)]


def _pick(rng: np.random.Generator, palette: list[tuple[float, float, float]]) -> tuple[float, float, float]:
    return palette[int(rng.integers(len(palette)))]


def _ground(b: _Builder, hw: float, sw: float, kerb: float, z0: float, z1: float, x_far: float) -> None:
    b.add("rects", [-hw, 0.0, z0, hw, 0.0, z1], "road", (0.30, 0.30, 0.31), 0.04)
    for s in (-1.0, 1.0):
        xs, xg = sorted([s * hw, s * (hw + sw)]), sorted([s * (hw + sw), s * x_far])
        b.add("rects", [xs[0], -kerb, z0, xs[1], -kerb, z1], "sidewalk", (0.62, 0.61, 0.58), 0.04)
        b.add("rects", [xg[0], -kerb, z0, xg[1], -kerb, z1], "ground", (0.36, 0.40, 0.26), 0.08)
        b.add("rects", [s * hw, -kerb, z0, s * hw, 0.0, z1], "kerb", (0.70, 0.69, 0.66), 0.03)


def _buildings(b: _Builder, rng: np.random.Generator, inner: float, z0: float, length: float, s: float) -> None:
    z = z0
    while z < length:
        if rng.random() < 0.25:
            z += rng.uniform(3.0, 12.0)
            continue
        z1 = min(z + rng.uniform(8.0, 30.0), length)
        x_in = inner + rng.uniform(0.0, 3.0)
        x_out = x_in + rng.uniform(10.0, 20.0)
        xs = sorted([s * x_in, s * x_out])
        b.box(xs[0], xs[1], -rng.uniform(6.0, 25.0), 0.0, z, z1, "building", _pick(rng, _FACADES), 0.08,
              bay=rng.uniform(2.5, 3.5))
        z = z1


def _car(b: _Builder, rng: np.random.Generator, x: float, z: float) -> float:
    length, width, height = rng.uniform(4.2, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.6)
    colour = _pick(rng, _CARS)
    b.box(x - width / 2, x + width / 2, -0.95, -0.2, z, z + length, "car", colour, 0.05)
    cabin_z = z + length * rng.uniform(0.22, 0.3)
    b.box(x - width / 2 + 0.08, x + width / 2 - 0.08, -height, -0.95, cabin_z, cabin_z + length * 0.5, "car_glass",
          (0.16, 0.18, 0.21), 0.05)
    return length


def _parked_cars(b: _Builder, rng: np.random.Generator, hw: float, length: float, s: float) -> None:
    z = rng.uniform(-12.0, 4.0)
    while z < length - 12.0:
        if rng.random() < 0.7:
            x = s * (hw - 0.35 - 0.95 - rng.uniform(0.05, 0.2))
            z += _car(b, rng, x, z) + rng.uniform(0.8, 3.0)
        else:
            z += rng.uniform(3.0, 10.0)


def _lane_cars(b: _Builder, rng: np.random.Generator, hw: float, length: float) -> None:
    placed: list[tuple[float, float]] = []
    for _ in range(int(rng.integers(2, 7))):
        s = 1.0 if rng.random() < 0.5 else -1.0
        z = rng.uniform(10.0, length - 20.0)
        if all(ps != s or abs(pz - z) > 7.0 for ps, pz in placed):
            placed.append((s, z))
            _car(b, rng, s * hw / 2 + rng.uniform(-0.25, 0.25), z)


def _street_furniture(b: _Builder, rng: np.random.Generator, hw: float, sw: float, kerb: float, length: float,
                      s: float) -> None:
    z = rng.uniform(0.0, 20.0)
    while z < length:
        b.add("cylinders", [s * (hw + 0.4), z, 0.08, -kerb - rng.uniform(4.0, 8.0), -kerb], "pole", (0.45, 0.46, 0.48))
        z += rng.uniform(20.0, 35.0)
    z = rng.uniform(2.0, 12.0)
    while z < length:
        if rng.random() < 0.7:
            trunk_h, crown = rng.uniform(2.2, 3.5), rng.uniform(1.2, 2.2)
            x = s * (hw + sw - 0.8)
            b.add("cylinders", [x, z, rng.uniform(0.12, 0.2), -kerb - trunk_h, -kerb], "trunk", (0.36, 0.26, 0.18))
            b.add("spheres", [x, -kerb - trunk_h - 0.6 * crown, z, crown], "crown", (0.22, 0.42, 0.18), 0.15)
        z += rng.uniform(8.0, 15.0)
    for _ in range(int(rng.integers(2, 8))):
        b.add("cylinders", [s * rng.uniform(hw + 0.6, hw + sw - 0.3), rng.uniform(3.0, length - 10.0),
                            rng.uniform(0.2, 0.28), -kerb - rng.uniform(1.6, 1.9), -kerb], "pedestrian",
              _pick(rng, _CLOTHES), 0.1)


def make_street(seed: int) -> Street:
    """A random street, deterministic from ``seed``: road of half width 3.5-5 m, sidewalks 2-4 m on kerbs of
    0.10-0.18 m, buildings on both sides to z = 150-250 m (closed by a building across the street), parked
    and driving cars, poles, trees and pedestrians."""
    rng = np.random.default_rng([int(seed), 0])
    hw, sw, kerb = rng.uniform(3.5, 5.0), rng.uniform(2.0, 4.0), rng.uniform(0.10, 0.18)
    length = rng.uniform(150.0, 250.0)
    z0, x_far = -40.0, hw + sw + 40.0
    b = _Builder(rng)
    _ground(b, hw, sw, kerb, z0, length, x_far)
    for s in (-1.0, 1.0):
        _buildings(b, rng, hw + sw, z0, length, s)
    b.box(-x_far, x_far, -rng.uniform(10.0, 30.0), 0.0, length, length + 20.0, "building", _pick(rng, _FACADES), 0.08,
          bay=rng.uniform(2.5, 3.5))
    for s in (-1.0, 1.0):
        _parked_cars(b, rng, hw, length, s)
    _lane_cars(b, rng, hw, length)
    for s in (-1.0, 1.0):
        _street_furniture(b, rng, hw, sw, kerb, length, s)
    return Street(seed=int(seed), half_width=hw, sidewalk_width=sw, kerb_height=kerb, length=length, **b.arrays())


def random_pose(seed: int) -> CameraPose:
    """A jittered camera pose, deterministic from ``seed``: height 1.5-1.8 m, pitch +-2 deg, roll +-1.5 deg,
    lateral offset +-1 m."""
    rng = np.random.default_rng([int(seed), 1])
    return CameraPose(height=float(rng.uniform(1.5, 1.8)), pitch=math.radians(rng.uniform(-2.0, 2.0)),
                      roll=math.radians(rng.uniform(-1.5, 1.5)), x=float(rng.uniform(-1.0, 1.0)))


def _preset_pose(preset: str, seed: int, street: Optional[Street]) -> CameraPose:
    pose = random_pose(seed)
    if preset != "panorama":
        return pose
    assert street is not None
    rng = np.random.default_rng([int(seed), 2])
    margin = 0.5
    for _ in range(1000):
        z = float(rng.uniform(30.0, 80.0))
        C = np.array([pose.x, -pose.height, z])
        if not np.any(np.all((street.boxes[:, :3] - margin < C) & (C < street.boxes[:, 3:] + margin), axis=1)):
            return CameraPose(height=pose.height, pitch=0.0, roll=0.0, x=pose.x, z=z)
    raise RuntimeError(f"no free panorama position in street {seed}")  # pragma: no cover - never seen


def preset_pose(preset: str, seed: int) -> CameraPose:
    """The camera pose of frame ``seed`` of a preset (``render_frame``). The car cameras (kitti, wide, fisheye190,
    kitti360: looking forward along the street) take ``random_pose(seed)``. The panorama is level (pitch = roll
    = 0, as gravity-aligned panoramas are, so the horizon is the middle row) at random_pose's height (1.5-1.8 m,
    head height) and lateral offset, 30-80 m into the street (its back half sees 70 m or more of street
    instead of the street's end at z = -40 m) and at least 0.5 m clear of every box (cars)."""
    _preset(preset)
    return _preset_pose(preset, seed, make_street(seed) if preset == "panorama" else None)


def camera_rotation(pose: CameraPose) -> np.ndarray:
    """Camera-to-world rotation (3, 3): R = R_x(pitch) R_z(roll) (module docstring)."""
    cp, sp, cr, sr = math.cos(pose.pitch), math.sin(pose.pitch), math.cos(pose.roll), math.sin(pose.roll)
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    Rz = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return Rx @ Rz


def _rays(K: np.ndarray, size: tuple[int, int], R: np.ndarray) -> np.ndarray:
    """World ray directions (H, W, 3) R K^-1 (i, j, 1) of every pixel centre."""
    H, W = size
    Kinv = np.linalg.inv(np.asarray(K, dtype=np.float64))
    M = R @ Kinv
    i = np.arange(W, dtype=np.float64)
    j = np.arange(H, dtype=np.float64)
    return (M[:, 0] * i[None, :, None] + M[:, 1] * j[:, None, None] + M[:, 2])


#: Corner index pairs of the 12 edges of a box whose corners are ordered x-major, then y, then z.
_BOX_EDGES = np.array([(a, a | bit) for a in range(8) for bit in (1, 2, 4) if not a & bit])


def _screen_box(lo: np.ndarray, hi: np.ndarray, K: np.ndarray, R: np.ndarray, C: np.ndarray,
                size: tuple[int, int]) -> Optional[tuple[slice, slice]]:
    """Pixel rows and columns that can see the world box [lo, hi]: the bounds of the projection of its part in
    front of the camera (corners in front, and the points where its edges cross the plane z_cam = 1e-6);
    None when the box is entirely behind the camera or projects outside the image."""
    H, W = size
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cam = (corners - C) @ R
    near = 1e-6
    front = cam[:, 2] > near
    if not front.any():
        return None
    points = [cam[front]]
    if not front.all():
        a, b = _BOX_EDGES[:, 0], _BOX_EDGES[:, 1]
        cross = front[a] != front[b]
        za, zb = cam[a[cross], 2], cam[b[cross], 2]
        w = (near - za) / (zb - za)
        points.append(cam[a[cross]] + w[:, None] * (cam[b[cross]] - cam[a[cross]]))
    p = np.concatenate(points) @ np.asarray(K, dtype=np.float64).T
    u = np.clip(p[:, 0] / p[:, 2], -1.0, W + 1.0)
    v = np.clip(p[:, 1] / p[:, 2], -1.0, H + 1.0)
    x0, x1 = max(0, math.floor(u.min()) - 1), min(W, math.ceil(u.max()) + 2)
    y0, y1 = max(0, math.floor(v.min()) - 1), min(H, math.ceil(v.max()) + 2)
    if x0 >= x1 or y0 >= y1:
        return None
    return slice(y0, y1), slice(x0, x1)


def _safe(d: np.ndarray) -> np.ndarray:
    return np.where(np.abs(d) < _TINY, _TINY, d)


def _hit_rect(o: np.ndarray, d: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k = int(np.argmin(g[3:] - g[:3]))
    t = (g[k] - o[k]) / _safe(d[..., k])
    ok = t > 0.0
    for a in range(3):
        if a != k:
            p = o[a] + t * d[..., a]
            ok &= (p >= g[a]) & (p <= g[a + 3])
    n = np.zeros(d.shape)
    n[..., k] = -np.sign(d[..., k])
    return np.where(ok, t, np.inf), n


def _hit_box(o: np.ndarray, d: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    inv = 1.0 / _safe(d)
    t1 = (g[:3] - o) * inv
    t2 = (g[3:] - o) * inv
    tmin = np.minimum(t1, t2)
    near = tmin.max(axis=-1)
    far = np.maximum(t1, t2).min(axis=-1)
    axis = tmin.argmax(axis=-1)
    n = np.zeros(d.shape)
    np.put_along_axis(n, axis[..., None], -np.sign(np.take_along_axis(d, axis[..., None], -1)), -1)
    return np.where((near <= far) & (near > 0.0), near, np.inf), n


def _hit_cylinder(o: np.ndarray, d: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cx, cz, r, y_top, y_bot = g
    fx, fz = o[0] - cx, o[2] - cz
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    a = dx * dx + dz * dz
    b = dx * fx + dz * fz
    disc = b * b - a * (fx * fx + fz * fz - r * r)
    t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(a, _TINY)
    y = o[1] + t_side * dy
    t_side = np.where((disc >= 0.0) & (a > _TINY) & (t_side > 0.0) & (y >= y_top) & (y <= y_bot), t_side, np.inf)
    t_cap = (y_top - o[1]) / _safe(dy)
    px, pz = fx + t_cap * dx, fz + t_cap * dz
    t_cap = np.where((t_cap > 0.0) & (px * px + pz * pz <= r * r), t_cap, np.inf)
    side = t_side <= t_cap
    t = np.minimum(t_side, t_cap)
    tt = np.where(np.isfinite(t), t, 0.0)
    n = np.stack([np.where(side, (fx + tt * dx) / r, 0.0), np.where(side, 0.0, -np.sign(dy)),
                  np.where(side, (fz + tt * dz) / r, 0.0)], axis=-1)
    return t, n


def _hit_sphere(o: np.ndarray, d: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    f = o - g[:3]
    r = g[3]
    a = np.einsum("...i,...i->...", d, d)
    b = d @ f
    disc = b * b - a * (f @ f - r * r)
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    t = np.where((disc >= 0.0) & (t > 0.0), t, np.inf)
    tt = np.where(np.isfinite(t), t, 0.0)
    return t, (f + tt[..., None] * d) / r


def _bounds(kind: str, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if kind in ("rects", "boxes"):
        return g[:3], g[3:]
    if kind == "cylinders":
        cx, cz, r, y_top, y_bot = g
        return np.array([cx - r, y_top, cz - r]), np.array([cx + r, y_bot, cz + r])
    return g[:3] - g[3], g[:3] + g[3]


_HIT = {"rects": _hit_rect, "boxes": _hit_box, "cylinders": _hit_cylinder, "spheres": _hit_sphere}


def _cell_hash(seed: int, *cells: np.ndarray) -> np.ndarray:
    """Uniform [0, 1) values, a deterministic hash of integer cell coordinates (arrays of one shape)."""
    h = np.full(cells[0].shape, (int(seed) * 0x9E3779B97F4A7C15 + 0x632BE59BD9B4E019) % 2**64, dtype=np.uint64)
    for c in cells:
        h ^= np.asarray(c, dtype=np.int64).view(np.uint64)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(31)
        h *= np.uint64(0x94D049BB133111EB)
        h ^= h >> np.uint64(29)
    return (h >> np.uint64(11)).astype(np.float64) / float(2**53)


def _face_coords(point: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-face coordinates (u horizontal, v = height above the road) of hit points, from the dominant axis
    of the normal: (z, -y) on x faces, (x, z) on y faces, (x, -y) on z faces."""
    axis = np.abs(normal).argmax(axis=-1)
    x, y, z = point[..., 0], point[..., 1], point[..., 2]
    u = np.where(axis == 0, z, x)
    v = np.where(axis == 1, z, -y)
    return u, v


def _markings(street: Street, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Lane markings on the road: dashed centre line (3 m dash, 6 m gap, 0.15 m wide), solid edge lines."""
    centre = (np.abs(x) <= 0.075) & (np.mod(z, 9.0) < 3.0)
    edge = np.abs(np.abs(x) - (street.half_width - 0.2)) <= 0.075
    return centre | edge


def _windows(street: Street, obj: np.ndarray, u: np.ndarray, v: np.ndarray, top: np.ndarray) -> np.ndarray:
    """Window grid on building walls: floors of 3 m from the first floor up, windows 1.2 m wide and 1.5 m tall
    centred in bays of the building's bay width."""
    bay = street.bay[obj]
    fv = np.mod(v, 3.0)
    fu = np.mod(u, np.where(bay > 0, bay, 1.0))
    return (v >= 3.0) & (v <= top - 0.6) & (fv >= 0.8) & (fv <= 2.3) & (np.abs(fu - bay / 2) <= 0.6) & (bay > 0)


def _camera_arg(camera: Any) -> Any:
    """A Camera as is (a camera dict via ``camera_from_dict``), anything else as a pinhole K (3, 3) float64."""
    if isinstance(camera, Camera):
        return camera
    if isinstance(camera, Mapping):
        return camera_from_dict(camera)
    return np.asarray(camera, dtype=np.float64)


def _size_pose(camera: Any, size: Any, pose: CameraPose) -> tuple[tuple[int, int], CameraPose]:
    if isinstance(size, CameraPose):  # cast(street, camera, pose)
        size, pose = None, size
    if isinstance(camera, Camera):
        H, W = (int(v) for v in camera.image_size)
        if size is not None and (int(size[0]), int(size[1])) != (H, W):
            raise ValueError(f"image size {tuple(size)} differs from the camera's (H, W) = {(H, W)}")
        return (H, W), pose
    if size is None:
        raise ValueError("a pinhole K needs the image size (H, W); a patchwrap.cameras Camera carries its own")
    return (int(size[0]), int(size[1])), pose


#: Side (pixels) of the square tiles that cull primitives for a general camera.
_TILE = 16
#: Angular slack (radians) of the culling tests: far above the rounding of the angles, far below a pixel.
_SLACK = 1e-6
#: Rows per band of a general camera's cast and of shading: keeps every temporary small (a few MB).
_BAND = 128


class _Tiles:
    """The pixels of a general camera in square tiles, each bounded by a cone of directions (axis, half-angle)
    and by the range of each ray component: what culls a primitive without projecting it through the camera.

    Conservative: for every valid pixel ray r of a tile, angle(r, axis) <= half and lo <= r <= hi (exact over
    the tile's pixel centres: they are the only rays cast). Invalid pixels ride on the tile axis (their hits
    are dropped); tiles without a valid pixel are left out.
    """

    def __init__(self, dirs: np.ndarray, valid: np.ndarray, tile: Optional[int] = None) -> None:
        tile = _TILE if tile is None else int(tile)
        H, W = valid.shape
        self.shape, self.tile = (H, W), tile
        self.grid = (-(-H // tile), -(-W // tile))
        D = self.split(dirs, 0.0)
        V = self.split(valid, False)
        self.ids = np.nonzero(V.any(axis=1))[0]
        D, V = D[self.ids], V[self.ids]
        axis = (D * V[..., None]).sum(axis=1)
        norm = np.linalg.norm(axis, axis=-1)
        axis = axis / np.maximum(norm, _TINY)[:, None]
        np.copyto(D, axis[:, None, :], where=~V[..., None])
        self.dirs = D
        # arccos of the smallest cosine: off by < 1e-7 rad near 0 (rounding), which _SLACK covers
        half = np.arccos(np.clip(np.einsum("tpi,ti->tp", D, axis).min(axis=1), -1.0, 1.0))
        self.axis, self.half = axis, np.where(norm > 1e-6, half, math.pi)
        self.lo, self.hi = self.dirs.min(axis=1), self.dirs.max(axis=1)

    def split(self, image: np.ndarray, fill: Any) -> np.ndarray:
        """(H, W, ...) -> (tiles, tile * tile, ...) in row-major tile order, padded with ``fill``."""
        (H, W), (ny, nx), s = self.shape, self.grid, self.tile
        padded = np.full((ny * s, nx * s, *image.shape[2:]), fill, dtype=image.dtype)
        padded[:H, :W] = image
        return padded.reshape(ny, s, nx, s, *image.shape[2:]).swapaxes(1, 2).reshape(ny * nx, s * s, *image.shape[2:])

    def merge(self, tiles: np.ndarray, fill: Any) -> np.ndarray:
        """The inverse of ``split`` for the kept tiles: (kept tiles, tile * tile, ...) -> (H, W, ...)."""
        (H, W), (ny, nx), s = self.shape, self.grid, self.tile
        tail = tiles.shape[2:]
        full = np.full((ny * nx, s * s, *tail), fill, dtype=tiles.dtype)
        full[self.ids] = tiles
        return full.reshape(ny, nx, s, s, *tail).swapaxes(1, 2).reshape(ny * s, nx * s, *tail)[:H, :W]

    def select(self, bound: _Bound) -> np.ndarray:
        """Indices (into the kept tiles) of the tiles whose rays can hit the box of ``bound`` (``_bound``)."""
        ok = np.ones(len(self.ids), dtype=bool)
        for a, sign in bound.sides:
            ok &= self.hi[:, a] > 0.0 if sign > 0 else self.lo[:, a] < 0.0
        if bound.axis is not None:
            ok &= np.arccos(np.clip(self.axis @ bound.axis, -1.0, 1.0)) <= self.half + bound.half + _SLACK
        return np.nonzero(ok)[0]


@dataclass(frozen=True)
class _Bound:
    """What culls a world box [lo, hi] seen from C (``_bound``): ``sides`` (axis, sign) that every ray reaching it
    must have (sign of that ray component), and a cone (``axis``, ``half``) holding it, or axis None."""

    sides: tuple[tuple[int, int], ...]
    axis: Optional[np.ndarray]
    half: float


def _bound(lo: np.ndarray, hi: np.ndarray, C: np.ndarray) -> _Bound:
    """Two conservative tests for the rays from C that can hit the box [lo, hi]: a box entirely on one side of C
    along an axis needs rays with that component's sign; a box whose corners lie within a cone of half-angle
    under 90 degrees about the direction of its centre lies within that cone (a convex set), so a tile of rays
    can only hit it if the angle between the axes is at most the sum of the half-angles. A box containing C,
    or too close to bound, has no cone."""
    sides = tuple((a, 1 if lo[a] > C[a] else -1) for a in range(3) if lo[a] > C[a] or hi[a] < C[a])
    centre = 0.5 * (lo + hi) - C
    length = float(np.linalg.norm(centre))
    if length > 0.0:
        axis = centre / length
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]) - C
        half = float(np.arctan2(np.linalg.norm(np.cross(corners, axis), axis=-1), corners @ axis).max())
        if half < 0.5 * math.pi - 1e-3:
            return _Bound(sides, axis, half)
    return _Bound(sides, None, math.pi)


#: Unit rays and valid pixels of the cameras cast through recently (unprojecting a distorted camera's every pixel
#: is an iterative solve: once per camera, not once per frame).
_RAY_CACHE: weakref.WeakKeyDictionary[Camera, tuple[np.ndarray, np.ndarray]] = weakref.WeakKeyDictionary()


def _camera_rays(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(unit rays (H, W, 3) float64, valid (H, W) bool) of a camera's pixel centres, read-only and cached per
    camera object: ``Camera.pixel_rays`` in float64 (its valid is ``valid_mask()``), invalid rays set to +z."""
    cached = _RAY_CACHE.get(camera)
    if cached is None:
        rays, ok = camera.pixel_rays(dtype=torch.float64)
        valid = ok.detach().cpu().numpy().astype(bool)
        rays = np.where(valid[..., None], rays.detach().cpu().numpy().astype(np.float64), np.array([0.0, 0.0, 1.0]))
        rays.setflags(write=False)
        valid.setflags(write=False)
        cached = _RAY_CACHE[camera] = (rays, valid)
    return cached


def _view(camera: Any, size: tuple[int, int], pose: CameraPose) -> dict[str, Any]:
    """World rays of every pixel: ``dirs`` (H, W, 3), ``valid`` (H, W), ``K`` (pinhole: rays R K^-1 p, culled by
    ``_screen_box``) or None (general camera: unit rays R r, culled by ``_Tiles``), ``ray_z`` (H, W) the camera-frame
    z of the unit ray (None for a pinhole), ``R``, ``C``."""
    R = camera_rotation(pose)
    C = np.array([pose.x, -pose.height, pose.z])
    if not isinstance(camera, Camera):
        return {"dirs": _rays(camera, size, R), "valid": np.ones(size, dtype=bool), "K": camera, "ray_z": None,
                "R": R, "C": C}
    if camera.is_pinhole:
        K = np.asarray(camera.pinhole_K(), dtype=np.float64)
        valid = np.asarray(camera.valid_mask(), dtype=bool)
        return {"dirs": _rays(K, size, R), "valid": valid, "K": K, "ray_z": None, "R": R, "C": C}
    rays, valid = _camera_rays(camera)
    return {"dirs": rays @ R.T, "valid": valid.copy(), "K": None, "ray_z": rays[..., 2], "R": R, "C": C}


def cast(street: Street, camera: Any, size: Any = None, pose: CameraPose = CameraPose()) -> dict[str, np.ndarray]:
    """The nearest hit of every pixel's ray, through a pinhole K (3, 3) of image size ``size`` = (H, W) or through
    a ``patchwrap.cameras`` Camera (its own size; ``size``, when given, must equal it; ``cast(street, camera,
    pose)`` is accepted too).

    Returns ``"t"`` (H, W) float64 hit parameter along ``"dirs"`` (inf where nothing is hit): the z-depth for a
    pinhole, the distance for a general camera; ``"z"`` (H, W) camera z-depth (inf where nothing is hit, 0 where
    the hit is at or beyond 90 degrees off axis: undefined); ``"distance"`` (H, W) distance ||X|| from the camera
    centre (inf where nothing is hit); ``"valid"`` (H, W) bool, the pixels the camera sees (all for a K; a
    camera's ``valid_mask()``: invalid pixels hit nothing); ``"normal"`` (H, W, 3) world normals facing the camera
    (0 for sky); ``"material"`` (H, W) int16 ids of ``MATERIALS`` (markings and windows resolved; sky for invalid
    pixels too); ``"object"`` (H, W) int32 primitive index (-1 for sky and invalid pixels); ``"point"`` (H, W, 3)
    world hit points (0 for sky) and ``"dirs"`` (H, W, 3) world ray directions (pinhole: z component 1 in the
    camera frame; general camera: unit rays).

    Convention: module docstring. A camera whose ``is_pinhole`` holds is cast as its K (exact z-depth).
    """
    camera = _camera_arg(camera)
    (H, W), pose = _size_pose(camera, size, pose)
    view = _view(camera, (H, W), pose)
    C, dirs, valid, K = view["C"], view["dirs"], view["valid"], view["K"]
    if K is not None:
        R, index = view["R"], 0
        best = np.full((H, W), np.inf)
        normal = np.zeros((H, W, 3))
        obj = np.full((H, W), -1, dtype=np.int32)
        for kind in ("rects", "boxes", "cylinders", "spheres"):
            for g in getattr(street, kind):
                window = _screen_box(*_bounds(kind, g), K, R, C, (H, W))
                if window is not None:
                    t, n = _HIT[kind](C, dirs[window], g)
                    bv, nv, ov = best[window], normal[window], obj[window]
                    m = t < bv
                    bv[m] = t[m]
                    nv[m] = n[m]
                    ov[m] = index
                index += 1
    else:
        prims = [(kind, g, _bound(*_bounds(kind, g), C)) for kind in ("rects", "boxes", "cylinders", "spheres")
                 for g in getattr(street, kind)]
        best = np.full((H, W), np.inf)
        normal = np.zeros((H, W, 3))
        obj = np.full((H, W), -1, dtype=np.int32)
        for y0 in range(0, H, _BAND):  # bands of rows: bounded temporaries, whatever the image size
            band = slice(y0, min(H, y0 + _BAND))
            tiles = _Tiles(dirs[band], valid[band])
            tbest = np.full(tiles.dirs.shape[:2], np.inf)
            tnormal = np.zeros(tiles.dirs.shape)
            tobj = np.full(tiles.dirs.shape[:2], -1, dtype=np.int32)
            for index, (kind, g, bound) in enumerate(prims):
                sel = tiles.select(bound)
                if len(sel):
                    t, n = _HIT[kind](C, tiles.dirs[sel], g)
                    rows, cols = np.nonzero(t < tbest[sel])
                    if len(rows):
                        at = sel[rows], cols
                        tbest[at] = t[rows, cols]
                        tnormal[at] = n[rows, cols]
                        tobj[at] = index
            best[band], normal[band], obj[band] = tiles.merge(tbest, np.inf), tiles.merge(tnormal, 0.0), tiles.merge(tobj, -1)
    if not valid.all():
        obj[~valid] = -1
        normal[~valid] = 0.0
    hit = obj >= 0
    t = np.where(hit, best, np.inf)
    found = np.where(hit, best, 0.0)
    point = dirs * found[..., None]  # in place from here: C + t d, 0 for sky (few full-size temporaries)
    point += C
    point[~hit] = 0.0
    if K is not None:
        distance = np.where(hit, found * np.linalg.norm(dirs, axis=-1), np.inf)
        z = t
    else:
        distance = t
        z = np.where(hit, np.where(view["ray_z"] > 0.0, found * view["ray_z"], 0.0), np.inf)
    material = np.where(hit, street.material[np.maximum(obj, 0)], _M["sky"]).astype(np.int16)
    rows, cols = np.nonzero(material == _M["road"])
    paint = _markings(street, point[rows, cols, 0], point[rows, cols, 2])
    material[rows[paint], cols[paint]] = _M["marking"]
    wall = (material == _M["building"]) & (np.abs(normal[..., 1]) < 0.5)
    if wall.any():
        u, v = _face_coords(point[wall], normal[wall])
        o = obj[wall]
        top = -np.asarray(street.boxes[o - len(street.rects), 1])
        rows, cols = np.nonzero(wall)
        glass = _windows(street, o, u, v, top)
        material[rows[glass], cols[glass]] = _M["window"]
    return {"t": t, "z": z, "distance": distance, "valid": valid, "normal": normal, "material": material,
            "object": obj, "point": point, "dirs": dirs}


def _texture(street: Street, hit: dict[str, np.ndarray]) -> np.ndarray:
    """Albedo (..., 3) of hit pixels (maps of any one shape, e.g. the hit pixels only): per-object colour times
    metric textures (noise on 5 cm cells)."""
    obj, material, point, normal = hit["object"], hit["material"], hit["point"], hit["normal"]
    albedo = street.albedo[np.maximum(obj, 0)].copy()
    u, v = _face_coords(point, normal)
    seed = street.seed
    fine = _cell_hash(seed, np.floor(u / 0.05), np.floor(v / 0.05), obj)
    coarse = _cell_hash(seed + 1, np.floor(u / 0.7), np.floor(v / 0.7), obj)
    factor = 0.94 + 0.12 * fine
    is_ = {name: material == mid for name, mid in _M.items()}
    factor = np.where(is_["road"], 0.78 + 0.3 * fine + 0.12 * coarse, factor)
    factor = np.where(is_["ground"], 0.7 + 0.35 * fine + 0.3 * coarse, factor)
    slab_u, slab_v = np.mod(u, 0.6), np.mod(v, 0.6)
    joint = (slab_u < 0.025) | (slab_v < 0.025)
    slab = _cell_hash(seed + 2, np.floor(u / 0.6), np.floor(v / 0.6), obj)
    factor = np.where(is_["sidewalk"], np.where(joint, 0.7, 0.9 + 0.1 * slab + 0.08 * fine), factor)
    albedo *= factor[..., None]
    albedo[is_["marking"]] = (0.86 + 0.08 * fine[is_["marking"], None]) * np.array([1.0, 1.0, 0.97])
    win = is_["window"]
    if win.any():
        bay = np.where(street.bay[obj[win]] > 0, street.bay[obj[win]], 1.0)
        pane = _cell_hash(seed + 3, np.floor(u[win] / bay), np.floor(v[win] / 3.0), obj[win])
        albedo[win] = np.array([0.10, 0.13, 0.18]) + pane[:, None] * np.array([0.16, 0.16, 0.14])
    return albedo


def _sky(dirs: np.ndarray) -> np.ndarray:
    up = np.clip(-dirs[..., 1] / np.linalg.norm(dirs, axis=-1) * 2.5, 0.0, 1.0)[..., None]
    return _SKY_HORIZON * (1.0 - up) + _SKY_ZENITH * up


def _shade(street: Street, hit: dict[str, np.ndarray]) -> np.ndarray:
    """RGB (H, W, 3) uint8 of a cast: shaded texture with haze, sky gradient where nothing is hit, black outside
    the camera's valid pixels."""
    image = np.empty((*hit["object"].shape, 3), dtype=np.uint8)
    for y0 in range(0, image.shape[0], _BAND):  # per pixel: bands of rows and hit pixels only give the same values
        band = {key: hit[key][y0:y0 + _BAND] for key in ("object", "material", "point", "normal", "dirs", "distance",
                                                          "valid")}
        found = band["object"] >= 0
        rgb = _sky(band["dirs"])
        seen = {key: band[key][found] for key in ("object", "material", "point", "normal")}
        shade = 0.5 + 0.62 * np.maximum(seen["normal"] @ _SUN, 0.0)
        colour = _texture(street, seen) * shade[..., None]
        haze = (1.0 - np.exp(-band["distance"][found] / 900.0))[..., None]
        rgb[found] = colour * (1.0 - haze) + _SKY_HORIZON * haze
        rgb[~band["valid"]] = 0.0
        image[y0:y0 + _BAND] = np.clip(rgb * 255.0 + 0.5, 0.0, 255.0).astype(np.uint8)
    return image


def _depth(hit: dict[str, np.ndarray], kind: str) -> np.ndarray:
    if kind not in DEPTH_KINDS:
        raise ValueError(f"unknown depth kind {kind!r}; kinds: {', '.join(DEPTH_KINDS)}")
    return np.where(hit["object"] < 0, 0.0, hit[kind]).astype(np.float32)


def render(street: Street, camera: Any, size: Any = None, pose: CameraPose = CameraPose(), *,
           depth_kind: Optional[str] = None) -> tuple[np.ndarray, np.ndarray]:
    """RGB (H, W, 3) uint8 and depth (H, W) float32 metres (0 where the ray hits nothing: sky, where the camera
    sees nothing, and for "z" at or beyond 90 degrees off axis) of the street seen at ``pose`` by a pinhole
    camera K of image size (H, W) or by a ``patchwrap.cameras`` Camera (``cast``'s arguments).

    ``depth_kind``: "z" (camera z-depth) or "distance" (||X||); by default "z" for a K, else the camera's
    ``default_depth_kind`` (z for pinhole and OpenCV, distance for fisheye, MEI and panoramas). Pixels outside
    the camera's valid pixels are black.

    Convention: pixel centres at integer coordinates (module docstring).
    """
    camera = _camera_arg(camera)
    kind = depth_kind if depth_kind is not None else (camera.default_depth_kind if isinstance(camera, Camera) else "z")
    if kind not in DEPTH_KINDS:
        raise ValueError(f"unknown depth kind {kind!r}; kinds: {', '.join(DEPTH_KINDS)}")
    hit = cast(street, camera, size, pose)
    return _shade(street, hit), _depth(hit, kind)


def _is_pinhole_preset(preset: str) -> bool:
    return not isinstance(_preset(preset), Camera)


def render_frame(seed: int, preset: str = "kitti") -> dict[str, Any]:
    """One evaluation item: street ``make_street(seed)`` seen by the preset camera at ``preset_pose(preset, seed)``:
    ``{"image": (H, W, 3) uint8, "depth": (H, W) float32 (0 = sky / no depth) of kind "depth_kind", "K": (3, 3)
    float64 (pinhole presets only), "name", "camera": the patchwrap.cameras Camera (``preset_source_camera``),
    "depth_kind": the camera's default_depth_kind ("z" for pinhole presets, "distance" for the others), "z" and
    "distance": (H, W) float32 both depth kinds ("depth" is one of them; z is 0 at or beyond 90 degrees off
    axis), "valid_mask": (H, W) bool the pixels the camera sees}``."""
    pinhole = _is_pinhole_preset(preset)
    camera = preset_source_camera(preset)
    street = make_street(seed)
    pose = _preset_pose(preset, seed, street)
    if pinhole:
        size, K = preset_camera(preset)
        hit = cast(street, K, size, pose)
    else:
        hit = cast(street, camera, pose=pose)
    kind = camera.default_depth_kind
    maps = {k: _depth(hit, k) for k in DEPTH_KINDS}
    item: dict[str, Any] = {"image": _shade(street, hit), "depth": maps[kind]}
    if pinhole:
        item["K"] = K
    item.update({"name": f"{preset}_{int(seed):06d}", "camera": camera, "depth_kind": kind, **maps,
                 "valid_mask": hit["valid"]})
    return item


def _camera_json(camera: Camera) -> str:
    return json.dumps(camera.to_dict(), sort_keys=True)


class StreetWorld:
    """Street-world frames as an evaluation data set (the item format of ``patchwrap.evals.datasets``, plus the
    camera keys of ``render_frame``).

    Item i is ``render_frame(seeds[i], preset)``. With ``cache_dir``, each frame is cached as
    ``cache_dir/{name}.npz`` (written atomically) and read back from there on later calls; a cache file of
    another camera or of an older format (without the camera keys) is rendered again and replaced.
    """

    def __init__(self, preset: str = "kitti", seeds: Iterable[int] = range(0, 100),
                 cache_dir: Optional[PathLike] = None) -> None:
        _preset(preset)
        self.preset = preset
        self.seeds = seeds if isinstance(seeds, range) else [int(s) for s in seeds]
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.skipped: list[str] = []

    def __len__(self) -> int:
        return len(self.seeds)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for i in range(len(self)):
            yield self[i]

    def name(self, i: int) -> str:
        """Name of item i."""
        return f"{self.preset}_{int(self.seeds[i]):06d}"

    def _read(self, path: Path) -> Optional[dict[str, Any]]:
        camera = preset_source_camera(self.preset)
        with np.load(path) as z:
            if "camera" not in z.files or str(z["camera"]) != _camera_json(camera):
                return None
            kind = str(z["depth_kind"])
            other = "distance" if kind == "z" else "z"
            item: dict[str, Any] = {"image": z["image"], "depth": z["depth"]}
            if "K" in z.files:
                item["K"] = z["K"]
            item.update({"name": str(z["name"]), "camera": camera, "depth_kind": kind, kind: item["depth"],
                         other: z[other], "valid_mask": z["valid_mask"]})
        return item

    def __getitem__(self, i: int) -> dict[str, Any]:
        seed = int(self.seeds[i])
        if self.cache_dir is None:
            return render_frame(seed, self.preset)
        path = self.cache_dir / f"{self.name(i)}.npz"
        if path.is_file():
            item = self._read(path)
            if item is not None:
                return item
        item = render_frame(seed, self.preset)
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        kind = item["depth_kind"]
        other = "distance" if kind == "z" else "z"
        arrays = {"image": item["image"], "depth": item["depth"], "name": np.array(item["name"]),
                  "camera": np.array(_camera_json(item["camera"])), "depth_kind": np.array(kind),
                  other: item[other], "valid_mask": item["valid_mask"]}
        if "K" in item:
            arrays["K"] = item["K"]
        atomic_write(path, lambda tmp: np.savez(tmp, **arrays))
        return item


def _write_mask(path: Path, mask: np.ndarray) -> Path:
    def write(tmp: str) -> None:
        if not cv2.imwrite(tmp, np.where(mask, 255, 0).astype(np.uint8)):
            raise OSError(f"OpenCV could not write {tmp}")

    return atomic_write(path, write)


def write_manifest(out_dir: PathLike, preset: str, seeds: Iterable[int]) -> Path:
    """Write frames as ``{name}.png`` (RGB), ``{name}_depth.png`` (uint16, metres x 256, 0 = invalid, clipped at
    255.99 m) and ``manifest.json`` (the format of ``patchwrap.evals.datasets.ManifestDataset``); returns the
    manifest. Pinhole presets: entries ``{"image", "depth", "depth_scale", "K", "source"}``. Other presets: the
    depth is the camera's default kind and entries are ``{"image", "depth", "depth_scale", "depth_kind", "camera":
    Camera.to_dict(), "valid_mask": "{name}_valid.png" (uint8, 255 = the camera sees the pixel), "source"}``, the
    form of ``/work/shared/data/kitti360_fisheye/manifest.json``."""
    _preset(preset)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    entries = []
    for seed in seeds:
        frame = render_frame(int(seed), preset)
        name = frame["name"]
        write_image(out / f"{name}.png", frame["image"])
        write_depth_png(out / f"{name}_depth.png", frame["depth"], scale=256.0)
        source = f"patchwrap street world, seed {int(seed)}"
        if "K" in frame:
            entries.append({"image": f"{name}.png", "depth": f"{name}_depth.png", "depth_scale": 256.0,
                            "K": frame["K"].tolist(), "source": source})
        else:
            _write_mask(out / f"{name}_valid.png", frame["valid_mask"])
            entries.append({"image": f"{name}.png", "depth": f"{name}_depth.png", "depth_scale": 256.0,
                            "depth_kind": frame["depth_kind"], "camera": frame["camera"].to_dict(),
                            "valid_mask": f"{name}_valid.png", "source": f"{source}, {preset} camera"})
    return write_json(out / "manifest.json", entries)
