"""patchwrap.finetune.data.PatchDataset: ground truth through the patch camera, flip equivariance, determinism, coverage,
for pinhole K and any camera (fisheye, panorama)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import require_data
from reference.geometry import fraction_outside

from patchwrap import Intrinsics, PatchLayout, extract_depth, extract_patches, make_patch, plan_layout
from patchwrap.cameras import Camera, Equirectangular, Fisheye, OpenCV, Pinhole, camera_from_dict
from patchwrap.evals.datasets import ManifestDataset
from patchwrap.finetune.data import PatchDataset
from patchwrap.options import DEFAULT_FOV_PADDING
from patchwrap.planning.fov import admissible_directions, make_ray_patch
from patchwrap.sampling.geometry_cache import GEOMETRY_CACHE
from patchwrap.synthetic import DistanceOracle, render_scene, scene_distance


@pytest.fixture(scope="module")
def kitti():
    return ManifestDataset(require_data("kitti_raw"))


@pytest.fixture(scope="module")
def nyu():
    return ManifestDataset(require_data("nyu"))


class _Mirrored:
    """The data set with every image, depth map and K mirrored left-right (built independently of PatchDataset)."""

    def __init__(self, base):
        self.base = base

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        item = self.base[i]
        W = item["image"].shape[1]
        return {"image": np.ascontiguousarray(item["image"][:, ::-1]), "depth": np.ascontiguousarray(item["depth"][:, ::-1]),
                "K": Intrinsics.from_matrix(item["K"]).flipped(W).numpy(), "name": item["name"]}


def _splat_numpy(depth: np.ndarray, H: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Independent splat: every valid point to its nearest patch pixel, z' = z r_z, nearest wins."""
    h, w = size
    ys, xs = np.nonzero(depth > 0)
    q = np.stack([xs, ys, np.ones_like(xs)], 1).astype(np.float64) @ H.T
    u, v = np.floor(q[:, 0] / q[:, 2] + 0.5), np.floor(q[:, 1] / q[:, 2] + 0.5)
    hit = (q[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.full(h * w, np.inf)
    np.minimum.at(out, (v[hit] * w + u[hit]).astype(np.int64), depth[ys, xs][hit].astype(np.float64) * q[hit, 2])
    return np.where(np.isfinite(out), out, 0.0).reshape(h, w)


@pytest.mark.parametrize("augment", [False, True])
def test_sparse_ground_truth_is_the_splat_of_the_same_patch_camera(kitti, augment):
    ds = PatchDataset(kitti, patch_size=(256, 384), patches_per_image=2, padding=0.1, augment=augment, seed=3)
    for i in range(4):
        s, d = ds[i], ds.draw(i)
        item = kitti[d.index]
        want = extract_depth(item["depth"], ds.layout(d)).depth[0]
        independent = _splat_numpy(item["depth"], d.patch.H, (256, 384))
        got = s["depth"].flip(-1) if s["flip"] else s["depth"]
        torch.testing.assert_close(got, want, rtol=0, atol=0)
        np.testing.assert_allclose(got.numpy(), independent, rtol=1e-6, atol=0)
        assert int((got > 0).sum()) > 5000
        if augment:
            assert d.roll != 0.0


def test_dense_ground_truth_is_z_times_r_z_at_the_nearest_source_pixel(nyu):
    ds = PatchDataset(nyu, patch_size=(224, 320), focal=400.0, augment=False, seed=1)
    s, d = ds[0], ds.draw(0)
    depth = nyu[d.index]["depth"]
    h, w = 224, 320
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float64)
    src = np.stack([gx, gy, np.ones_like(gx)], -1) @ np.linalg.inv(d.patch.H).T
    x, y = np.floor(src[..., 0] / src[..., 2] + 0.5), np.floor(src[..., 1] / src[..., 2] + 0.5)
    ok = (x >= 0) & (x < depth.shape[1]) & (y >= 0) & (y < depth.shape[0])
    xi, yi = x[ok].astype(int), y[ok].astype(int)
    r_z = d.patch.H[2, 0] * xi + d.patch.H[2, 1] * yi + d.patch.H[2, 2]
    want = np.zeros((h, w))
    want[ok] = depth[yi, xi] * r_z
    np.testing.assert_allclose(s["depth"].numpy(), want, rtol=1e-6, atol=0)
    assert (s["depth"] > 0).float().mean() > 0.5


@pytest.mark.parametrize("roll_deg", [0.0, 6.0])
def test_flipped_sample_is_the_patch_of_the_mirrored_image_at_the_mirrored_centre(kitti, roll_deg):
    ds = PatchDataset(kitti, patch_size=(256, 384), padding=0.1, flip_probability=1.0, max_roll_deg=roll_deg, jitter=0.0,
                      seed=5)
    mirrored = _Mirrored(kitti)
    for i in range(3):
        s, d = ds[i], ds.draw(i)
        assert s["flip"]
        item = mirrored[d.index]
        W = item["image"].shape[1]
        cx, cy = d.patch.center
        # mirroring the world reverses the roll about the optical axis
        patch = make_patch(item["K"], (W - 1 - cx, cy), (256, 384), roll=-d.roll)
        layout = PatchLayout(item["image"].shape[:2], item["K"], (patch,), "warp")
        image = torch.from_numpy(item["image"]).permute(2, 0, 1).float() / 255
        torch.testing.assert_close(s["image"], extract_patches(image, layout)[0], atol=2e-4, rtol=0)
        want = extract_depth(item["depth"], layout).depth[0]
        same = (s["depth"] == want).float().mean()
        assert same > 0.999  # only exact .5 ties of the nearest-pixel rounding may differ
        torch.testing.assert_close(s["K"], torch.as_tensor(patch.K, dtype=torch.float32))


def test_flipped_crop_keeps_its_K_consistent(kitti):
    ds = PatchDataset(kitti, method="crop", patch_size=(256, 384), flip_probability=1.0, jitter=0.0, seed=2)
    s, d = ds[0], ds.draw(0)
    item = kitti[d.index]
    W = item["image"].shape[1]
    x0, y0 = d.patch.crop_offset
    np.testing.assert_array_equal((s["image"] * 255).round().byte().permute(1, 2, 0).numpy(),
                                  item["image"][y0:y0 + 256, x0:x0 + 384][:, ::-1])
    K_mirrored_crop = Intrinsics.from_matrix(item["K"]).flipped(W).cropped(W - 384 - x0, y0).numpy()
    np.testing.assert_allclose(s["K"].numpy(), K_mirrored_crop, rtol=1e-6)


def test_crop_samples_are_slices_and_carry_the_cropped_K(kitti):
    ds = PatchDataset(kitti, method="crop", patch_size=(200, 300), augment=False, seed=0)
    s, d = ds[1], ds.draw(1)
    item = kitti[d.index]
    x0, y0 = d.patch.crop_offset
    assert 0 <= x0 <= 1242 - 300 and 0 <= y0 <= 375 - 200
    np.testing.assert_array_equal((s["image"] * 255).round().byte().permute(1, 2, 0).numpy(),
                                  item["image"][y0:y0 + 200, x0:x0 + 300])
    np.testing.assert_array_equal(s["depth"].numpy(), item["depth"][y0:y0 + 200, x0:x0 + 300])
    np.testing.assert_allclose(s["K"].numpy(), Intrinsics.from_matrix(item["K"]).cropped(x0, y0).numpy(), rtol=1e-6)


def test_full_samples_are_the_whole_image(kitti):
    ds = PatchDataset(kitti, method="full", augment=False)
    s = ds[2]
    item = kitti[2]
    assert s["image"].shape == (3, 375, 1242) and bool(s["valid"].all())
    np.testing.assert_array_equal(s["depth"].numpy(), item["depth"])
    with pytest.raises(ValueError, match="whole"):
        PatchDataset(kitti, method="full", patch_size=(100, 100))[0]


def test_centres_are_admissible_and_reach_the_sides_of_the_layout(kitti):
    size, padding = (256, 384), 0.1
    ds = PatchDataset(kitti, patch_size=size, patches_per_image=200, padding=padding, max_roll_deg=5.0, seed=0)
    draws = [ds.draw(i) for i in range(0, len(ds), 3)]
    K = kitti[0]["K"]
    layout = plan_layout((375, 1242), K, patch_size=size, padding=padding)
    xs = np.array([d.patch.center[0] for d in draws])
    lo, hi = layout.patches[0].center[0], layout.patches[-1].center[0]
    assert xs.min() < lo + 0.05 * (hi - lo) and xs.max() > hi - 0.05 * (hi - lo)
    for d in draws[:40]:
        assert fraction_outside(d.patch.H, size, (375, 1242)) <= padding + 0.02
    rolls = np.array([d.roll for d in draws])
    assert np.abs(rolls).max() <= math.radians(5.0) and rolls.std() > math.radians(1.5)
    # uniform over the admissible set: no pile-up in the centre
    left, right = (xs < (lo + hi) / 2).mean(), (xs >= (lo + hi) / 2).mean()
    assert abs(left - right) < 0.1


def test_same_seed_same_samples_and_epochs_differ(kitti):
    a = PatchDataset(kitti, patch_size=(128, 192), seed=7)
    b = PatchDataset(kitti, patch_size=(128, 192), seed=7)
    for i in (0, 2):
        torch.testing.assert_close(a[i]["image"], b[i]["image"], rtol=0, atol=0)
        torch.testing.assert_close(a[i]["depth"], b[i]["depth"], rtol=0, atol=0)
    b.set_epoch(1)
    assert not torch.equal(a[0]["image"], b[0]["image"])
    c = PatchDataset(kitti, patch_size=(128, 192), seed=8)
    assert not torch.equal(a[0]["image"], c[0]["image"])


def test_dataloader_workers_give_the_same_batches(kitti):
    ds = PatchDataset(kitti, patch_size=(96, 160), patches_per_image=2, seed=11)

    def batches(workers):
        loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=workers, shuffle=False)
        return [b for b in loader]

    serial, parallel = batches(0), batches(2)
    assert len(serial) == 3
    for x, y in zip(serial, parallel):
        for key in ("image", "depth", "valid", "K", "center"):
            torch.testing.assert_close(x[key], y[key], rtol=0, atol=0)


