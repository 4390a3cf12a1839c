"""Per-patch scale alignment (patchwrap.merging.align, merge_patches(align=...)) on the analytic oracle with a known
per-patch scale error: the truth comes back up to one global factor, and with an anchor, exactly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from patchwrap import InputConstraints, PatchWrapper, extract_patches
from patchwrap.merging.align import solve_patch_scales
from patchwrap.merging.merge import merge_patches
from patchwrap.planning.plan import _plan_layout
from patchwrap.synthetic import DistanceOracle, render_scene

KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
SIZE = (375, 1242)


def _layout(**kw):
    return _plan_layout(SIZE, KITTI_K, constraints=InputConstraints(), method="warp", **kw)


def _scaled_oracle(layout, seed: int = 0):
    """(image z-depth, exact patch depths, patch depths times a random factor in [0.85, 1.15], the factors)."""
    image, z_true = render_scene(SIZE, KITTI_K)
    exact = DistanceOracle()(extract_patches(image, layout), layout.K_patches())
    factors = np.random.default_rng(seed).uniform(0.85, 1.15, len(layout))
    return z_true, exact, exact * torch.as_tensor(factors, dtype=torch.float32).view(-1, 1, 1), factors


def _relative(merged, z_true, remove_global: bool) -> np.ndarray:
    valid = merged.valid.numpy()
    ratio = merged.depth.numpy()[valid] / z_true.numpy()[valid]
    if remove_global:
        ratio = ratio / np.median(ratio)
    return np.abs(ratio - 1)


@pytest.mark.parametrize("layout_kw", [dict(), dict(patch_size=(300, 300), num_patches=9),
                                       dict(rows=2, patch_size=(160, 240))], ids=["default", "9x300", "2rows"])
def test_overlap_alignment_recovers_the_truth_up_to_one_factor(layout_kw):
    layout = _layout(**layout_kw)
    z_true, exact, scaled, factors = _scaled_oracle(layout)
    plain = merge_patches(scaled, layout)
    aligned = merge_patches(scaled, layout, align="overlap")
    assert np.median(_relative(plain, z_true, True)) > 1e-2  # the injected error shows without alignment
    assert np.median(_relative(aligned, z_true, True)) < 1e-3
    found = aligned.patch_scales.scales * factors  # aligned depth = exact * factor * scale: constant if recovered
    assert np.abs(found / found.mean() - 1).max() < 1e-3
    assert (aligned.patch_scales.residuals < aligned.patch_scales.before).all()
    # the gauge: the valid-pixel weighted mean log-offset is 0, so the metric scale stays the patches' own
    counts = (scaled > 0).flatten(1).sum(1).double().numpy()
    assert abs(np.sum(counts * np.log(aligned.patch_scales.scales)) / counts.sum()) < 1e-9


def test_an_exact_anchor_fixes_the_global_factor():
    layout = _layout()
    z_true, _, scaled, _ = _scaled_oracle(layout, seed=1)
    anchor = z_true.clone()
    anchor[:, :100] = 0  # an anchor may have holes
    aligned = merge_patches(scaled, layout, align="anchor", anchor=anchor)
    assert np.median(_relative(aligned, z_true, False)) < 1e-3
    overlap_only = merge_patches(scaled, layout, align="overlap")
    assert np.median(_relative(overlap_only, z_true, False)) > 1e-3  # the mean gauge keeps the patches' average
    with pytest.raises(ValueError, match="anchor"):
        merge_patches(scaled, layout, align="anchor")


def test_a_dense_occluder_in_an_overlap_moves_the_scales_by_under_one_percent():
    layout = _layout()
    _, exact, scaled, factors = _scaled_oracle(layout, seed=2)
    clean = merge_patches(scaled, layout, align="overlap").patch_scales.scales
    occluded = scaled.clone()
    h, w = layout.patch_size
    occluded[0, : h // 2, int(0.75 * w):] *= 0.5  # something near patch 0's camera covers part of its overlap
    moved = merge_patches(occluded, layout, align="overlap").patch_scales.scales
    assert np.abs(moved / moved.mean() / (clean / clean.mean()) - 1).max() < 0.01


def test_no_overlap_and_an_all_invalid_patch_are_handled():
    crops = _plan_layout(SIZE, KITTI_K, constraints=InputConstraints(), method="crop", patch_size=(300, 300),
                         num_patches=2)
    image, _ = render_scene(SIZE, KITTI_K)
    depths = DistanceOracle()(extract_patches(image, crops), crops.K_patches())
    aligned = merge_patches(depths * 1.1, crops, align="overlap")
    assert np.allclose(aligned.patch_scales.scales, 1.0) and len(aligned.patch_scales.pairs) == 0
    layout = _layout()
    _, _, scaled, _ = _scaled_oracle(layout, seed=3)
    scaled[1] = 0
    out = merge_patches(scaled, layout, align="overlap")
    assert out.patch_scales.scales[1] == 1.0 and torch.isfinite(out.depth).all()


def test_the_solve_on_a_chain_with_known_offsets():
    """Three patches in a chain with log-ratio samples of known offsets and one outlier-laden pair."""
    g = torch.Generator().manual_seed(0)
    truth = np.array([0.05, -0.02, 0.08])
    r01 = torch.full((200,), truth[0] - truth[1], dtype=torch.float64) + 1e-4 * torch.randn(200, generator=g,
                                                                                           dtype=torch.float64)
    r12 = torch.full((200,), truth[1] - truth[2], dtype=torch.float64)
    r12[:40] += 0.7  # an occluding edge: a fifth of the samples far off
    s, after, before = solve_patch_scales(3, [(0, 1), (1, 2)], [r01, r12], np.array([1.0, 1.0, 1.0]))
    expected = truth - truth.mean()
    assert np.abs(s - expected).max() < 1e-3 and abs(s.mean()) < 1e-12
    assert after[1] < 1e-4 < before[1]


class ScaledOracle(torch.nn.Module):
    """The exact oracle with a per-patch scale error in [0.85, 1.15] drawn from each patch's content (a model whose
    metric scale wobbles with what it sees); inputs wider than ``exact_from`` (a full-image anchor) stay exact."""

    def __init__(self, exact_from: int = 10_000) -> None:
        super().__init__()
        self.oracle, self.exact_from = DistanceOracle(), exact_from

    def forward(self, images: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        depth = self.oracle(images, K)
        if images.shape[-1] >= self.exact_from:
            return depth
        code = (images.double().mean(dim=(1, 2, 3)) * 1e4) % 1.0
        return depth * (0.85 + 0.3 * code).float().view(-1, 1, 1)


def _wrapper_errors(camera, image, truth, align, **kw):
    pred = PatchWrapper(ScaledOracle(exact_from=kw.pop("exact_from", 10_000)), align=align, **kw).predict(image,
                                                                                                           camera)
    valid = pred.valid.numpy() & (truth.numpy() > 0)
    ratio = pred.depth.numpy()[valid] / truth.numpy()[valid]
    return pred, np.median(np.abs(ratio / np.median(ratio) - 1)), np.median(np.abs(ratio - 1))


def test_the_wrapper_aligns_pinhole_patches_and_anchors_them_on_the_full_image():
    from patchwrap.evals.metrics import seam_score
    from patchwrap.merging.geometry import dominant_patch

    image, z_true = render_scene(SIZE, KITTI_K)
    kw = dict(constraints=InputConstraints(), patch_size=(288, 448), focal=721.5377)
    plain, plain_rel, _ = _wrapper_errors(KITTI_K, image, z_true, "none", **kw)
    aligned, aligned_rel, _ = _wrapper_errors(KITTI_K, image, z_true, "overlap", **kw)
    anchored, _, anchored_abs = _wrapper_errors(KITTI_K, image, z_true, "anchor", exact_from=1000, **kw)
    assert plain_rel > 1e-2 and aligned_rel < 1e-3 and anchored_abs < 1e-3
    assert plain.patch_scales is None and len(aligned.patch_scales.scales) == len(aligned.layout)
    dominant = dominant_patch(plain.layout)
    none_seam = seam_score(plain.depth, plain.valid, dominant)
    aligned_seam = seam_score(aligned.depth, aligned.valid, dominant)
    assert none_seam > 3 and aligned_seam < 1.5, (none_seam, aligned_seam)


@pytest.mark.parametrize("camera", ["fisheye", "panorama"])
def test_the_wrapper_aligns_fisheye_and_panorama_patches(camera):
    from patchwrap.cameras import Equirectangular, Fisheye

    cam = (Fisheye(fx=150.0, fy=150.0, cx=255.5, cy=255.5, k1=0.02, width=512, height=512, max_angle=np.deg2rad(95))
           if camera == "fisheye" else Equirectangular(width=1024, height=512))
    image, truth = render_scene(cam.image_size, cam, "distance")
    kw = dict(constraints=InputConstraints(), patch_size=(160, 240))
    _, plain_rel, _ = _wrapper_errors(cam, image, truth, "none", **kw)
    _, aligned_rel, _ = _wrapper_errors(cam, image, truth, "overlap", **kw)
    _, _, anchored_abs = _wrapper_errors(cam, image, truth, "anchor", exact_from=241, **kw)
    assert plain_rel > 1e-2 and aligned_rel < 2e-3 and anchored_abs < 3e-3, (plain_rel, aligned_rel, anchored_abs)


def test_crop_patches_align_too():
    crops = _plan_layout(SIZE, KITTI_K, constraints=InputConstraints(), method="crop", patch_size=(375, 448),
                         num_patches=4)
    z_true, exact, scaled, factors = _scaled_oracle(crops, seed=4)
    aligned = merge_patches(scaled, crops, align="overlap")
    found = aligned.patch_scales.scales * factors
    assert np.abs(found / found.mean() - 1).max() < 1e-4  # crops see the same pixels: the ratios are exact
    assert np.median(_relative(aligned, z_true, True)) < 1e-4


def test_a_biased_anchor_sets_the_global_scale_without_pulling_patches_apart():
    layout = _layout()
    z_true, _, scaled, _ = _scaled_oracle(layout, seed=5)
    tilt = torch.linspace(0.8, 1.3, SIZE[1]).view(1, -1)  # a full-image pass that is 30% off across the frame
    overlap = merge_patches(scaled, layout, align="overlap").patch_scales
    anchored = merge_patches(scaled, layout, align="anchor", anchor=z_true * tilt).patch_scales
    relative = anchored.scales / overlap.scales
    assert np.abs(relative / relative[0] - 1).max() < 1e-9  # one factor for the whole connected layout
    assert abs(relative[0] - 1) > 1e-3  # and the anchor moved it
    n = len(layout)
    assert (anchored.pairs[-n:, 1] == n).all() and len(anchored.residuals) == len(anchored.before)
