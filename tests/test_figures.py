"""patchwrap.evals.figures: every panel titled, colour bars where there are colours, hatching (not black) where
there is no data, one outline colour per patch, file names that name the frame."""

from __future__ import annotations

import re
from types import SimpleNamespace

import numpy as np
import pytest

from patchwrap import PatchWrapper
from patchwrap.evals.figures import (
    HATCH_BACKGROUND,
    HATCH_STRIPE,
    PALETTE,
    depth_ticks,
    eval_figure,
    figure_filename,
    patch_colors,
    predict_figure,
    render_predict,
    safe_name,
)
from patchwrap.synthetic import DistanceOracle, demo_camera, render_scene

SIZE = (120, 360)
K = demo_camera(SIZE, 90.0)
HATCH = {HATCH_BACKGROUND, HATCH_STRIPE}


@pytest.fixture(scope="module")
def scene():
    image, z = render_scene(SIZE, K)
    gt = z.numpy().astype(np.float32)
    gt[:20, :50] = 0  # a corner without ground truth
    rgb = (image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) if image.ndim == 3 else image
    wrappers = {"full": PatchWrapper(DistanceOracle(), method="full"),
                "crop": PatchWrapper(DistanceOracle(), method="crop", patch_size=(64, 96), num_patches=3),
                "warp": PatchWrapper(DistanceOracle(), method="warp", patch_size=(96, 144))}
    preds = {m: w.predict(image, K) for m, w in wrappers.items()}
    return rgb, gt, preds


def colours(pixels: np.ndarray) -> set[tuple[int, int, int]]:
    return {tuple(int(v) for v in c) for c in np.unique(pixels.reshape(-1, 3), axis=0)}


def test_figure_file_names_name_the_frame_and_are_filesystem_safe():
    assert figure_filename(0, "scene_0") == "figure_000_scene_0.png"
    name = figure_filename(12, "2011_09_26/drive 0001: img?.png")
    assert name.startswith("figure_012_2011_09_26_drive_0001_img_.png") and re.fullmatch(r"[A-Za-z0-9._-]+", name)
    assert safe_name("../..") == "frame" and not safe_name(".hidden").startswith(".")