def test_colour_jitter_changes_colours_only_and_outside_pixels_keep_the_fill(kitti):
    kw = dict(patch_size=(256, 384), padding=0.3, flip_probability=0.0, max_roll_deg=0.0, seed=4,
              fill=(0.2, 0.4, 0.6))
    plain = PatchDataset(kitti, jitter=0.0, **kw)
    jittered = PatchDataset(kitti, jitter=0.2, **kw)
    i = next(i for i in range(len(plain)) if not bool(plain[i]["valid"].all()))
    p, j = plain[i], jittered[i]
    torch.testing.assert_close(p["depth"], j["depth"], rtol=0, atol=0)
    torch.testing.assert_close(p["center"], j["center"], rtol=0, atol=0)
    assert (p["image"] - j["image"]).abs()[:, p["valid"]].mean() > 0.01
    outside = ~p["valid"]
    for img in (p["image"], j["image"]):
        torch.testing.assert_close(img[:, outside], torch.tensor([0.2, 0.4, 0.6]).view(3, 1).expand(3, int(outside.sum())))
    assert float(j["image"].min()) >= 0 and float(j["image"].max()) <= 1


@pytest.mark.parametrize("kwargs, match", [
    (dict(patch_size=None), "patch_size"),
    (dict(patch_size=(0, 10)), "patch_size"),
    (dict(patch_size=(100, 100), method="crop", focal=500.0), "focal"),
    (dict(patch_size=(100, 100), method="sphere"), "method"),
    (dict(patch_size=(100, 100), padding=1.0), "padding"),
    (dict(patch_size=(100, 100), patches_per_image=0), "patches_per_image"),
    (dict(patch_size=(100, 100), jitter=-0.1), "jitter"),
    (dict(patch_size=(100, 100), fill=(0, 0)), "fill"),
])
def test_bad_arguments_are_named(kitti, kwargs, match):
    with pytest.raises(ValueError, match=match):
        PatchDataset(kitti, **kwargs)


