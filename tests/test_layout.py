"""The layout planner: admissibility, coverage, holes, constraints, errors."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from patchwrap import InputConstraints, coverage_mask, plan_layout
from patchwrap.planning.coverage import enclosed_holes
from patchwrap.synthetic import demo_camera

KITTI_SIZE = (375, 1242)
KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])


def column_gaps(seen: np.ndarray) -> int:
    """Invalid pixels lying between two valid pixels of the same column."""
    gaps = 0
    for col in seen.T:
        idx = np.flatnonzero(col)
        if len(idx):
            gaps += idx[-1] - idx[0] + 1 - len(idx)
    return int(gaps)


def row_gaps(seen: np.ndarray, y: int) -> int:
    idx = np.flatnonzero(seen[y])
    return int(idx[-1] - idx[0] + 1 - len(idx)) if len(idx) else 0


def footprints_inside(layout, tol=1e-6) -> bool:
    H, W = layout.image_size
    for p in layout.patches:
        c = p.footprint()
        if not (np.all(c[:, 0] >= -0.5 - tol) and np.all(c[:, 0] <= W - 0.5 + tol)
                and np.all(c[:, 1] >= -0.5 - tol) and np.all(c[:, 1] <= H - 0.5 + tol)):
            return False
    return True


def test_default_kitti_layout_covers_at_least_the_papers_layout():
    paper = plan_layout(KITTI_SIZE, KITTI_K, patch_size=(288, 498), focal=720.0)
    default = plan_layout(KITTI_SIZE, KITTI_K)
    assert 0.83 < paper.coverage < 0.86  # DESIGN.md measured 84%
    assert default.coverage >= paper.coverage
    assert footprints_inside(default)
    # the coverage the layout reports is the fraction of pixels some patch sees
    assert default.coverage == pytest.approx(coverage_mask(default).mean())


@pytest.mark.parametrize("size,expected", [((352, 544), 0.60), ((300, 450), 0.85)])
def test_coverage_of_fixed_sizes_matches_design_measurements(size, expected):
    layout = plan_layout(KITTI_SIZE, KITTI_K, patch_size=size)
    assert layout.coverage == pytest.approx(expected, abs=0.015)


def test_centres_uniform_between_extreme_admissible_centres():
    layout = plan_layout(KITTI_SIZE, KITTI_K, patch_size=(300, 450), num_patches=5)
    xs = np.array([p.center[0] for p in layout.patches])
    assert np.allclose(np.diff(xs), np.diff(xs)[0], atol=1e-6)
    assert len({p.center[1] for p in layout.patches}) == 1
    assert footprints_inside(layout)
    # moving the extreme patches outward by a pixel leaves the image: they are the extreme ones
    from patchwrap import make_patch
    y = layout.patches[0].center[1]
    left = make_patch(KITTI_K, (xs[0] - 1.0, y), (300, 450))
    right = make_patch(KITTI_K, (xs[-1] + 1.0, y), (300, 450))
    from patchwrap.planning.patch import PatchLayout
    assert not footprints_inside(PatchLayout(KITTI_SIZE, KITTI_K, (left,), "warp"))
    assert not footprints_inside(PatchLayout(KITTI_SIZE, KITTI_K, (right,), "warp"))


def test_n_is_the_smallest_count_whose_footprints_overlap():
    layout = plan_layout(KITTI_SIZE, KITTI_K, patch_size=(300, 450))
    n = len(layout)
    seen = coverage_mask(layout)
    y = int(round(layout.patches[0].center[1]))
    assert row_gaps(seen, y) == 0
    fewer = plan_layout(KITTI_SIZE, KITTI_K, patch_size=(300, 450), num_patches=n - 1)
    assert row_gaps(coverage_mask(fewer), y) > 0


GRID = [
    (KITTI_SIZE, KITTI_K, dict()),
    (KITTI_SIZE, KITTI_K, dict(patch_size=(300, 450))),
    (KITTI_SIZE, KITTI_K, dict(patch_size=(256, 256), num_patches=6)),
    (KITTI_SIZE, KITTI_K, dict(patch_size=(200, 300), focal=500.0)),
    (KITTI_SIZE, KITTI_K, dict(patch_size=(352, 480), focal=900.0, num_patches=4)),
    (KITTI_SIZE, KITTI_K, dict(method="crop", patch_size=(300, 300))),
    (KITTI_SIZE, KITTI_K, dict(rows=2, patch_size=(160, 240))),
    ((900, 1600), demo_camera((900, 1600), 89.0), dict()),
    ((900, 1600), demo_camera((900, 1600), 89.0), dict(patch_size=(512, 768), focal=700.0)),
    ((480, 640), demo_camera((480, 640), 62.0), dict(patch_size=(320, 480))),
    (KITTI_SIZE, demo_camera(KITTI_SIZE, 110.0), dict()),
    (KITTI_SIZE, demo_camera(KITTI_SIZE, 110.0), dict(patch_size=(256, 384), focal=500.0, num_patches=7)),
]


@pytest.mark.parametrize("size,K,kwargs", GRID, ids=[f"{s[0]}x{s[1]}-{k}" for s, _, k in GRID])
def test_valid_region_has_no_holes(size, K, kwargs):
    """No enclosed hole and no gap inside a column.

    Rows are not gap-free in general: side patches' keystone footprints reach higher than their
    neighbours near the seams, so a row above the centre patch's top edge meets valid, invalid,
    valid pixels. That notch is open to the image border, never enclosed.
    """
    layout = plan_layout(size, K, **kwargs)
    seen = coverage_mask(layout)
    assert enclosed_holes(seen) == 0
    if layout.method == "crop" or kwargs.get("rows", 1) == 1:
        assert column_gaps(seen) == 0
    for y in sorted({int(round(p.center[1])) for p in layout.patches}):
        assert row_gaps(seen, y) == 0
    assert footprints_inside(layout)


def test_constraints_shape_the_planned_patches():
    c = InputConstraints(stride=14, aspect_range=(0.5, 2.5), pixel_range=(100_000, 180_000), camera_input=True)
    layout = plan_layout(KITTI_SIZE, KITTI_K, constraints=c)
    h, w = layout.patch_size
    assert h % 14 == 0 and w % 14 == 0
    assert 0.5 <= w / h <= 2.5
    assert 100_000 <= h * w <= 180_000
    assert footprints_inside(layout)


def test_render_focal_is_honoured():
    c = InputConstraints(stride=32, render_focal=715.0)
    layout = plan_layout(KITTI_SIZE, KITTI_K, constraints=c)
    assert layout.focal == 715.0
    assert layout.patch_size[0] % 32 == 0 and layout.patch_size[1] % 32 == 0


def test_crop_layout_keeps_image_focal_and_integer_offsets():
    layout = plan_layout(KITTI_SIZE, KITTI_K, method="crop", patch_size=(300, 300))
    for p in layout.patches:
        assert p.focal == KITTI_K[0, 0]
        x0, y0 = p.crop_offset
        assert isinstance(x0, int) and isinstance(y0, int)
        assert np.array_equal(p.R, np.eye(3))
        assert p.K[0, 2] == KITTI_K[0, 2] - x0 and p.K[1, 2] == KITTI_K[1, 2] - y0


def test_padding_lets_patches_leave_the_image_by_at_most_that_fraction():
    from reference.geometry import fraction_outside
    layout = plan_layout(KITTI_SIZE, KITTI_K, patch_size=(352, 544), padding=0.15)
    tight = plan_layout(KITTI_SIZE, KITTI_K, patch_size=(352, 544))
    assert layout.coverage > tight.coverage
    outside = [fraction_outside(p.H, p.size, KITTI_SIZE, samples=96) for p in layout.patches]
    assert max(outside) <= 0.15 + 0.02
    assert max(outside) > 0.05


def test_full_layout_is_the_whole_image():
    layout = plan_layout(KITTI_SIZE, KITTI_K, method="full")
    assert len(layout) == 1
    assert layout.patch_size == KITTI_SIZE
    assert layout.patches[0].crop_offset == (0, 0)
    assert layout.coverage == 1.0


def test_paper_rotation_layout():
    layout = plan_layout(KITTI_SIZE, KITTI_K, patch_size=(300, 450), rotation="paper")
    assert layout.rotation == "paper"
    assert footprints_inside(layout)


@pytest.mark.parametrize("kwargs,match", [
    (dict(patch_size=(380, 500)), "no admissible footprint"),
    (dict(patch_size=(300, 450), focal=400.0), "no admissible footprint"),
    (dict(method="crop", focal=700.0), "focal"),
    (dict(method="bogus"), "method"),
    (dict(rotation="sideways"), "rotation"),
    (dict(patch_size=(300, 0)), "patch_size"),
    (dict(num_patches=0), "num_patches"),
    (dict(padding=1.5), "padding"),
    (dict(rows=0), "rows"),
    (dict(method="full", patch_size=(300, 300)), "full"),
])
def test_bad_layout_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        plan_layout(KITTI_SIZE, KITTI_K, **kwargs)


def test_no_admissible_footprint_names_the_sizes():
    with pytest.raises(ValueError) as err:
        plan_layout(KITTI_SIZE, KITTI_K, patch_size=(380, 500))
    assert "380x500" in str(err.value) and "375x1242" in str(err.value)


def test_patch_taller_than_image_is_fine_when_focal_allows_it():
    """Refusal comes from the footprint, not from h > H: at f' = 2 f a 600-pixel patch fits."""
    layout = plan_layout(KITTI_SIZE, KITTI_K, patch_size=(600, 800), focal=2 * 721.5377)
    assert layout.patch_size == (600, 800)
    assert footprints_inside(layout)


