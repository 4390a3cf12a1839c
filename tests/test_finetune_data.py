"""patchwrap.finetune.data.PatchDataset: ground truth through the patch camera, flip equivariance, determinism, coverage."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import require_data

from patchwrap import Intrinsics, PatchLayout, extract_depth, extract_patches, make_patch, plan_layout
from patchwrap.evals.datasets import ManifestDataset
from patchwrap.finetune.data import PatchDataset
from patchwrap.geometry import fraction_outside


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