def test_no_admissible_centre_says_what_to_change(kitti):
    ds = PatchDataset(kitti, patch_size=(370, 600), focal=600.0, augment=False)
    with pytest.raises(ValueError, match="no admissible centre"):
        ds[0]


# ----------------------------------------------------------------------------------------- any camera
# Items carry "camera" (patchwrap.cameras) and "depth_kind"; the scene is patchwrap.synthetic's analytic one, so the
# ground truth of every patch is known exactly. Small cameras keep the per-camera work (valid_mask, rays) quick.

FISHEYE_190 = Fisheye(fx=300.0, fy=300.0, cx=517.0, cy=508.0, k1=0.02, k2=-0.003, width=1024, height=1024,
                      max_angle=math.radians(95.0))
FISHEYE_220 = Fisheye(fx=260.0, fy=260.0, cx=511.5, cy=511.5, width=1024, height=1024, max_angle=math.radians(110.0))
PANORAMA = Equirectangular(width=256, height=128)


def _scene_item(camera, depth_kind=None, keep=None, seed=0, name="scene", size=(96, 128)):
    """An item of the analytic scene seen by ``camera`` (or a K, of an image of ``size``): float RGB, exact depth
    of ``depth_kind`` (the camera's default), only a random ``keep`` share of it when given (LiDAR-like)."""
    image, depth = render_scene(size if isinstance(camera, np.ndarray) else camera.image_size, camera, depth_kind)
    depth = depth.float().numpy()
    if keep is not None:
        depth = np.where(np.random.default_rng(seed).random(depth.shape) < keep, depth, 0.0).astype(np.float32)
    item = {"image": image.permute(1, 2, 0).numpy(), "depth": depth, "name": name}
    if isinstance(camera, np.ndarray):
        item["K"] = camera
    else:
        item["camera"], item["depth_kind"] = camera, depth_kind or camera.default_depth_kind
    return item


