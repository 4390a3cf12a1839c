"""Per-patch scale alignment (patchwrap.align, merge_patches(align=...)) on the analytic oracle with a known
per-patch scale error: the truth comes back up to one global factor, and with an anchor, exactly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from patchwrap import InputConstraints, extract_patches
from patchwrap.align import solve_patch_scales
from patchwrap.layout import _plan_layout
from patchwrap.merge import merge_patches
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