def test_every_panel_is_titled_and_colour_panels_have_their_bars(scene):
    rgb, gt, preds = scene
    fig = eval_figure(rgb, gt, preds, name="scene_0")
    H, W = fig.image.shape[:2]
    assert fig.image.dtype == np.uint8 and "scene_0" in fig.title
    kinds = [(p.kind, p.method) for p in fig.panels]
    assert kinds[:3] == [("image", None), ("ground_truth", None), ("legend", None)]
    assert kinds[3:] == [(k, m) for m in preds for k in ("layout", "depth", "error")]
    for p in fig.panels:
        x, y, w, h = p.box
        assert p.title and 0 <= x and x + w <= W and 0 <= y and y + h <= H, p
        if p.method:
            assert p.title.startswith(p.method), p.title
    for p in fig.panels:
        if p.kind in ("ground_truth", "depth", "error"):
            x, y, w, h = p.colorbar
            bar = fig.image[y:y + h, x:x + w]
            assert len(colours(bar[h // 2])) > 50  # a ramp of colours, not a blank strip
            assert p.colorbar_label == ("AbsRel = |pred - gt| / gt" if p.kind == "error" else
                                        "depth [m]  (colour ~ 1/depth: far = dark, near = bright)")
            assert not (set(colours(bar)) & HATCH)
        else:
            assert p.colorbar is None
    assert "AbsRel" in fig.panel("error", "warp").title
    depth_bar = fig.panel("depth", "warp").colorbar
    error_bar = fig.panel("error", "warp").colorbar
    row = lambda b: fig.image[b[1] + b[3] // 2, b[0]:b[0] + b[2]]  # noqa: E731
    assert not np.array_equal(row(depth_bar), row(error_bar))  # the error map is not the depth map's colours


def test_each_patch_is_outlined_in_its_own_colour(scene):
    rgb, gt, preds = scene
    fig = eval_figure(rgb, gt, preds, name="scene_0")
    for method, pred in preds.items():
        panel = fig.panel("layout", method)
        n = len(pred.layout.patches)
        assert len(panel.colors) == n and len(set(panel.colors)) == n
        seen = colours(fig.crop(panel))
        present = [c for c in PALETTE if c in seen]
        assert present == list(PALETTE[:n]), (method, n, present)


def test_no_prediction_and_no_ground_truth_are_hatched_not_black(scene):
    rgb, gt, preds = scene
    fig = eval_figure(rgb, gt, preds, name="scene_0")
    gt_panel = fig.crop(fig.panel("ground_truth"))
    assert colours(gt_panel[gt == 0]) == HATCH
    crop = preds["crop"]
    missing = ~np.asarray(crop.valid)
    assert missing.sum() > 1000
    for kind in ("depth", "error"):
        shown = fig.crop(fig.panel(kind, "crop"))
        assert colours(shown[missing]) == HATCH, kind
        assert not (colours(shown[np.asarray(crop.valid) & (gt > 0)]) & HATCH), kind
    assert "hatched" in fig.panel("depth", "crop").title and "hatched" in fig.panel("ground_truth").title


def test_predict_figure_has_a_title_a_metre_bar_hatching_and_patch_colours(scene):
    rgb, _, preds = scene
    pred = preds["crop"]
    depth, valid = np.asarray(pred.depth), np.asarray(pred.valid)
    fig = render_predict(rgb, depth, valid, pred.layout)
    panel = fig.panels[0]
    image = predict_figure(rgb, depth, valid, pred.layout)
    assert np.array_equal(image, fig.image) and image.dtype == np.uint8 and image.shape[1] == SIZE[1]
    assert image.shape[0] > SIZE[0] + 20  # a title above, a colour bar below
    assert "crop" in panel.title and "hatched = no prediction" in panel.title
    assert panel.colorbar_label.startswith("depth [m]")
    shown = fig.crop(panel)
    off = shown[~valid]
    hatched = np.isin(off.view([("", off.dtype)] * 3).ravel(),
                      np.array(sorted(HATCH), np.uint8).view([("", np.uint8)] * 3).ravel())
    assert hatched.mean() > 0.9  # all but the patch outlines and numbers drawn over them
    assert (off == 0).all(axis=1).mean() < 0.05
    assert [c for c in PALETTE if c in colours(shown)] == list(PALETTE[:len(pred.layout.patches)])
    plain = predict_figure(rgb, depth, np.ones_like(valid))
    assert "hatched" not in render_predict(rgb, depth, np.ones_like(valid)).title and plain.shape == image.shape


def test_depth_ticks_are_round_metres_in_order_and_apart():
    ticks = depth_ticks((1 / 80, 1 / 1.5), 600, 14)
    depths, xs = [d for d, _ in ticks], [x for _, x in ticks]
    assert len(ticks) >= 4 and depths == sorted(depths, reverse=True) and xs == sorted(xs)
    assert all(b - a >= 20 for a, b in zip(xs, xs[1:])) and {1.5, 2, 5, 10} & set(depths)


def test_many_patches_get_distinct_colours():
    colors = patch_colors(40)
    assert len(set(colors)) == 40 and colors[:len(PALETTE)] == list(PALETTE)
    assert not HATCH & set(colors)


def test_a_duck_typed_prediction_is_enough():
    depth = np.full(SIZE, 10.0, np.float32)
    pred = SimpleNamespace(depth=depth, valid=np.ones(SIZE, bool),
                           layout=PatchWrapper(DistanceOracle(), method="full").plan(SIZE, K))
    fig = eval_figure(np.zeros((*SIZE, 3), np.uint8), depth, {"m": pred}, name="x")
    assert fig.panel("error", "m").title.startswith("m error: AbsRel 0.000")


# --- issue 12: any camera ---

@pytest.fixture(scope="module")
def fisheye_scene():
    """A 64x64 190-degree fisheye (distance ground truth), warp patches planned over its view."""
    import math

    from patchwrap.cameras import Fisheye

    camera = Fisheye(fx=18.75, fy=18.75, cx=31.5, cy=31.5, k1=0.02, k2=-0.003, width=64, height=64,
                     max_angle=math.radians(95.0))
    image, dist = render_scene(camera.image_size, camera, "distance")
    rgb = (image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    pred = PatchWrapper(DistanceOracle(), method="warp", patch_size=(24, 36)).predict(image, camera)
    return camera, rgb, dist.numpy().astype(np.float32), pred


def test_fisheye_patches_are_curved_outlines_and_the_outside_of_the_view_is_hatched(fisheye_scene):
    from patchwrap.evals.figures import patch_outlines

    camera, rgb, gt, pred = fisheye_scene
    layout = pred.layout
    assert layout.is_ray
    outlines = patch_outlines(layout)
    assert len(outlines) == len(layout.patches) > 1
    for runs, (cx, cy) in outlines:
        pts = np.concatenate(runs)
        assert len(pts) > 4  # sampled along each side, not four corners
        assert pts[:, 0].min() - 1 <= cx <= pts[:, 0].max() + 1 and pts[:, 1].min() - 1 <= cy <= pts[:, 1].max() + 1
    # a side patch's border is not a quadrilateral: some border point lies off the chord of its side's ends
    runs, _ = max(outlines, key=lambda o: abs(o[1][0] - camera.cx))
    side = np.concatenate(runs)[:33]
    a, b = side[0], side[-1]
    d = b - a
    off = np.abs(d[0] * (side[:, 1] - a[1]) - d[1] * (side[:, 0] - a[0])) / np.linalg.norm(d)
    assert off.max() > 0.5
    fig = eval_figure(rgb, gt, {"warp": pred}, name="fisheye", camera=camera, depth_kind="distance")
    outside = ~camera.valid_mask()
    assert outside.sum() > 200  # the corners beyond the image circle
    image_panel = fig.panel("image")
    assert image_panel.scale == 5 and image_panel.box[2:] == (320, 320)  # a 64 px image drawn 5x: legible
    assert fig.crop(image_panel).shape[:2] == (320, 320) and fig.pixels(image_panel).shape[:2] == (64, 64)
    assert colours(fig.pixels(image_panel)[outside]) == HATCH
    assert not colours(fig.pixels(image_panel)[~outside]) & HATCH
    lay = fig.crop(fig.panel("layout", "warp"))
    assert [c for c in PALETTE if c in colours(lay)] == list(PALETTE[:len(layout.patches)])
    assert "hatched = outside the view" in fig.panel("image").title and "opencv_fisheye" in fig.panel("image").title
    assert fig.panel("ground_truth").title.startswith("ground truth distance")
    assert fig.panel("depth", "warp").colorbar_label.startswith("distance along the ray [m]")
    assert fig.panel("depth", "warp").title.startswith("warp distance")
    assert "of the view" in fig.panel("layout", "warp").title


def test_predict_figure_of_a_fisheye_outlines_its_patches(fisheye_scene):
    camera, rgb, _, pred = fisheye_scene
    fig = render_predict(rgb, np.asarray(pred.depth), np.asarray(pred.valid), pred.layout, depth_kind="distance")
    panel = fig.panels[0]
    assert panel.title.startswith("predicted distance (warp") and "hatched = unseen or not predicted" in panel.title
    assert panel.colorbar_label.startswith("distance along the ray")
    assert [c for c in PALETTE if c in colours(fig.crop(panel))] == list(PALETTE[:len(pred.layout.patches)])


def test_outlines_are_cut_where_they_cross_a_panorama_seam():
    from patchwrap.evals.figures import _split_at_jumps

    t = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    whole = np.stack([200 + 20 * np.cos(t), 50 + 10 * np.sin(t)], 1)  # a patch centred on x = 200 ...
    ring = whole % [210, 1000]  # ... in a 210-wide panorama: its right part wraps to the left edge
    runs = _split_at_jumps(ring, (100, 210))
    assert len(runs) == 2 and sum(len(r) for r in runs) == len(ring)
    for r in runs:
        assert np.abs(np.diff(r[:, 0])).max() < 10  # no stroke across the image
    assert len(_split_at_jumps(whole - [100, 0], (100, 210))) == 1  # away from the seam: one closed outline
    quad = np.array([[0.0, 0.0], [200.0, 0.0], [200.0, 90.0], [0.0, 90.0]])
    assert len(_split_at_jumps(quad, (100, 210))) == 1


def test_align_figure_titles_the_seams_and_shares_one_depth_scale(scene):
    from patchwrap.evals.figures import align_figure, seam_mask

    rgb, gt, preds = scene
    warp = preds["warp"]
    after = SimpleNamespace(depth=np.asarray(warp.depth) * 1.1, valid=np.asarray(warp.valid), layout=warp.layout)
    dominant = np.zeros(gt.shape, int)
    dominant[:, gt.shape[1] // 2:] = 1
    assert seam_mask(dominant).sum() == gt.shape[0]
    fig = align_figure(rgb, warp, after, dominant, seam_before=3.21, seam_after=0.98, seam_gt=1.01, name="f")
    depth_none, depth_aligned = fig.panel("depth", "none"), fig.panel("depth", "overlap")
    assert "seam 3.21" in depth_none.title and "seam 0.98" in depth_aligned.title and "1.01" in depth_none.title
    assert depth_none.colorbar_label.startswith("depth [m]") and depth_aligned.colorbar is not None
    ratio = fig.panel("ratio")
    assert ratio.colorbar is not None and "aligned / unaligned" in ratio.title
    assert [c for c in PALETTE if c in colours(fig.crop(fig.panel("layout")))] == \
        list(PALETTE[:len(warp.layout.patches)])


def test_align_demo_writes_a_png_of_the_figure(tmp_path):
    import cv2

    from patchwrap.evals.align_demo import align_demo

    out = tmp_path / "align.png"
    fig = align_demo(str(out), source="oracle", shrink=0.5)
    assert out.stat().st_size > 10_000
    written = cv2.imread(str(out))
    h, w = fig.image.shape[:2]
    assert written.shape == (round(h * 0.5), round(w * 0.5), 3)
    assert "seam" in fig.panel("depth", "none").title and fig.title.startswith("per-patch scale alignment")
