"""The procedural street world: exact z-depth against an independent per-ray tracer, the ground-plane formula,
determinism, camera presets, the cached data set and the manifest round trip."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from patchwrap.evals import world
from patchwrap.evals.datasets import ManifestDataset

SEED = 12


@pytest.fixture(scope="module")
def kitti_scene():
    size, K = world.preset_camera("kitti")
    street, pose = world.make_street(SEED), world.random_pose(SEED)
    return street, K, size, pose, world.cast(street, K, size, pose), world.render(street, K, size, pose)


def _rotation(pitch: float, roll: float) -> list[list[float]]:
    cp, sp, cr, sr = math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    return [[cr, -sr, 0.0], [cp * sr, cp * cr, -sp], [sp * sr, sp * cr, cp]]


def _ray(K: np.ndarray, pose: world.CameraPose, i: int, j: int) -> tuple[list[float], list[float]]:
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    d_cam = [(i - cx) / fx, (j - cy) / fy, 1.0]
    R = _rotation(pose.pitch, pose.roll)
    d = [sum(R[r][c] * d_cam[c] for c in range(3)) for r in range(3)]
    return [pose.x, -pose.height, 0.0], d


def _slab(o, d, lo, hi) -> float:
    near, far = -math.inf, math.inf
    for a in range(3):
        if d[a] == 0.0:
            if not lo[a] <= o[a] <= hi[a]:
                return math.inf
            continue
        t1, t2 = (lo[a] - o[a]) / d[a], (hi[a] - o[a]) / d[a]
        near, far = max(near, min(t1, t2)), min(far, max(t1, t2))
    return near if near <= far and near > 0.0 else math.inf


def _rect(o, d, g) -> float:
    k = [a for a in range(3) if g[a] == g[a + 3]][0]
    if d[k] == 0.0:
        return math.inf
    t = (g[k] - o[k]) / d[k]
    if t <= 0.0:
        return math.inf
    for a in range(3):
        if a != k and not g[a] <= o[a] + t * d[a] <= g[a + 3]:
            return math.inf
    return t


def _cylinder(o, d, g) -> float:
    cx, cz, r, y_top, y_bot = g
    fx, fz = o[0] - cx, o[2] - cz
    a = d[0] ** 2 + d[2] ** 2
    b = 2.0 * (d[0] * fx + d[2] * fz)
    c = fx * fx + fz * fz - r * r
    best = math.inf
    if a > 0.0 and b * b - 4.0 * a * c >= 0.0:
        t = (-b - math.sqrt(b * b - 4.0 * a * c)) / (2.0 * a)
        if t > 0.0 and y_top <= o[1] + t * d[1] <= y_bot:
            best = t
    if d[1] != 0.0:
        t = (y_top - o[1]) / d[1]
        if t > 0.0 and (fx + t * d[0]) ** 2 + (fz + t * d[2]) ** 2 <= r * r:
            best = min(best, t)
    return best


def _sphere(o, d, g) -> float:
    f = [o[a] - g[a] for a in range(3)]
    a = sum(x * x for x in d)
    b = 2.0 * sum(d[k] * f[k] for k in range(3))
    c = sum(x * x for x in f) - g[3] ** 2
    disc = b * b - 4.0 * a * c
    if disc < 0.0:
        return math.inf
    t = (-b - math.sqrt(disc)) / (2.0 * a)
    return t if t > 0.0 else math.inf


def _trace(street: world.Street, o, d) -> float:
    """Nearest hit parameter over every primitive of the street, one at a time in plain float math."""
    hits = [_rect(o, d, [float(v) for v in g]) for g in street.rects]
    hits += [_slab(o, d, [float(v) for v in g[:3]], [float(v) for v in g[3:]]) for g in street.boxes]
    hits += [_cylinder(o, d, [float(v) for v in g]) for g in street.cylinders]
    hits += [_sphere(o, d, [float(v) for v in g]) for g in street.spheres]
    return min(hits)


def _interior(labels: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Pixels of ``mask`` whose 3x3 neighbourhood shares their label (away from silhouettes)."""
    same = mask.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= np.roll(labels, (dy, dx), axis=(0, 1)) == labels
    same[[0, -1], :] = same[:, [0, -1]] = False
    return same


