"""patchwrap.evals.metrics: hand-computed values, an independent implementation, crops and regions."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from patchwrap.evals.metrics import METRIC_KEYS, aggregate, crop_mask, depth_metrics, region_masks


def reference(pred, gt, min_depth=1e-3, max_depth=80.0):
    """A plain loop over pixels, written independently of patchwrap.evals.metrics."""
    ratios, abs_rel, sq_rel, sq, e, log10 = [], [], [], [], [], []
    for p, g in zip(pred.ravel().tolist(), gt.ravel().tolist()):
        if not (p > 0) or not (min_depth < g < max_depth):
            continue
        p = min(max(p, min_depth), max_depth)
        ratios.append(max(p / g, g / p))
        abs_rel.append(abs(p - g) / g)
        sq_rel.append((p - g) ** 2 / g)
        sq.append((p - g) ** 2)
        e.append(math.log(p) - math.log(g))
        log10.append(abs(math.log10(p) - math.log10(g)))
    n = len(ratios)
    mean_e = sum(e) / n
    return {
        "d1": sum(r < 1.25 for r in ratios) / n, "d2": sum(r < 1.5625 for r in ratios) / n,
        "d3": sum(r < 1.953125 for r in ratios) / n, "abs_rel": sum(abs_rel) / n, "sq_rel": sum(sq_rel) / n,
        "rmse": math.sqrt(sum(sq) / n), "rmse_log": math.sqrt(sum(x * x for x in e) / n),
        "silog": 100 * math.sqrt(sum(x * x for x in e) / n - mean_e ** 2), "log10": sum(log10) / n,
    }


def test_hand_computed_values():
    gt = np.array([[10.0, 20.0], [40.0, 0.0]])
    pred = np.array([[12.0, 20.0], [20.0, 5.0]])  # ratios 1.2, 1.0, 2.0; the last pixel has no ground truth
    m = depth_metrics(pred, gt)
    assert m["pixels"] == 3
    assert m["d1"] == pytest.approx(2 / 3) and m["d2"] == pytest.approx(2 / 3) and m["d3"] == pytest.approx(2 / 3)
    assert m["abs_rel"] == pytest.approx((0.2 + 0 + 0.5) / 3)
    assert m["sq_rel"] == pytest.approx((4 / 10 + 0 + 400 / 40) / 3)
    assert m["rmse"] == pytest.approx(math.sqrt((4 + 0 + 400) / 3))
    e = np.log([1.2, 1.0, 0.5])
    assert m["rmse_log"] == pytest.approx(math.sqrt(np.mean(e ** 2)))
    assert m["silog"] == pytest.approx(100 * math.sqrt(np.mean(e ** 2) - np.mean(e) ** 2))
    assert m["log10"] == pytest.approx(np.mean(np.abs(np.log10([1.2, 1.0, 0.5]))))


@pytest.mark.parametrize("seed", range(5))
def test_against_an_independent_implementation(seed):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(0.5, 90.0, (40, 60))
    gt[rng.random(gt.shape) < 0.3] = 0.0
    pred = gt * rng.lognormal(0.0, 0.3, gt.shape)
    pred[rng.random(gt.shape) < 0.1] = 0.0
    pred[0, :5] = 150.0  # clamped to max_depth
    ours = depth_metrics(torch.from_numpy(pred), gt)
    ref = reference(pred, gt)
    for k in METRIC_KEYS:
        assert ours[k] == pytest.approx(ref[k], rel=1e-9, abs=1e-12), k


def test_valid_mask_and_range_select_the_pixels():
    gt = np.full((4, 4), 10.0)
    gt[0, 0] = 85.0  # out of range for KITTI (80 m)
    pred = np.full((4, 4), 11.0)
    valid = np.ones((4, 4), bool)
    valid[1] = False
    m = depth_metrics(pred, gt, valid)
    assert m["pixels"] == 16 - 4 - 1
    assert depth_metrics(pred, gt, max_depth=10.0)["pixels"] == 0  # NYU's 10 m: 10.0 itself is out
    assert math.isnan(depth_metrics(pred, gt, max_depth=10.0)["abs_rel"])


def test_standard_crops_for_a_kitti_frame():
    garg = crop_mask((375, 1242), "garg")
    rows, cols = np.flatnonzero(garg.any(1)), np.flatnonzero(garg.any(0))
    assert (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) == (153, 371, 44, 1197)
    eigen = crop_mask((375, 1242), "eigen")
    rows, cols = np.flatnonzero(eigen.any(1)), np.flatnonzero(eigen.any(0))
    assert (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) == (124, 342, 44, 1197)
    kb = crop_mask((375, 1242), "kb")
    rows, cols = np.flatnonzero(kb.any(1)), np.flatnonzero(kb.any(0))
    assert (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) == (23, 375, 13, 1229)
    nyu = crop_mask((480, 640), "nyu_eigen")
    assert nyu.sum() == (471 - 45) * (601 - 41)
    with pytest.raises(ValueError, match="crop must be"):
        crop_mask((375, 1242), "square")


def test_crop_restricts_the_scored_pixels():
    gt = np.full((375, 1242), 10.0)
    pred = np.full((375, 1242), 12.0)
    pred[:100] = 50.0  # only above the Garg crop
    assert depth_metrics(pred, gt, crop="garg")["abs_rel"] == pytest.approx(0.2)
    assert depth_metrics(pred, gt)["abs_rel"] > 0.2


def test_region_thirds_partition_the_image():
    masks = region_masks((10, 31))
    total = sum(m.astype(int) for m in masks.values())
    assert (total == 1).all()
    assert [int(m[0].sum()) for m in masks.values()] == [10, 10, 11]


def test_aggregate_means_per_image_or_pools_pixels():
    a = depth_metrics(np.full((2, 2), 11.0), np.full((2, 2), 10.0))
    b = depth_metrics(np.full((4, 4), 30.0), np.full((4, 4), 20.0))
    empty = depth_metrics(np.zeros((2, 2)), np.full((2, 2), 10.0))
    mean = aggregate([a, b, empty])
    assert mean["images"] == 2 and mean["abs_rel"] == pytest.approx((0.1 + 0.5) / 2)
    pooled = aggregate([], pooled=[(np.full(4, 11.0), np.full(4, 10.0)), (np.full(16, 30.0), np.full(16, 20.0))])
    assert pooled["pixels"] == 20 and pooled["abs_rel"] == pytest.approx((4 * 0.1 + 16 * 0.5) / 20)


def test_bad_input():
    with pytest.raises(ValueError, match="same shape"):
        depth_metrics(np.ones((2, 2)), np.ones((3, 3)))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        depth_metrics(np.ones((2, 2, 1)), np.ones((2, 2, 1)))
    with pytest.raises(TypeError, match="pred must be"):
        depth_metrics([[1.0]], np.ones((1, 1)))


# --- issue 12: like with like (z vs distance) and errors by off-axis angle ---

def _equidistant(size=41, f=10.0, max_deg=110.0):
    """A Kannala-Brandt fisheye with k = 0: a pixel at radius r from the centre looks theta = r / f off axis."""
    from patchwrap.cameras import Fisheye

    c = (size - 1) / 2
    return Fisheye(fx=f, fy=f, cx=c, cy=c, width=size, height=size, max_angle=math.radians(max_deg))


def _theta(camera):
    yy, xx = np.mgrid[: camera.height, : camera.width].astype(np.float64)
    return np.hypot(xx - camera.cx, yy - camera.cy) / camera.fx


def test_distance_to_z_and_back_along_the_fisheye_rays():
    from patchwrap.evals.metrics import to_depth_kind

    camera = _equidistant()
    theta = _theta(camera)
    seen = theta <= math.radians(110)
    distance = np.where(seen, 10.0 + theta, 0.0).astype(np.float32)  # any field: 10 m on axis
    z, ok = to_depth_kind(distance, seen, camera, "distance", "z")
    front = seen & (theta < math.pi / 2 - 1e-6)
    assert np.array_equal(ok, front)  # z exists only in front of the camera: past 90 degrees not scored
    np.testing.assert_allclose(z[front], (distance * np.cos(theta))[front], rtol=1e-5)
    assert not z[~front].any()
    back, ok_back = to_depth_kind(z, ok, camera, "z", "distance")
    assert np.array_equal(ok_back, front)
    np.testing.assert_allclose(back[front], distance[front], rtol=1e-5)
    same, ok_same = to_depth_kind(distance, None, camera, "distance", "distance")
    assert np.array_equal(same, distance) and np.array_equal(ok_same, distance > 0)
    with pytest.raises(ValueError, match="'z' or 'distance'"):
        to_depth_kind(distance, None, camera, "depth", "z")
    with pytest.raises(ValueError, match="same size"):
        to_depth_kind(distance[:-1], None, camera, "distance", "z")


def test_like_with_like_scores_a_distance_prediction_against_z_ground_truth():
    """The true distance, converted to the ground truth's z, scores perfectly; scored as it is, it does not."""
    from patchwrap.evals.metrics import to_depth_kind

    camera = _equidistant(max_deg=80.0)
    theta = _theta(camera)
    seen = camera.valid_mask()
    distance = np.where(seen, 20.0, 0.0).astype(np.float32)
    gt_z = np.where(seen, 20.0 * np.cos(theta), 0.0).astype(np.float32)
    pred, ok = to_depth_kind(distance, seen, camera, "distance", "z")
    good = depth_metrics(pred, gt_z, ok)
    assert good["abs_rel"] < 1e-5 and good["d1"] == 1.0 and good["pixels"] == seen.sum()
    assert depth_metrics(distance, gt_z, seen)["abs_rel"] > 0.2  # 1 / cos(80 deg) - 1 = 4.8 at the rim