def test_patch_size_breaking_constraints_is_refused():
    c = InputConstraints(stride=14)
    with pytest.raises(ValueError, match="stride 14"):
        plan_layout(KITTI_SIZE, KITTI_K, constraints=c, patch_size=(300, 450))


def test_vertical_fit_rule():
    """h / f' <= H / f is necessary: just above it no centre is admissible."""
    f = KITTI_K[1, 1]
    vfov = math.atan((KITTI_K[1, 2] + 0.5) / f) + math.atan((KITTI_SIZE[0] - 0.5 - KITTI_K[1, 2]) / f)
    h_max = 2 * f * math.tan(vfov / 2)
    with pytest.raises(ValueError):
        plan_layout(KITTI_SIZE, KITTI_K, patch_size=(int(h_max) + 2, 400))


def test_fixed_input_size_with_render_focal_plans_patches_of_that_size():
    """A camera-less model with a fixed input: only patches of exactly that size keep its focal."""
    c = InputConstraints(input_size=(288, 384), render_focal=700.0)
    layout = plan_layout(KITTI_SIZE, KITTI_K, constraints=c)
    assert layout.patch_size == (288, 384) and layout.focal == 700.0
    from patchwrap.model.model_input import plan_model_input
    assert plan_model_input(layout.patch_size, c).is_identity
    with pytest.raises(ValueError, match="exactly input_size"):
        plan_layout(KITTI_SIZE, KITTI_K, constraints=c, patch_size=(240, 320))