def _patch_source_pixels(camera, patch):
    """Independently of patchwrap.sampling.extract: the nearest source pixel (x, y) of every patch pixel, (h, w) each, and
    whether the patch pixel sees the scene: all 2 x 2 source pixels of its bilinear read are valid."""
    h, w = patch.size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(patch.K).T @ patch.R  # R^T K'^-1 p, row vectors
    xy, ok = camera.project(rays)
    ok &= camera.in_image(xy)
    x, y = np.floor(xy[..., 0] + 0.5), np.floor(xy[..., 1] + 0.5)
    if camera.wraps:
        x = np.mod(x, camera.width)
    x = np.clip(x, 0, camera.width - 1).astype(np.int64)
    y = np.clip(y, 0, camera.height - 1).astype(np.int64)
    valid = camera.valid_mask()
    for dx in (0, 1):
        for dy in (0, 1):
            xn = np.floor(xy[..., 0]) + dx
            xn = np.mod(xn, camera.width) if camera.wraps else xn
            xn = np.clip(xn, 0, camera.width - 1).astype(np.int64)
            yn = np.clip(np.floor(xy[..., 1]) + dy, 0, camera.height - 1).astype(np.int64)
            ok &= valid[yn, xn]
    return x, y, ok


def _analytic_z_prime(camera, patch, rays):
    """z' of the analytic scene along source rays (..., 3) in the patch camera: distance times q_z, q = R rhat."""
    rho = scene_distance(torch.from_numpy(rays)).numpy()
    qz = rays @ patch.R[2]
    return rho * qz, qz


@pytest.mark.parametrize("depth_kind", ["distance", "z"])
def test_fisheye_patch_ground_truth_is_the_analytic_patch_depth(depth_kind):
    camera = FISHEYE_190.scaled(0.5)
    ds = PatchDataset([_scene_item(camera, depth_kind)], patch_size=(96, 128), patches_per_image=6, jitter=0.0, seed=2)
    rel, looked_past_60 = [], False
    for i in range(len(ds)):
        s, d = ds[i], ds.draw(i)
        # the oracle reads the scene's distance from the patch's colours: the exact z' of every patch pixel
        z = DistanceOracle()(s["image"][None], s["K"][None])[0]
        ok = s["valid"] & (s["depth"] > 0)
        assert bool((s["depth"][~s["valid"]] == 0).all())
        rel.append(((s["depth"][ok] - z[ok]).abs() / z[ok]).double())
        looked_past_60 |= math.degrees(math.acos(d.patch.direction[2])) > 60
        if depth_kind == "distance":
            assert ok.float().mean() > 0.7
    rel = torch.cat(rel)
    assert looked_past_60
    assert float(rel.median()) < 1e-3  # what remains is the nearest-pixel resampling of the ground truth
    assert float(rel.quantile(0.99)) < 6e-3