@pytest.mark.parametrize("group", [("road", "marking"), ("building", "window"), ("car", "car_glass"),
                                   ("pole", "trunk", "crown", "pedestrian"), ("sky",)])
def test_depth_matches_independent_tracer(kitti_scene, group):
    street, K, size, pose, hit, (_, depth) = kitti_scene
    ids = [world.MATERIALS[name] for name in group]
    candidates = np.argwhere(_interior(hit["object"], np.isin(hit["material"], ids)))
    assert len(candidates) > 0, f"no {group} pixels in the frame"
    rng = np.random.default_rng(0)
    for j, i in candidates[rng.choice(len(candidates), size=min(6, len(candidates)), replace=False)]:
        o, d = _ray(K, pose, int(i), int(j))
        expected = _trace(street, o, d)
        if group == ("sky",):
            assert expected == math.inf and depth[j, i] == 0.0
        else:
            assert math.isfinite(expected)
            assert depth[j, i] == pytest.approx(expected, rel=1e-4), (group, i, j)
            assert hit["t"][j, i] == pytest.approx(expected, rel=1e-9)


def test_road_depth_is_the_ground_plane_formula_for_a_level_camera():
    size, K = world.preset_camera("kitti")
    pose = world.CameraPose(height=1.7, pitch=0.0, roll=0.0, x=0.4)
    hit = world.cast(world.make_street(3), K, size, pose)
    road = np.isin(hit["material"], [world.MATERIALS["road"], world.MATERIALS["marking"]])
    rows = np.nonzero(road)[0]
    assert road.sum() > 20_000 and rows.min() > K[1, 2]
    expected = pose.height * K[1, 1] / (rows - K[1, 2])
    np.testing.assert_allclose(hit["t"][road], expected, rtol=1e-9)
    _, depth = world.render(world.make_street(3), K, size, pose)
    np.testing.assert_allclose(depth[road], expected, rtol=1e-6)


def test_pose_moves_the_camera():
    size, K = world.preset_camera("wide")
    street = world.make_street(4)
    _, level = world.render(street, K, size, world.CameraPose())
    _, up = world.render(street, K, size, world.CameraPose(pitch=math.radians(2.0)))
    assert (level > 0).sum() > (up > 0).sum()


def test_deterministic_by_seed():
    a, b, c = world.render_frame(5, "wide"), world.render_frame(5, "wide"), world.render_frame(6, "wide")
    assert a["name"] == "wide_000005"
    assert np.array_equal(a["image"], b["image"]) and np.array_equal(a["depth"], b["depth"])
    assert not np.array_equal(a["depth"], c["depth"]) and not np.array_equal(a["image"], c["image"])
    assert world.random_pose(5) == world.random_pose(5) != world.random_pose(6)
    for pose in (world.random_pose(s) for s in range(50)):
        assert 1.5 <= pose.height <= 1.8 and abs(pose.x) <= 1.0
        assert abs(pose.pitch) <= math.radians(2.0) and abs(pose.roll) <= math.radians(1.5)