def test_admissible_agrees_with_the_footprint_and_the_outside_fraction_of_each_rolled_patch():
    from reference.geometry import fraction_outside

    from patchwrap.planning.intervals import admissible
    from patchwrap.planning.patch import make_patch

    rng = np.random.default_rng(0)
    centers = np.stack([rng.uniform(0, 1242, 300), rng.uniform(0, 375, 300)], 1)
    rolls = rng.uniform(-0.2, 0.2, 300)
    strict = admissible(KITTI_K, KITTI_SIZE, centers, (256, 384), roll=rolls)
    padded = admissible(KITTI_K, KITTI_SIZE, centers, (256, 384), roll=rolls, padding=0.15)
    assert 0 < strict.sum() < padded.sum() < 300
    for c, r, ok, ok_pad in zip(centers, rolls, strict, padded):
        p = make_patch(KITTI_K, tuple(c), (256, 384), roll=r)
        corners = p.footprint()
        inside = bool(np.all((corners >= -0.5 - 1e-6) & (corners <= np.array([1241.5, 374.5]) + 1e-6)))
        assert ok == inside
        outside = fraction_outside(p.H, (256, 384), KITTI_SIZE)
        if abs(outside - 0.15) > 0.03:  # the 12 x 12 test grid and the 48 x 48 estimate agree away from the limit
            assert ok_pad == (outside <= 0.15)
    with pytest.raises(ValueError, match="roll"):
        admissible(KITTI_K, KITTI_SIZE, centers[:2], (100, 100), method="crop", roll=[0.1, 0.0])
    with pytest.raises(ValueError, match="roll"):
        make_patch(KITTI_K, (600, 170), (100, 100), method="crop", roll=0.1)