@pytest.mark.parametrize("camera, depth_kind", [(FISHEYE_190.scaled(0.25), "distance"), (FISHEYE_190.scaled(0.25), "z"),
                                                (PANORAMA, "distance")], ids=["fisheye-distance", "fisheye-z", "panorama"])
def test_ray_patch_ground_truth_is_z_prime_of_the_nearest_source_ray(camera, depth_kind):
    ds = PatchDataset([_scene_item(camera, depth_kind)], patch_size=(48, 64), patches_per_image=4, jitter=0.0, seed=4)
    for i in range(len(ds)):
        s, d = ds[i], ds.draw(i)
        x, y, ok = _patch_source_pixels(camera, d.patch)
        rays, _ = camera.unproject(np.stack([x, y], -1).astype(np.float64))
        z_prime, qz = _analytic_z_prime(camera, d.patch, rays)
        if depth_kind == "z":
            ok &= rays[..., 2] > 0  # z-depth is undefined at and past 90 degrees: no ground truth there
        want = np.where(ok & (qz > 0), z_prime, 0.0)
        got = (s["depth"].flip(-1) if s["flip"] else s["depth"]).numpy()
        valid = (s["valid"].flip(-1) if s["flip"] else s["valid"]).numpy()
        assert (valid == _patch_source_pixels(camera, d.patch)[2]).mean() > 0.999
        assert ((got > 0) == (want > 0)).mean() > 0.999
        both = (got > 0) & (want > 0)
        np.testing.assert_allclose(got[both], want[both], rtol=1e-5)
        assert both.mean() > 0.5


def test_sparse_ground_truth_is_splatted_and_keeps_each_points_exact_depth():
    camera = FISHEYE_190.scaled(0.25)
    dense = _scene_item(camera)
    sparse = _scene_item(camera, keep=0.03, seed=1)
    kw = dict(patch_size=(48, 64), patches_per_image=6, max_roll_deg=8.0, seed=6)
    ds, ds_dense = PatchDataset([sparse], **kw), PatchDataset([dense], **kw)
    ys, xs = np.nonzero(sparse["depth"] > 0)
    rays, _ = camera.unproject(np.stack([xs, ys], 1).astype(np.float64))
    rho = sparse["depth"][ys, xs].astype(np.float64)
    np.testing.assert_array_equal(rho, dense["depth"][ys, xs])
    for i in range(len(ds)):
        s, d = ds[i], ds.draw(i)
        assert d.patch.direction.tolist() == ds_dense.draw(i).patch.direction.tolist()  # draws ignore the depth
        # independent splat: every kept point to the patch pixel nearest its exact projection, nearest wins
        h, w = d.patch.size
        q = rays @ d.patch.R.T
        front = q[:, 2] > 0
        qz = np.where(front, q[:, 2], 1.0)
        u = np.floor(d.patch.K[0, 0] * q[:, 0] / qz + d.patch.K[0, 2] + 0.5)
        v = np.floor(d.patch.K[1, 1] * q[:, 1] / qz + d.patch.K[1, 2] + 0.5)
        hit = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        want = np.full(h * w, np.inf)
        np.minimum.at(want, (v[hit] * w + u[hit]).astype(np.int64), rho[hit] * q[hit, 2])
        want = np.where(np.isfinite(want), want, 0.0).reshape(h, w)
        got = (s["depth"].flip(-1) if s["flip"] else s["depth"]).numpy()
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=0)
        assert 20 < (got > 0).sum() < 0.2 * h * w  # splatted: about 3% of the source pixels the patch sees
        # each kept value is the dense ground truth at its patch pixel, up to where in the pixel the point lies
        gd = ds_dense[i]["depth"]
        gd = (gd.flip(-1) if s["flip"] else gd).numpy()
        kept = (got > 0) & (gd > 0)
        assert np.median(np.abs(got[kept] / gd[kept] - 1)) < 3e-3