def test_presets():
    (H, W), K = world.preset_camera("kitti")
    assert (H, W) == (375, 1242)
    np.testing.assert_array_equal(K, [[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
    (H, W), K = world.preset_camera("wide")
    assert (H, W) == (375, 1242) and K[0, 0] == K[1, 1] and (K[0, 2], K[1, 2]) == (620.5, 187.0)
    hfov = math.atan((K[0, 2] + 0.5) / K[0, 0]) + math.atan((W - 0.5 - K[0, 2]) / K[0, 0])
    assert math.degrees(hfov) == pytest.approx(120.0, abs=1e-6)
    K[0, 0] = 1.0
    assert world.preset_camera("wide")[1][0, 0] != 1.0
    with pytest.raises(ValueError, match="kitti.*wide"):
        world.preset_camera("fisheye")


def test_depth_coverage(kitti_scene):
    street, K, size, pose, _, (image, depth) = kitti_scene
    assert image.shape == (*size, 3) and image.dtype == np.uint8 and depth.dtype == np.float32
    below = depth[int(K[1, 2]) + 20:]
    assert (below > 0).mean() > 0.55
    assert (depth[:20] == 0).mean() > 0.05
    valid = depth[depth > 0]
    assert valid.min() < 8.0 and valid.max() > 100.0 and np.percentile(valid, 95) - np.percentile(valid, 5) > 30.0
    assert valid.max() < street.length + 25.0


def test_street_layout():
    for seed in range(20):
        s = world.make_street(seed)
        assert 3.5 <= s.half_width <= 5.0 and 2.0 <= s.sidewalk_width <= 4.0 and 0.10 <= s.kerb_height <= 0.18
        assert 150.0 <= s.length <= 250.0
        assert len(s.material) == len(s.rects) + len(s.boxes) + len(s.cylinders) + len(s.spheres) == len(s.albedo)
        cars = s.boxes[s.material[len(s.rects):len(s.rects) + len(s.boxes)] == world.MATERIALS["car"]]
        assert len(cars) >= 4
        lengths, widths = cars[:, 5] - cars[:, 2], cars[:, 3] - cars[:, 0]
        assert np.all((lengths >= 4.2) & (lengths <= 4.8) & (widths >= 1.7) & (widths <= 1.9))
        pose = world.random_pose(seed)
        C = np.array([pose.x, -pose.height, 0.0])
        assert not np.any(np.all((s.boxes[:, :3] < C) & (C < s.boxes[:, 3:]), axis=1))


def test_street_world_cache(tmp_path, monkeypatch):
    data = world.StreetWorld("wide", seeds=[21], cache_dir=tmp_path / "cache")
    assert len(data) == 1
    first = data[0]
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == ["wide_000021.npz"]

    def no_render(*args, **kwargs):
        raise AssertionError("rendered again instead of reading the cache")

    monkeypatch.setattr(world, "render_frame", no_render)
    (second,) = list(data)
    assert set(second) == {"image", "depth", "K", "name"} and second["name"] == "wide_000021"
    assert second["image"].dtype == np.uint8 and second["image"].shape == (375, 1242, 3)
    assert second["depth"].dtype == np.float32 and second["depth"].shape == (375, 1242)
    assert second["K"].dtype == np.float64 and second["K"].shape == (3, 3)
    for key in ("image", "depth", "K"):
        assert np.array_equal(first[key], second[key])
    with pytest.raises(AssertionError, match="rendered again"):
        world.StreetWorld("wide", seeds=[22], cache_dir=tmp_path / "cache")[0]


def test_splits_are_disjoint():
    assert set(world.TRAIN_SEEDS).isdisjoint(world.TEST_SEEDS)
    assert len(world.StreetWorld("kitti", world.TEST_SEEDS)) == 10_000


def test_write_manifest_round_trip(tmp_path):
    manifest = world.write_manifest(tmp_path / "out", "kitti", [31])
    assert manifest == tmp_path / "out" / "manifest.json"
    entries = json.loads(manifest.read_text())
    assert entries[0]["source"] == "patchwrap street world, seed 31" and entries[0]["depth_scale"] == 256.0
    (item,) = list(ManifestDataset(tmp_path / "out"))
    frame = world.render_frame(31, "kitti")
    assert item["name"] == frame["name"] == "kitti_000031"
    assert np.array_equal(item["image"], frame["image"])
    np.testing.assert_allclose(item["K"], frame["K"])
    assert np.array_equal(item["depth"] > 0, frame["depth"] > 0)
    assert np.abs(item["depth"] - np.minimum(frame["depth"], 255.99)).max() <= 1.0 / 256.0
