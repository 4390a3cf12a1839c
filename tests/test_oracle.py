"""End to end: a camera-aware oracle on an analytic scene must give back the true image z-depth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from patchwrap import InputConstraints, PatchWrapper
from patchwrap.synthetic import DistanceOracle, demo_camera, render_scene

KITTI_SIZE = (375, 1242)
KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
WIDE_K = demo_camera(KITTI_SIZE, hfov_deg=110.0)

CASES = [
    # (name, K, wrapper kwargs)
    ("kitti-warp-default", KITTI_K, dict(method="warp")),
    ("kitti-crop-default", KITTI_K, dict(method="crop")),
    ("kitti-warp-300x450", KITTI_K, dict(patch_size=(300, 450))),
    ("kitti-warp-9x300", KITTI_K, dict(patch_size=(300, 300), num_patches=9)),
    ("kitti-crop-9x300", KITTI_K, dict(method="crop", patch_size=(300, 300), num_patches=9)),
    ("kitti-warp-f600", KITTI_K, dict(patch_size=(240, 360), focal=600.0)),
    ("kitti-warp-f900", KITTI_K, dict(patch_size=(352, 480), focal=900.0, num_patches=6)),
    ("kitti-warp-2rows", KITTI_K, dict(rows=2, patch_size=(160, 240))),
    ("kitti-warp-paper", KITTI_K, dict(patch_size=(300, 450), rotation="paper")),
    ("wide-warp-default", WIDE_K, dict(method="warp")),
    ("wide-crop-default", WIDE_K, dict(method="crop")),
    ("wide-warp-f500-n7", WIDE_K, dict(patch_size=(256, 384), focal=500.0, num_patches=7)),
    ("wide-warp-2rows", WIDE_K, dict(rows=2, patch_size=(150, 225))),
]


def relative_errors(wrapper: PatchWrapper, K: np.ndarray) -> tuple[np.ndarray, float]:
    image, z_true = render_scene(KITTI_SIZE, K)
    pred = wrapper.predict(image, K)
    valid = pred.valid.numpy()
    z = z_true.numpy()
    rel = np.abs(pred.depth.numpy()[valid] - z[valid]) / z[valid]
    return rel, float(valid.mean())


@pytest.mark.parametrize("name,K,kwargs", CASES, ids=[c[0] for c in CASES])
def test_oracle_recovers_image_depth(name, K, kwargs):
    rel, valid = relative_errors(PatchWrapper(DistanceOracle(), **kwargs), K)
    assert valid > 0.3
    assert np.median(rel) < 3e-3, f"{name}: median relative error {np.median(rel):.2e}"
    assert np.percentile(rel, 99) < 1.5e-2, f"{name}: p99 relative error {np.percentile(rel, 99):.2e}"


def test_missing_division_by_rz_is_caught():
    """The oracle scene is sensitive to the r_z step: on a side patch, the patch z' (what a merge
    without the division would report) is >10% away from the image z-depth the merge returns."""
    image, z_true = render_scene(KITTI_SIZE, WIDE_K)
    pred = PatchWrapper(DistanceOracle(), patch_size=(256, 384), focal=500.0, num_patches=7).predict(image, WIDE_K)
    side = max(pred.layout.patches, key=lambda p: abs(p.center[0] - WIDE_K[0, 2]))
    x, y = int(round(side.center[0])), int(round(side.center[1]))
    r_z = (side.H @ np.array([x, y, 1.0]))[2]
    z = z_true.numpy()[y, x]
    assert abs(pred.depth.numpy()[y, x] - z) / z < 3e-3
    assert abs(pred.depth.numpy()[y, x] * r_z - z) / z > 0.1


def test_full_method_matches_truth():
    rel, valid = relative_errors(PatchWrapper(DistanceOracle(), method="full"), KITTI_K)
    assert valid == 1.0
    assert np.max(rel) < 1e-5


class CanonicalOracle(torch.nn.Module):
    """Answers depth in a canonical camera of focal 1000 (Metric3D-like): z' * 1000 / f_in."""

    canonical = 1000.0

    def __init__(self):
        super().__init__()
        self.calls = 0
        self.seen = []

    def forward(self, images, K):
        self.calls += 1
        self.seen.append((tuple(images.shape[-2:]), K[:, 0, 0].clone()))
        return DistanceOracle()(images, K) * self.canonical / K[:, 0, 0].view(-1, 1, 1)


@pytest.mark.parametrize("kwargs,wrapper_kwargs", [
    (dict(input_size=(308, 532)), dict(patch_size=(300, 450))),
    (dict(pixel_range=(200_000, 300_000), stride=14), dict(method="full")),
], ids=["fixed-input-size", "full-image-pixel-range"])
def test_resize_path_rescales_canonical_depth_once(kwargs, wrapper_kwargs):
    c = InputConstraints(canonical_focal=1000.0, camera_input=True, **kwargs)
    model = CanonicalOracle()
    wrapper = PatchWrapper(model, constraints=c, **wrapper_kwargs)
    image, z_true = render_scene(KITTI_SIZE, KITTI_K)
    pred = wrapper.predict(image, KITTI_K)
    (h_in, w_in), f_in = model.seen[0]
    assert (h_in, w_in) != pred.layout.patch_size, "the test must exercise a resize"
    assert not torch.allclose(f_in, torch.full_like(f_in, pred.layout.focal))
    v = pred.valid.numpy()
    z = z_true.numpy()
    rel = np.abs(pred.depth.numpy()[v] - z[v]) / z[v]
    # bilinear resizing of the distance image costs accuracy, a double or missing rescale costs >20%
    assert np.median(rel) < 1e-2, np.median(rel)


class TrainingFocalOracle(torch.nn.Module):
    """A camera-less model whose metric scale belongs to its training focal: it answers the z-depth
    the scene would have if its input had been taken at ``focal`` (the oracle's true z' times
    focal / f_in), like NeWCRFs or DPT do when shown another focal."""

    focal = 900.0

    def forward(self, images, K):
        return DistanceOracle()(images, K) * self.focal / K[:, 0, 0].view(-1, 1, 1)


@pytest.mark.parametrize("method", ["warp", "full"])
def test_render_focal_is_what_the_model_sees(method):
    c = InputConstraints(render_focal=TrainingFocalOracle.focal, stride=8)
    kwargs = dict(patch_size=(288, 432)) if method == "warp" else {}
    rel, valid = relative_errors(PatchWrapper(TrainingFocalOracle(), constraints=c, method=method, **kwargs), KITTI_K)
    # seen at 721.5 instead of 900 the depth would be 25% off; resampling costs well under 1%
    assert np.median(rel) < 5e-3, np.median(rel)