@pytest.mark.parametrize("camera, beyond_90", [(FISHEYE_220.scaled(0.25), 0.04), (PANORAMA, 0.4)],
                         ids=["fisheye220", "panorama"])
def test_patches_look_sideways_and_backward_where_the_camera_sees(camera, beyond_90):
    size = (48, 64)
    ds = PatchDataset([_scene_item(camera)], patch_size=size, patches_per_image=300, seed=0)
    draws = [ds.draw(i) for i in range(len(ds))]
    directions = np.stack([d.patch.direction for d in draws])
    angle = np.degrees(np.arccos(np.clip(directions[:, 2], -1, 1)))
    assert angle.max() <= math.degrees(camera.max_angle) + 1e-9
    assert (angle > 90).mean() > beyond_90
    rolls = np.array([d.roll for d in draws])
    assert np.abs(rolls).max() <= math.radians(5.0) and rolls.std() > math.radians(1.5)
    assert admissible_directions(camera, directions, size, camera.focal_per_radian, padding=DEFAULT_FOV_PADDING,
                                 roll=rolls).all()
    # uniform over the directions: left and right alike
    assert abs((directions[:, 0] < 0).mean() - 0.5) < 0.1
    if camera.wraps:  # the whole sphere: half of it behind, and patches straight backward too
        assert abs((angle > 90).mean() - 0.5) < 0.1 and (angle > 135).mean() > 0.08
    for d in draws[:3]:
        np.testing.assert_allclose(d.patch.R @ d.patch.R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(d.patch.K, make_ray_patch(camera, d.patch.direction, size, camera.focal_per_radian).K)


def _mixed_scenes():
    """A fisheye, a panorama and a pinhole item in one data set."""
    K = np.array([[60.0, 0.0, 63.5], [0.0, 60.0, 47.5], [0.0, 0.0, 1.0]])
    return [_scene_item(FISHEYE_190.scaled(0.25), name="fisheye"), _scene_item(PANORAMA, name="panorama"),
            _scene_item(K, name="pinhole")]


def test_any_camera_samples_are_the_same_for_any_worker_count_and_differ_across_epochs_and_seeds():
    items = _mixed_scenes()
    ds = PatchDataset(items, patch_size=(32, 48), focal=40.0, patches_per_image=2, seed=11)

    def batches(workers):
        loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=workers, shuffle=False)
        return [b for b in loader]

    serial, parallel = batches(0), batches(2)
    assert len(serial) == 3 and [b["name"] for b in serial] == [["fisheye"] * 2, ["panorama"] * 2, ["pinhole"] * 2]
    for x, y in zip(serial, parallel):
        for key in ("image", "depth", "valid", "K", "center", "direction"):
            torch.testing.assert_close(x[key], y[key], rtol=0, atol=0)
    again = PatchDataset(items, patch_size=(32, 48), focal=40.0, patches_per_image=2, seed=11)
    for i in range(4):
        torch.testing.assert_close(again[i]["image"], ds[i]["image"], rtol=0, atol=0)
        torch.testing.assert_close(again[i]["depth"], ds[i]["depth"], rtol=0, atol=0)
    again.set_epoch(1)
    other = PatchDataset(items, patch_size=(32, 48), focal=40.0, patches_per_image=2, seed=12)
    for i in range(4):
        assert not torch.equal(again[i]["direction"], ds[i]["direction"])
        assert not torch.equal(other[i]["direction"], ds[i]["direction"])


