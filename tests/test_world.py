"""The procedural street world: exact z-depth against an independent per-ray tracer, the ground-plane formula,
determinism, camera presets, the cached data set and the manifest round trip; through any camera of
``patchwrap.cameras`` (fisheye, MEI, panorama): exact distance (re-projection of the hit points, the ground
plane, the independent tracer), z-depth from it, invalid pixels, orientation, and the pinhole frames unchanged."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from patchwrap.cameras import Camera, Equirectangular, Fisheye, Mei, Pinhole, camera_from_dict
from patchwrap.evals import world
from patchwrap.evals.datasets import ManifestDataset, read_depth_png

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
    names = ["fisheye190", "kitti", "kitti360", "panorama", "wide"]
    assert sorted(world.PRESETS) == names
    for call in (world.preset_camera, world.preset_source_camera, world.StreetWorld, lambda n: world.render_frame(0, n),
                 lambda n: world.preset_pose(n, 0), lambda n: world.write_manifest("/nonexistent", n, [0])):
        with pytest.raises(ValueError, match="presets: " + ", ".join(names) + "$"):
            call("fisheye")
    with pytest.raises(ValueError, match="preset_source_camera"):
        world.preset_camera("fisheye190")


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
    assert set(second) == {"image", "depth", "K", "name", "camera", "depth_kind", "z", "distance", "valid_mask"}
    assert second["name"] == "wide_000021" and second["depth_kind"] == "z" and second["z"] is second["depth"]
    assert isinstance(second["camera"], Pinhole) and np.array_equal(second["camera"].numpy(), second["K"])
    for key in ("distance", "valid_mask"):
        assert np.array_equal(first[key], second[key]) and first[key].dtype == second[key].dtype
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


# ------------------------------------------------------------------------------------------------ any camera

#: The non-pinhole presets at small sizes (exact scalings of the presets), with poses that pitch and roll.
SMALL = {"fisheye190": 0.25, "kitti360": 0.1, "panorama": 0.25}
TILTED = world.CameraPose(height=1.62, pitch=math.radians(4.0), roll=math.radians(-3.0), x=0.6, z=7.5)


@pytest.fixture(scope="module")
def small_cameras():
    return {name: world.preset_source_camera(name).scaled(s) for name, s in SMALL.items()}


@pytest.fixture(scope="module")
def camera_casts(small_cameras):
    """(camera, street, pose, cast, independent world unit rays (H, W, 3), camera unit rays, camera valid)."""
    out = {}
    for name, camera in small_cameras.items():
        for pose_name, pose in (("preset", world.preset_pose(name, SEED)), ("tilted", TILTED)):
            street = world.make_street(SEED)
            rays, valid = camera.pixel_rays()
            rays, valid = rays.numpy(), valid.numpy()
            R = np.array(_rotation(pose.pitch, pose.roll))
            out[name, pose_name] = (camera, street, pose, world.cast(street, camera, pose=pose), rays @ R.T, rays, valid)
    return out


def test_pinhole_distance_is_z_times_the_ray_norm(kitti_scene):
    street, K, size, pose, hit, _ = kitti_scene
    H, W = size
    j, i = np.mgrid[0:H, 0:W].astype(np.float64)
    norm = np.sqrt(((i - K[0, 2]) / K[0, 0]) ** 2 + ((j - K[1, 2]) / K[1, 1]) ** 2 + 1.0)
    found = np.isfinite(hit["t"])
    assert 0.5 < found.mean() < 1.0 and hit["valid"].all()
    np.testing.assert_array_equal(hit["z"], hit["t"])
    np.testing.assert_allclose(hit["distance"][found], hit["t"][found] * norm[found], rtol=1e-12)
    assert np.all(np.isinf(hit["distance"][~found]))
    frame = world.render_frame(SEED, "kitti")
    assert frame["depth_kind"] == "z" and frame["depth"] is frame["z"]
    np.testing.assert_allclose(frame["distance"], frame["z"].astype(np.float64) * norm, rtol=1e-6)
    assert np.array_equal(frame["distance"] > 0, frame["z"] > 0) and frame["valid_mask"].all()
    _, distance = world.render(street, K, size, pose, depth_kind="distance")
    np.testing.assert_array_equal(distance, frame["distance"])
    with pytest.raises(ValueError, match="depth kind 'range'.*z, distance"):
        world.render(street, K, size, pose, depth_kind="range")


def test_pinhole_presets_unchanged_through_a_camera():
    """The pinhole presets keep their K, render the same through K and through ``Pinhole.from_matrix``, and their
    z-depth still matches the independent tracer (the module's rays R K^-1 p, no camera object)."""
    for name in ("kitti", "wide"):
        size, K = world.preset_camera(name)
        camera = world.preset_source_camera(name)
        assert isinstance(camera, Pinhole) and camera.image_size == size and np.array_equal(camera.numpy(), K)
        frame = world.render_frame(SEED, name)
        assert np.array_equal(frame["K"], K) and isinstance(frame["camera"], Pinhole)
        assert np.array_equal(frame["camera"].numpy(), K)
        street, pose = world.make_street(SEED), world.random_pose(SEED)
        assert world.preset_pose(name, SEED) == pose
        # through K and through the Pinhole camera alike (a top-left window of the image keeps it fast); a
        # pinhole camera is cast as its K: t is the exact z-depth, not distance x r_z
        window = (150, 400)
        small = Pinhole.from_matrix(K, image_size=window)
        image, depth = world.render(street, K, window, pose)
        assert np.array_equal(image, frame["image"][:150, :400]) and np.array_equal(depth, frame["depth"][:150, :400])
        image, depth = world.render(street, small, pose=pose)
        assert np.array_equal(image, frame["image"][:150, :400]) and np.array_equal(depth, frame["depth"][:150, :400])
        assert np.array_equal(world.cast(street, small, pose=pose)["t"], world.cast(street, K, window, pose)["t"])
        rng = np.random.default_rng(1)
        for j, i in zip(rng.integers(0, size[0], 25), rng.integers(0, size[1], 25)):
            expected = _trace(street, *_ray(K, pose, int(i), int(j)))
            assert frame["depth"][j, i] == (pytest.approx(expected, rel=1e-6) if math.isfinite(expected) else 0.0)


def test_camera_presets():
    fisheye, mei, erp = (world.preset_source_camera(n) for n in ("fisheye190", "kitti360", "panorama"))
    assert isinstance(fisheye, Fisheye) and fisheye.image_size == (1024, 1024)
    assert fisheye.max_angle == pytest.approx(math.radians(95.0), abs=1e-12)
    assert max(abs(k) for k in (fisheye.k1, fisheye.k2, fisheye.k3, fisheye.k4)) <= 0.05
    a = np.linspace(0.0, 2.0 * math.pi, 721)
    theta = fisheye.max_angle
    rim = np.stack([np.sin(theta) * np.cos(a), np.sin(theta) * np.sin(a), np.full_like(a, np.cos(theta))], -1)
    xy, ok = fisheye.project(rim)
    assert ok.all() and fisheye.in_image(xy).all()  # the whole 190-degree circle is in the image
    assert xy[:, 0].min() < 40 and xy[:, 0].max() > 1024 - 40  # ... and nearly fills it
    assert isinstance(mei, Mei) and mei.image_size == (1400, 1400) and mei.mask is None
    assert mei.max_angle == pytest.approx(math.radians(100.0), abs=1e-12) and mei.xi == pytest.approx(2.2134, abs=1e-4)
    manifest = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti360_fisheye" / "manifest.json"
    if manifest.is_file():
        block = json.loads(manifest.read_text())[0]["camera"]
        assert mei.to_dict() == block
    assert isinstance(erp, Equirectangular) and erp.image_size == (512, 1024) and erp.wraps
    for name in ("fisheye190", "kitti360", "panorama"):
        camera = world.preset_source_camera(name)
        assert camera.default_depth_kind == "distance" and camera is world.preset_source_camera(name)
        assert camera_from_dict(camera.to_dict()).to_dict() == camera.to_dict()


def test_camera_hit_points_reproject_to_their_pixels(camera_casts):
    """X = camera ray x distance is the hit point (world point C + distance R r, R from the test's own formula), and
    it projects through the camera to its own pixel; z = distance r_z, 0 from 90 degrees off axis on."""
    for (name, pose_name), (camera, _, pose, hit, dirs, rays, valid) in camera_casts.items():
        found = np.isfinite(hit["distance"])
        assert np.array_equal(hit["valid"], valid) and np.array_equal(valid, camera.valid_mask())
        assert not (found & ~valid).any() and found.sum() > 0.4 * valid.sum(), (name, pose_name)
        np.testing.assert_allclose(hit["dirs"][valid], dirs[valid], atol=1e-12)
        np.testing.assert_array_equal(hit["t"], hit["distance"])
        C = np.array([pose.x, -pose.height, pose.z])
        X = rays[found] * hit["distance"][found][:, None]
        R = np.array(_rotation(pose.pitch, pose.roll))
        np.testing.assert_allclose(hit["point"][found], C + X @ R.T, rtol=0, atol=1e-9)
        xy, ok = camera.project((hit["point"][found] - C) @ R)
        rows, cols = np.nonzero(found)
        assert ok.all()
        err = np.hypot(xy[:, 0] - cols, xy[:, 1] - rows)
        assert err.max() < 1e-6, (name, pose_name, err.max())
        rz = rays[..., 2]
        expected_z = np.where(rz > 0, hit["distance"] * rz, 0.0)
        np.testing.assert_allclose(hit["z"][found], expected_z[found], rtol=1e-12, atol=0)


def test_camera_road_distance_is_the_ground_plane_formula(camera_casts):
    """A ray hitting the road from height h has distance h / d_y (d the world unit ray)."""
    for (name, pose_name), (_, _, pose, hit, dirs, _, _) in camera_casts.items():
        road = np.isin(hit["material"], [world.MATERIALS["road"], world.MATERIALS["marking"]])
        assert road.sum() > 300, (name, pose_name)
        np.testing.assert_allclose(hit["distance"][road], pose.height / dirs[road][:, 1], rtol=1e-9)


def test_camera_depth_matches_independent_tracer(camera_casts):
    """Random valid pixels (edges included) against the one-primitive-at-a-time tracer: what culling must keep."""
    rng = np.random.default_rng(2)
    for (name, pose_name), (_, street, pose, hit, dirs, _, valid) in camera_casts.items():
        o = [pose.x, -pose.height, pose.z]
        candidates = np.argwhere(valid)
        edges = np.argwhere(valid & (_interior(hit["object"], valid) == 0))
        picks = np.concatenate([candidates[rng.choice(len(candidates), 40, replace=False)],
                                edges[rng.choice(len(edges), 40, replace=False)]])
        for j, i in picks:
            expected = _trace(street, o, [float(v) for v in dirs[j, i]])
            got = hit["distance"][j, i]
            assert got == pytest.approx(expected, rel=1e-9) if math.isfinite(expected) else got == np.inf, \
                (name, pose_name, i, j)


def test_camera_invalid_pixels_and_depth_kinds(small_cameras):
    street = world.make_street(SEED)
    for name, camera in small_cameras.items():
        pose = world.preset_pose(name, SEED)
        hit = world.cast(street, camera, pose=pose)
        image, distance = world.render(street, camera, pose=pose)
        _, z = world.render(street, camera, None, pose, depth_kind="z")
        assert distance.dtype == z.dtype == np.float32 and image.shape == (*camera.image_size, 3)
        found = np.isfinite(hit["distance"])
        np.testing.assert_array_equal(distance, np.where(found, hit["distance"], 0.0).astype(np.float32))
        np.testing.assert_array_equal(z, np.where(found, hit["z"], 0.0).astype(np.float32))
        valid = hit["valid"]
        sky = valid & ~found
        assert sky.any() and (image[sky] > 0).all()  # sky is seen, and not black
        if name == "panorama":
            assert valid.all()
        else:
            assert 0.3 < valid.mean() < 0.9
            assert (image[~valid] == 0).all() and (hit["material"][~valid] == world.MATERIALS["sky"]).all()
            assert (hit["object"][~valid] == -1).all() and (distance[~valid] == 0).all()
        beyond = found & (camera.off_axis_angle() >= math.pi / 2)
        assert (z[beyond] == 0).all() and (distance[beyond] > 0).all()
        if name != "panorama":
            assert beyond.sum() > 20, name
        with pytest.raises(ValueError, match="image size"):
            world.cast(street, camera, (10, 10), pose)


def test_camera_orientation():
    """Level cameras: forward along the street (the principal point sees the far end), up is up (road below the
    principal point, sky only above it); the panorama's horizon is its middle row and its longitude seam is
    seamless; pitch moves the view."""
    street = world.make_street(SEED)
    level = world.CameraPose(height=1.6, z=40.0)
    for name, s in SMALL.items():
        camera = world.preset_source_camera(name).scaled(s)
        hit = world.cast(street, camera, pose=level)
        cx, cy = camera.principal_point
        rows = np.nonzero(np.isin(hit["material"], [world.MATERIALS["road"], world.MATERIALS["marking"]]))[0]
        sky = hit["valid"] & (hit["object"] < 0)
        below = hit["valid"] & (np.arange(sky.shape[0]) > cy + 1)[:, None]
        assert rows.min() > cy and np.nonzero(sky)[0].min() < cy - 5, name
        assert (sky & below).sum() < 0.01 * below.sum(), name  # sky below the horizon only in slivers (side gaps)
        assert hit["distance"][round(cy), round(cx)] > 100.0, name
        up = world.cast(street, camera, pose=world.CameraPose(height=1.6, pitch=math.radians(10.0)))
        assert (up["object"] < 0).sum() > (hit["object"] < 0).sum(), name
    pano = world.preset_source_camera("panorama")
    for seed in (1_000_003,):
        frame = world.render_frame(seed, "panorama")
        H, W = pano.image_size
        pose = world.preset_pose("panorama", seed)
        assert pose.pitch == pose.roll == 0.0 and 1.5 <= pose.height <= 1.8 and 30.0 <= pose.z <= 80.0
        road = np.isin(world.cast(world.make_street(seed), pano.scaled(0.25), pose=pose)["material"],
                       [world.MATERIALS["road"], world.MATERIALS["marking"]])
        assert np.nonzero(road)[0].min() >= road.shape[0] // 2
        assert (frame["depth"][H // 2:] > 0).mean() > 0.97  # below the horizon: the street all round
        seam = np.abs(frame["image"][:, 0].astype(int) - frame["image"][:, -1].astype(int)).mean()
        step = np.abs(frame["image"][:, 0].astype(int) - frame["image"][:, 1].astype(int)).mean()
        assert seam < 2.0 * step + 1.0


def test_panorama_pose_is_clear_of_every_box():
    for seed in range(20):
        s, pose = world.make_street(seed), world.preset_pose("panorama", seed)
        C = np.array([pose.x, -pose.height, pose.z])
        assert not np.any(np.all((s.boxes[:, :3] - 0.5 < C) & (C < s.boxes[:, 3:] + 0.5), axis=1))
        assert world.preset_pose("fisheye190", seed) == world.preset_pose("kitti360", seed) == world.random_pose(seed)


def test_camera_frames_cache_and_manifest(tmp_path, monkeypatch):
    data = world.StreetWorld("panorama", seeds=[21], cache_dir=tmp_path / "cache")
    first = data[0]
    assert set(first) == {"image", "depth", "name", "camera", "depth_kind", "z", "distance", "valid_mask"}
    assert first["depth_kind"] == "distance" and first["depth"] is first["distance"] and first["name"] == "panorama_000021"
    assert first["camera"] is world.preset_source_camera("panorama")
    manifest = world.write_manifest(tmp_path / "out", "panorama", [21])
    monkeypatch.setattr(world, "render_frame", lambda *a, **k: (_ for _ in ()).throw(AssertionError("rendered again")))
    second = data[0]
    for key in ("image", "depth", "z", "distance", "valid_mask"):
        assert np.array_equal(first[key], second[key]) and first[key].dtype == second[key].dtype
    assert second["camera"] is first["camera"] and second["depth_kind"] == "distance"
    (entry,) = json.loads(manifest.read_text())
    assert entry["depth_kind"] == "distance" and entry["valid_mask"] == "panorama_000021_valid.png"
    assert camera_from_dict(entry["camera"]).to_dict() == first["camera"].to_dict() and "K" not in entry
    depth = read_depth_png(tmp_path / "out" / entry["depth"], entry["depth_scale"])
    assert np.abs(depth - np.minimum(first["distance"], 255.99)).max() <= 1.0 / 256.0
    assert isinstance(first["camera"], Camera)


def test_old_cache_files_are_rendered_again(tmp_path):
    frame = world.render_frame(21, "wide")
    (tmp_path / "c").mkdir()
    np.savez(tmp_path / "c" / "wide_000021.npz", image=frame["image"] * 0, depth=frame["depth"], K=frame["K"],
             name=np.array(frame["name"]))
    item = world.StreetWorld("wide", seeds=[21], cache_dir=tmp_path / "c")[0]
    assert np.array_equal(item["image"], frame["image"]) and "distance" in item
    with np.load(tmp_path / "c" / "wide_000021.npz") as z:
        assert "camera" in z.files and np.array_equal(z["image"], frame["image"])


def test_culling_keeps_every_hit(monkeypatch):
    """The tile culling of general cameras changes nothing: the same cast with every tile tested on every primitive."""
    street = world.make_street(SEED)
    tiny = {name: world.preset_source_camera(name).scaled(s) for name, s in
            (("fisheye190", 0.125), ("kitti360", 0.05), ("panorama", 0.125))}
    poses = {(name, p): pose for name in tiny for p, pose in (("preset", world.preset_pose(name, SEED)), ("tilted", TILTED))}
    culled = {key: world.cast(street, tiny[key[0]], pose=pose) for key, pose in poses.items()}
    monkeypatch.setattr(world, "_TILE", 3)  # fine tiles: tight bounds, where a culling slip shows
    culled_fine = {key: world.cast(street, tiny[key[0]], pose=pose) for key, pose in poses.items()}
    monkeypatch.setattr(world._Tiles, "select", lambda self, bound: np.arange(len(self.ids)))
    for (name, p), hit in culled.items():
        full = world.cast(street, tiny[name], pose=poses[name, p])
        for key in ("object", "distance", "normal", "material"):
            assert np.array_equal(hit[key], full[key]), (name, p, key)
            assert np.array_equal(culled_fine[name, p][key], full[key]), (name, p, key, "fine tiles")
