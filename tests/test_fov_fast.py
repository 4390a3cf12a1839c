"""The field-of-view planner's fast routines against the slow references they replace (no timings here)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from reference.fov import dense_incidence, fov_coverage_reference, greedy_reference, project_to_patch, samples_reference

from patchwrap.cameras import OpenCV
from patchwrap.evals import world
from patchwrap.model.constraints import InputConstraints
from patchwrap.planning import fov as F
from patchwrap.planning.geometry import patch_border_points, patch_intrinsics, rotations_toward_rays
from patchwrap.planning.patch import PatchCamera

#: Exact scalings of the non-pinhole presets, small enough for tests.
SMALL = {"fisheye190": 0.25, "kitti360": 0.25, "panorama": 0.25}


def fresh(camera):
    """The same camera as a new object (no per-pixel geometry cached on it)."""
    return camera._replace()


def ego_mask(camera) -> np.ndarray:
    """A KITTI-360-like mask: the bottom fifth (the ego vehicle) and a notch on the left are invalid."""
    H, W = camera.image_size
    mask = np.ones((H, W), dtype=bool)
    mask[int(0.8 * H):] = False
    mask[int(0.4 * H):int(0.5 * H), : W // 6] = False
    return mask


def cameras() -> dict:
    out = {name: world.preset_source_camera(name).scaled(s) for name, s in SMALL.items()}
    out["kitti360_masked"] = out["kitti360"].with_mask(ego_mask(out["kitti360"]))
    out["opencv"] = OpenCV(width=320, height=240, fx=180.0, fy=182.0, cx=161.3, cy=118.7, k1=-0.2, k2=0.05,
                           p1=1e-3, p2=-5e-4)
    return out


CAMERAS = cameras()


def admissible_reference(camera, mask, R, K_patch, size, padding) -> np.ndarray:
    """``fov._admissible`` with its source rays by one einsum (as it was written before)."""
    h, w = size
    gy = (np.arange(F._ADMIT) + 0.5) / F._ADMIT * h - 0.5
    gx = (np.arange(F._ADMIT) + 0.5) / F._ADMIT * w - 0.5
    X, Y = np.meshgrid(gx, gy)
    pts = np.stack([X.ravel(), Y.ravel()], 1)
    if padding <= 0:
        pts = np.concatenate([pts, patch_border_points(size, 12)])
    r = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ np.linalg.inv(K_patch).T
    inside = F._sees(camera, mask, np.einsum("mji,pj->mpi", R, r))
    if padding <= 0:
        return inside.all(axis=1)
    return 1.0 - inside[:, : F._ADMIT * F._ADMIT].mean(axis=1) <= padding + 1e-9


def setup(camera, index: int = -1):
    """(mask, samples, tiles, patch rotations (M, 3, 3), K', size) of the planner's ``index``-th default shape."""
    mask = F._planning_mask(camera)
    samples = F._samples(camera, mask, solid=None)
    tiles = F._tiles(samples, max(2, round(F._TILE_ANGLE * camera.focal_per_radian / samples.step)))
    d = F.candidate_directions(camera, mask)
    Rs = rotations_toward_rays(d, F.DEFAULT_DOWN, np.arctan2(d[:, 0], d[:, 2]))
    size, f = F._shapes(camera, InputConstraints(), camera.focal_per_radian, None, None, True)[index]
    return mask, samples, tiles, Rs, patch_intrinsics(size, f), size


@pytest.mark.parametrize("name", list(CAMERAS))
def test_planning_mask_is_the_valid_mask(name):
    camera = CAMERAS[name]
    assert np.array_equal(F._planning_mask(fresh(camera)), fresh(camera).valid_mask())


@pytest.mark.parametrize("name", ["fisheye190", "kitti360", "panorama"])
def test_planning_mask_is_the_valid_mask_at_full_size(name):
    camera = world.preset_source_camera(name)
    assert np.array_equal(F._planning_mask(fresh(camera)), fresh(camera).valid_mask())


def test_planning_mask_of_a_narrow_image_circle():
    camera = CAMERAS["fisheye190"].with_max_angle(math.radians(40.0))
    assert np.array_equal(F._planning_mask(fresh(camera)), fresh(camera).valid_mask())


@pytest.mark.parametrize("name", list(CAMERAS))
@pytest.mark.parametrize("count", [F._SAMPLES, F._COVERAGE_SAMPLES])
def test_samples_against_the_reference(name, count):
    camera = CAMERAS[name]
    mask = camera.valid_mask()
    ref = samples_reference(camera, mask, count)
    for solid in (None, "grid", "exact"):
        s = F._samples(camera, mask, count, solid=solid)
        assert np.array_equal(s.rays, ref.rays) and np.array_equal(s.grid, ref.grid) and s.step == ref.step
    assert np.array_equal(F._samples(camera, mask, count, solid="exact").solid_angle, ref.solid_angle)
    grid = F._samples(camera, mask, count, solid="grid").solid_angle
    assert np.all(grid > 0)
    np.testing.assert_allclose(grid.sum(), ref.solid_angle.sum(), rtol=2e-3)
    # the grid's derivative differs from the half-pixel one by the curvature at the step's scale only
    assert np.median(np.abs(grid / ref.solid_angle - 1)) < 1e-3


@pytest.mark.parametrize("name", list(CAMERAS))
def test_admissible_against_the_reference(name):
    camera = CAMERAS[name]
    mask, _, _, Rs, K, size = setup(camera)
    for padding in (0.0, 0.1, 0.25):
        assert np.array_equal(F._admissible(camera, mask, Rs, K, size, padding),
                              admissible_reference(camera, mask, Rs, K, size, padding))


@pytest.mark.parametrize("name,index", [(name, -1) for name in CAMERAS] + [("kitti360_masked", 0), ("opencv", 0)])
def test_inside_against_the_dense_product(name, index):
    camera = CAMERAS[name]
    mask, samples, tiles, Rs, K, size = setup(camera, index)
    inside = F._inside(Rs, K, size, samples, tiles)
    dense = project_to_patch(Rs, K, size, samples.rays)
    assert np.array_equal(dense_incidence(inside), dense)
    assert np.array_equal(inside.counts(), dense.sum(axis=1))
    for side in (1, 3, 8):  # any tiling
        assert np.array_equal(dense_incidence(F._inside(Rs, K, size, samples, F._tiles(samples, side))), dense)


@pytest.mark.parametrize("name", list(CAMERAS))
@pytest.mark.parametrize("target,count", [(0.995, None), (0.9, None), (0.995, 4), (0.995, 1)])
def test_greedy_against_the_reference(name, target, count):
    camera = CAMERAS[name]
    mask, samples, tiles, Rs, K, size = setup(camera)
    ok = F._admissible(camera, mask, Rs, K, size, 0.25)
    inside = F._inside(Rs[ok], K, size, samples, tiles)
    dense = dense_incidence(inside)
    assert F._greedy(inside, target, count) == greedy_reference(dense, np.ones(dense.shape[1]), target, count)


@pytest.mark.parametrize("name", list(CAMERAS))
def test_coverage_against_the_reference(name):
    camera = CAMERAS[name]
    layout = F.plan_fov_layout(fresh(camera))
    mask = camera.valid_mask()
    cov, solid = F.fov_coverage(camera, layout.patches, mask)
    ref_cov, ref_solid = fov_coverage_reference(camera, layout.patches, mask)
    assert cov == ref_cov
    assert abs(solid - ref_solid) < 1e-4  # 0.01 percentage point: the grid's solid angles
    assert (cov, solid) == (layout.coverage, layout.solid_angle_coverage)


def plan_reference(camera, constraints: InputConstraints, padding: float = F.DEFAULT_FOV_PADDING,
                   num_patches=None) -> tuple[tuple[int, int], np.ndarray]:
    """(size, rotations) of the planner as it was: every shape in order, dense inside-sets, weighted greedy."""
    c = constraints
    f = float(c.render_focal if c.render_focal is not None else camera.focal_per_radian)
    mask = camera.valid_mask()
    samples = samples_reference(camera, mask)
    d = F.candidate_directions(camera, mask)
    Rs = rotations_toward_rays(d, F.DEFAULT_DOWN, np.arctan2(d[:, 0], d[:, 2]))
    best = None
    for size, fs in F._shapes(camera, c, f, None, None, c.render_focal is None):
        K = patch_intrinsics(size, fs)
        ok = admissible_reference(camera, mask, Rs, K, size, padding)
        if not ok.any():
            continue
        inside = project_to_patch(Rs[ok], K, size, samples.rays)
        picks, share = greedy_reference(inside, np.ones(len(samples.rays)), F.DEFAULT_FOV_TARGET, num_patches)
        reached = min(share, F.DEFAULT_FOV_TARGET) >= F.DEFAULT_FOV_TARGET - 1e-9
        key = (not reached, 0.0 if reached else -share, -size[0], len(picks))
        if best is None or key < best[0]:
            best = (key, size, Rs[ok][picks])
    return best[1], best[2]


VARIANTS = [{"padding": 0.0}, {"num_patches": 3},
            {"constraints": InputConstraints(stride=14, aspect_range=(0.5, 2.5), pixel_range=(20000, 60000))}]


@pytest.mark.parametrize("name,kw", [(name, {}) for name in CAMERAS]
                         + [(name, kw) for name in ("kitti360_masked", "opencv") for kw in VARIANTS])
def test_plan_against_the_reference_planner(name, kw):
    """Shapes tried tallest first (stopping once one reaches the target) choose what trying them all did."""
    camera = CAMERAS[name]
    c = kw.get("constraints", InputConstraints())
    padding = kw.get("padding", F.DEFAULT_FOV_PADDING)
    try:
        size, Rs = plan_reference(camera, c, padding, kw.get("num_patches"))
    except TypeError:  # no admissible shape
        with pytest.raises(ValueError):
            F.plan_fov_layout(fresh(camera), **kw)
        return
    layout = F.plan_fov_layout(fresh(camera), **kw)
    assert all(p.size == size for p in layout.patches)
    assert np.array_equal(np.stack([p.R for p in layout.patches]), Rs)
    cov, _ = fov_coverage_reference(camera, layout.patches, camera.valid_mask())
    assert layout.coverage == cov


def test_plans_are_deterministic():
    camera = CAMERAS["kitti360_masked"]
    a, b = F.plan_fov_layout(fresh(camera)), F.plan_fov_layout(fresh(camera))
    assert [p.R.tobytes() for p in a.patches] == [p.R.tobytes() for p in b.patches]
    assert (a.coverage, a.solid_angle_coverage) == (b.coverage, b.solid_angle_coverage)


def test_inside_block_of_one_ray_is_the_products_row():
    camera = CAMERAS["fisheye190"]
    _, samples, _, Rs, K, size = setup(camera)
    rays32 = samples.rays[:5].astype(np.float32)
    many = F._inside_block(rays32, Rs, K, size)
    for i in range(5):
        assert np.array_equal(F._inside_block(rays32[i : i + 1], Rs, K, size)[0], many[i])
    patches = [PatchCamera((0.0, 0.0), size, K, R, None) for R in Rs[:3]]
    assert F.fov_coverage(camera, patches)[0] == fov_coverage_reference(camera, patches, camera.valid_mask())[0]