def test_flipped_ray_patch_is_the_patch_of_the_mirrored_image_and_camera():
    camera = FISHEYE_190.scaled(0.25)  # principal point off centre: the mirrored camera differs
    item = _scene_item(camera)
    ds = PatchDataset([item], patch_size=(48, 64), patches_per_image=3, flip_probability=1.0, max_roll_deg=6.0,
                      jitter=0.0, seed=5)
    mirrored = camera.flipped()
    assert mirrored.cx != camera.cx
    image = torch.from_numpy(np.ascontiguousarray(item["image"][:, ::-1])).permute(2, 0, 1)
    depth = np.ascontiguousarray(item["depth"][:, ::-1])
    for i in range(len(ds)):
        s, d = ds[i], ds.draw(i)
        assert s["flip"]
        dx, dy, dz = d.patch.direction
        # mirroring the world reverses the roll about the optical axis
        patch = make_ray_patch(mirrored, (-dx, dy, dz), (48, 64), camera.focal_per_radian, roll=-d.roll)
        layout = PatchLayout(camera.image_size, mirrored.pinhole_K(), (patch,), "warp", camera=mirrored)
        torch.testing.assert_close(s["image"], extract_patches(image, layout)[0], atol=2e-4, rtol=0)
        want = extract_depth(depth, layout, depth_kind="distance").depth[0]
        assert (s["depth"] == want).float().mean() > 0.999  # only exact .5 ties of the nearest-pixel rounding differ
        torch.testing.assert_close(s["K"], torch.as_tensor(patch.K, dtype=torch.float32))


def test_a_pinhole_camera_item_is_drawn_exactly_as_its_K():
    K = np.array([[60.0, 0.0, 63.5], [0.0, 60.0, 47.5], [0.0, 0.0, 1.0]])
    base = _scene_item(K)
    as_K = PatchDataset([base], patch_size=(32, 48), patches_per_image=3, seed=3)
    for camera in (Pinhole.from_matrix(K, (96, 128)), OpenCV(fx=60.0, fy=60.0, cx=63.5, cy=47.5, width=128, height=96)):
        item = {k: v for k, v in base.items() if k != "K"} | {"camera": camera, "depth_kind": "z"}
        ds = PatchDataset([item], patch_size=(32, 48), patches_per_image=3, seed=3)
        for i in range(len(ds)):
            for key in ("image", "depth", "valid", "K", "center"):
                torch.testing.assert_close(ds[i][key], as_K[i][key], rtol=0, atol=0)


def test_crop_of_a_fisheye_sees_it_as_the_on_axis_pinhole():
    camera = FISHEYE_190.scaled(0.25)
    item = _scene_item(camera)
    ds = PatchDataset([item], method="crop", patch_size=(64, 96), augment=False, seed=1)
    s, d = ds[0], ds.draw(0)
    x0, y0 = d.patch.crop_offset
    K = camera.pinhole_K()
    v, u = np.mgrid[y0:y0 + 64, x0:x0 + 96].astype(np.float64)
    norm = np.linalg.norm(np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T, axis=-1)
    want = item["depth"][y0:y0 + 64, x0:x0 + 96] / norm  # the z-depth of the pinhole K along the true distance
    np.testing.assert_allclose(s["depth"].numpy(), want, rtol=1e-6)
    np.testing.assert_allclose(s["K"].numpy(), Intrinsics.from_matrix(K).cropped(x0, y0).numpy(), rtol=1e-6)


def test_the_per_camera_work_is_done_once_not_per_sample(monkeypatch):
    camera = FISHEYE_190.scaled(0.25)
    items = [_scene_item(camera, name="a"), _scene_item(camera, keep=0.03, name="b")]

    class Reader:
        """Like a manifest reader that builds the camera anew every time an item is read."""

        def __len__(self):
            return 2

        def __getitem__(self, i):
            return {**items[i], "camera": camera_from_dict(camera.to_dict())}

    seen, rays = set(), []
    valid_mask, pixel_rays = Camera.valid_mask, Camera.pixel_rays
    monkeypatch.setattr(Camera, "valid_mask", lambda self: seen.add(id(self)) or valid_mask(self))
    monkeypatch.setattr(Camera, "pixel_rays", lambda self, **kw: rays.append(id(self)) or pixel_rays(self, **kw))
    GEOMETRY_CACHE.clear()  # the camera's rays are cached by content: an earlier test may hold this camera's
    ds = PatchDataset(Reader(), patch_size=(48, 64), patches_per_image=6, seed=0, cache_size=1)
    samples = [ds[i] for i in (0, 6, 1, 7, 2, 8, 3, 9)]  # the items alternate: each is read again and again
    assert all(int((s["depth"] > 0).sum()) > 20 for s in samples)
    # one camera instance holds the per-pixel work (valid_mask computes once per instance), and the source rays
    # are taken once, not per sample
    assert len(seen | set(rays)) == 1 and len(rays) <= 1