def test_roll_turns_the_patch_about_its_optical_axis():
    from patchwrap.planning.patch import make_patch

    a = make_patch(KITTI_K, (900.0, 200.0), (200, 300))
    b = make_patch(KITTI_K, (900.0, 200.0), (200, 300), roll=0.3)
    d = np.linalg.inv(KITTI_K) @ np.array([900.0, 200.0, 1.0])
    for p in (a, b):
        r = p.R @ d
        assert np.allclose(r[:2] / r[2], 0, atol=1e-12) and np.isclose(np.linalg.det(p.R), 1)
    rel = b.R @ a.R.T
    assert np.isclose(math.atan2(rel[1, 0], rel[0, 0]), 0.3) and np.allclose(rel[2], [0, 0, 1])


def test_full_layout_says_what_the_model_saw():
    c = InputConstraints(stride=32, render_focal=370.0)
    text = plan_layout(KITTI_SIZE, KITTI_K, method="full", constraints=c).describe()
    assert text.startswith("full layout: 1 patch: the whole 375x1242 image, resized to 192x637 at f'=370.")
    assert "padded to 192x640 for the model" in text and "patches" not in text
    assert plan_layout(KITTI_SIZE, KITTI_K, method="full").describe() == (
        "full layout: 1 patch: the whole 375x1242 image at f'=721.5")


def test_describe_counts_patches_in_words():
    one = plan_layout(KITTI_SIZE, KITTI_K, patch_size=(288, 352), num_patches=1).describe()
    three = plan_layout(KITTI_SIZE, KITTI_K, patch_size=(288, 352), num_patches=3).describe()
    assert "1 patch of 288x352" in one and "3 patches of 288x352" in three


@pytest.mark.parametrize("method", ["warp", "crop", "full"])
def test_K_of_another_image_size_is_refused(method):
    with pytest.raises(ValueError, match=r"K does not match an image of 10 x 10 .*cx = 609\.6 lies outside \[-0\.5, "):
        plan_layout((10, 10), KITTI_K, method=method)


def test_unbounded_patches_get_the_default_pixel_bound_with_a_warning():
    size, K = (3000, 3000), np.array([[1500.0, 0, 1499.5], [0, 1500.0, 1499.5], [0, 0, 1]])
    with pytest.warns(UserWarning, match=r"at most 500,000 pixels .*max_patch_pixels=None") as record:
        layout = plan_layout(size, K)
    assert record[0].filename == __file__
    h, w = layout.patch_size
    assert h * w <= 500_000 and layout.coverage > 0.9
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        big = plan_layout(size, K, max_patch_pixels=None)
        assert math.prod(big.patch_size) > 2_000_000
        small = plan_layout(size, K, max_patch_pixels=100_000)
        assert math.prod(small.patch_size) <= 100_000
        budget = plan_layout(size, K, constraints=InputConstraints(stride=32, pixel_budget=300_000))
        assert math.prod(budget.patch_size) <= 300_000 and budget.coverage > 0.9
        plan_layout(KITTI_SIZE, KITTI_K)  # the default bound does not bind on KITTI: no warning


def test_max_patch_pixels_is_checked():
    with pytest.raises(ValueError, match="max_patch_pixels must be"):
        plan_layout(KITTI_SIZE, KITTI_K, max_patch_pixels=0)
