"""patchwrap.evals.metrics: hand-computed values, an independent implementation, crops and regions; the seam
metric (issue 14) on synthetic dominant maps, a real KITTI layout and a real Gaussian merge."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from patchwrap.evals.metrics import METRIC_KEYS, SEAM_BAND, aggregate, crop_mask, depth_metrics, region_masks, seam_score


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


# --- issue 14: the seam metric ---

KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])


def tilted_plane(size, K=KITTI_K):
    """z (H, W) of a plane seen by the pinhole K: 10 m on axis, receding to the right and downwards."""
    v, u = np.mgrid[: size[0], : size[1]].astype(np.float64)
    x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    return 10.0 / (1.0 + 0.2 * x + 0.3 * y)


def strips(size, n):
    """A dominant map of n vertical strips of equal width: seams between columns only."""
    return np.broadcast_to(np.arange(size[1]) * n // size[1], size).copy()


def scaled(depth, dominant, factors):
    """``depth`` with each dominant region multiplied by its patch's factor (a hard per-patch scale error)."""
    return depth * np.where(dominant >= 0, np.asarray(factors)[np.maximum(dominant, 0)], 1.0)


def kitti_dominant(method="warp"):
    from patchwrap.merging.geometry import dominant_patch
    from patchwrap.model.constraints import InputConstraints
    from patchwrap.planning.plan import _plan_layout

    layout = _plan_layout((375, 1242), KITTI_K, constraints=InputConstraints(), method=method)
    return dominant_patch(layout).numpy(), len(layout.patches)


def test_seam_score_by_hand_with_one_pixel_band():
    log_depth = 0.01 * np.array([0, 1, 2, 3, 5, 6, 7, 8], np.float64)  # a 0.02 jump between columns 3 and 4
    depth = np.exp(log_depth)[None].repeat(3, 0)
    dominant = np.array([0, 0, 0, 0, 1, 1, 1, 1])[None].repeat(3, 0)
    assert seam_score(depth, None, dominant, band=0) == pytest.approx(2.0, rel=1e-3)  # 0.02 / 0.01
    assert seam_score(depth.T, None, dominant.T, band=0) == pytest.approx(2.0, rel=1e-3)  # across rows alike
    valid = np.ones(depth.shape, bool)
    valid[:, 2] = False  # every window now touches an invalid pixel
    assert math.isnan(seam_score(depth, valid, dominant, band=0))


@pytest.mark.parametrize("seed", range(3))
def test_per_patch_scale_errors_on_a_kitti_layout_show_as_seams(seed):
    """A smooth surface cut into the dominant regions of the default warp layout: exact, the seams are as smooth
    as the surface (about 1); each region scaled by a factor in [0.85, 1.15], well above 1."""
    dominant, n = kitti_dominant()
    assert n == 3 and (dominant >= 0).mean() > 0.8
    z = tilted_plane(dominant.shape)
    exact = seam_score(z, None, dominant)
    assert 0.9 < exact < 1.1, exact
    factors = np.random.default_rng(seed).uniform(0.85, 1.15, n)
    assert seam_score(scaled(z, dominant, factors), None, dominant) > 5.0


def test_crop_layout_and_torch_input():
    dominant, n = kitti_dominant("crop")
    z = tilted_plane(dominant.shape)
    bad = scaled(z, dominant, [1.1, 0.9, 1.05])
    ours = seam_score(torch.from_numpy(bad), torch.ones(dominant.shape, dtype=torch.bool), torch.from_numpy(dominant))
    assert ours == seam_score(bad, None, dominant) and ours > 20.0
    assert seam_score(z, None, dominant) < 1.1


def test_a_real_gaussian_merge_of_disagreeing_patches_shows_its_seams():
    """The wrapper's own merge blends the patches over a few pixels: the score still tells it from an exact merge."""
    from patchwrap import PatchWrapper
    from patchwrap.merging.geometry import dominant_patch
    from patchwrap.synthetic import DistanceOracle, render_scene

    factors = torch.tensor([0.9, 1.1, 0.95])

    class ScaledPatches(DistanceOracle):
        def forward(self, images, K):
            return super().forward(images, K) * factors[: images.shape[0], None, None]

    image, z = render_scene((375, 1242), KITTI_K)
    good = PatchWrapper(DistanceOracle(), batch_size=8).predict(image, KITTI_K)
    bad = PatchWrapper(ScaledPatches(), batch_size=8).predict(image, KITTI_K)
    dominant = dominant_patch(bad.layout)
    assert len(bad.layout.patches) == 3
    exact, seams = seam_score(good.depth, good.valid, dominant), seam_score(bad.depth, bad.valid, dominant)
    reference = seam_score(z.numpy(), None, dominant)
    assert exact < 1.1 and reference < 1.1 and seams > 10.0, (exact, reference, seams)
    assert seam_score(bad.depth, bad.valid, dominant, band=0) < 2.0  # a one-pixel jump misses most of the blend


def test_no_seams_give_nan():
    z = tilted_plane((60, 200))
    assert math.isnan(seam_score(z, None, np.zeros(z.shape, np.int64)))  # one patch
    apart = np.full(z.shape, -1)
    apart[:, :80], apart[:, 120:] = 0, 1  # two patches that do not touch: only edges against unseen pixels
    assert math.isnan(seam_score(z, None, apart))
    narrow = strips((60, 20), 2)  # a seam, but too little of either patch beside it for the windows
    assert math.isnan(seam_score(z[:, :20], None, narrow))
    assert not math.isnan(seam_score(z[:, :20], None, narrow, band=1))


def test_scene_edges_off_the_seams_do_not_raise_the_score():
    size = (90, 300)
    dominant = strips(size, 3)  # seams between columns 99 | 100 and 199 | 200
    z = tilted_plane(size)
    baseline = seam_score(z, None, dominant)
    edged = z.copy()
    edged[:, 50:] *= 1.5  # an occluding edge in the middle of the first patch
    edged[40:] *= 0.7  # a horizontal edge that crosses both seams
    edged[60:75, 140:160] *= 0.5  # an object inside the middle patch
    assert seam_score(edged, None, dominant) <= baseline * 1.01
    beside = z.copy()
    beside[:, 100 + SEAM_BAND + 4:] *= 1.5  # an edge just past the band, in a neighbouring window
    assert seam_score(beside, None, dominant) <= baseline * 1.01
    on = z.copy()
    on[:, 100:] *= 1.5  # an edge on a seam is a jump there (why dense ground truth is the reference)
    assert seam_score(on, None, dominant) > 5 * baseline
    bad = scaled(z, dominant, [0.9, 1.1, 0.95])
    assert seam_score(bad * np.where(edged > 0, edged / z, 1.0), None, dominant) == pytest.approx(
        seam_score(bad, None, dominant), rel=0.05)


def test_seam_score_is_invariant_to_a_global_depth_scale():
    dominant, n = kitti_dominant()
    bad = scaled(tilted_plane(dominant.shape), dominant, [1.12, 0.88, 1.0])
    for s in (1e-3, 0.5, 37.0):
        assert seam_score(s * bad, None, dominant) == pytest.approx(seam_score(bad, None, dominant), rel=1e-6)


def test_seam_score_bad_input():
    with pytest.raises(ValueError, match="same shape"):
        seam_score(np.ones((4, 4)), None, np.zeros((4, 5)))
    with pytest.raises(ValueError, match="band"):
        seam_score(np.ones((4, 4)), None, np.zeros((4, 4)), band=-1)