def test_no_admissible_direction_names_what_to_change():
    narrow = Fisheye(fx=75.0, fy=75.0, cx=127.5, cy=127.5, width=256, height=256, max_angle=math.radians(60.0))
    ds = PatchDataset([_scene_item(narrow)], patch_size=(256, 384), augment=False)
    with pytest.raises(ValueError, match=r"no admissible direction .*patch_size=256x384.*focal f'=75\.0.*padding=0\.25"):
        ds[0]


@pytest.mark.parametrize("change, match", [
    (dict(down=(0.0, 0.0, 0.0)), "down"),
    (dict(rotation="paper"), "rotation"),
    (dict(item={"depth_kind": "range"}), "depth_kind"),
    (dict(item={"camera": PANORAMA}), "camera"),
    (dict(item={"camera": None}), "neither 'camera' nor 'K'"),
])
def test_bad_camera_arguments_are_named(change, match):
    change = dict(change)
    item = _scene_item(FISHEYE_190.scaled(0.25)) | change.pop("item", {})
    if item.get("camera") is None:
        del item["camera"]
    with pytest.raises(ValueError, match=match):
        PatchDataset([item], patch_size=(32, 48), **change)[0]


FISHEYE_FRAMES = '''
import math

import numpy as np
import torch

from patchwrap.cameras import Fisheye
from patchwrap.synthetic import render_scene

CAMERA = Fisheye(fx=37.5, fy=37.5, cx=63.5, cy=63.5, k1=0.02, k2=-0.003, width=128, height=128,
                 max_angle=math.radians(95.0))


def frames(n=2, keep=None):
    """The analytic scene through a 190-degree fisheye, distance ground truth (a ``keep`` share of it)."""
    image, depth = render_scene(CAMERA.image_size, CAMERA)
    items = []
    for i in range(n):
        d = depth.float().numpy()
        if keep is not None:
            d = np.where(np.random.default_rng(i).random(d.shape) < keep, d, 0.0).astype(np.float32)
        items.append({"image": (image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8), "depth": d,
                      "camera": CAMERA, "depth_kind": "distance", "name": str(i)})
    return items


class TinyDepth(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 4, 3, padding=1)
        self.head = torch.nn.Conv2d(4, 1, 1)

    def forward(self, images):
        return torch.exp(self.head(torch.relu(self.conv(images)))[:, 0] + 3.0)
'''


def test_two_training_steps_on_fisheye_items(tmp_path, monkeypatch, capsys):
    import csv

    from patchwrap.finetune import train

    (tmp_path / "fisheye_frames.py").write_text(FISHEYE_FRAMES)
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "run"
    train({
        "model": {"factory": "fisheye_frames:TinyDepth", "adapter": "callable"},
        "data": {"train": {"kind": "factory", "factory": "fisheye_frames:frames", "kwargs": {"keep": 0.05}},
                 "val": {"kind": "factory", "factory": "fisheye_frames:frames", "kwargs": {"n": 1}}},
        "patches": {"size": [32, 48], "patches_per_image": 2, "padding": 0.25},
        "optimizer": {"name": "adamw", "lr_encoder": 1e-3, "lr_decoder": 1e-3},
        "schedule": {"name": "constant"},
        "steps": 2, "batch_size": 2, "device": "cpu", "out_dir": str(out), "progress": False, "log_every": 1,
    })
    capsys.readouterr()
    with open(out / "train_log.csv") as f:
        log = list(csv.DictReader(f))
    assert [int(r["step"]) for r in log] == [1, 2] and all(math.isfinite(float(r["loss"])) for r in log)
    with open(out / "metrics.csv") as f:
        metrics = list(csv.DictReader(f))
    assert metrics and math.isfinite(float(metrics[-1]["val_abs_rel"]))  # validated through the fisheye, distance