def test_angle_bins_of_a_fisheye():
    from patchwrap.evals.metrics import angle_bin_names, angle_bins

    camera = _equidistant(max_deg=95.0)
    bins = angle_bins(camera)
    assert list(bins) == ["0-30 deg", "30-60 deg", "60-90 deg", "90-100 deg"]  # 95 degrees: no bin beyond 100
    deg = np.degrees(_theta(camera))
    clear = np.all([np.abs(deg - e) > 1e-6 for e in (30, 60, 90, 95)], axis=0)  # away from the edges
    for name, (a, b) in zip(bins, [(0, 30), (30, 60), (60, 90), (90, 95)]):
        expected = (deg >= a) & ((deg <= b) if b == 95 else (deg < b))
        assert np.array_equal(bins[name][clear], expected[clear]), name
    stack = np.stack(list(bins.values()))
    assert np.array_equal(stack.sum(0), camera.valid_mask().astype(int))  # a partition of the seen pixels
    assert angle_bin_names(math.pi) == ["0-30 deg", "30-60 deg", "60-90 deg", "90-100 deg", "100-180 deg"]
    assert angle_bin_names(math.radians(60)) == ["0-30 deg", "30-60 deg"]
    by_array = angle_bins(camera.off_axis_angle())
    assert all(np.array_equal(by_array[k], bins[k]) for k in bins)
