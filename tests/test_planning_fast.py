"""The planner's closed-form footprints against the rasterising references they replace (no timings here)."""

from __future__ import annotations

import numpy as np
import pytest
from reference.pinhole import (
    column_spans,
    coverage_fast,
    coverage_reference,
    grid_points,
    row_centers,
    seen_reference,
    solve_interval,
    spans_reference,
    union_counts,
    union_mask,
)

from patchwrap import coverage_mask, plan_layout
from patchwrap.planning import coverage as C
from patchwrap.planning import footprints as FP
from patchwrap.planning import intervals as I
from patchwrap.planning import pinhole as P
from patchwrap.planning.footprints import footprint_points, pair_union_mask, union_sizes
from patchwrap.planning.geometry import patch_corners
from patchwrap.planning.patch import inside_patch

KITTI_SIZE = (375, 1242)
KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])


def random_camera(rng: np.random.Generator) -> tuple[tuple[int, int], np.ndarray]:
    H, W = int(rng.integers(240, 900)), int(rng.integers(320, 1700))
    f = float(rng.uniform(0.4, 1.3)) * W
    K = np.array([[f * rng.uniform(0.98, 1.02), rng.uniform(-0.5, 0.5), rng.uniform(0.4, 0.6) * W],
                  [0.0, f, rng.uniform(0.35, 0.65) * H], [0.0, 0.0, 1.0]])
    return (H, W), K


def random_shape(rng: np.random.Generator, size: tuple[int, int], K: np.ndarray, method: str = "warp",
                 rotation: str = "upright") -> FP.PatchShape:
    h = int(rng.uniform(0.3, 0.95) * size[0])
    w = int(h * rng.uniform(1.0, 2.0))
    return FP.PatchShape(method, (h, w), float(K[1, 1]) * float(rng.uniform(0.7, 1.2)), rotation)


@pytest.mark.parametrize("rotation", ["upright", "paper"])
def test_closed_form_footprints_equal_the_homography(rotation):
    rng = np.random.default_rng(0)
    for _ in range(10):
        size, K = random_camera(rng)
        shape = random_shape(rng, size, K, rotation=rotation)
        centers = rng.uniform([0, 0], [size[1], size[0]], (40, 2))
        xy, z = FP.map_points(FP.patch_to_image(K, centers, shape),
                       np.concatenate([patch_corners(shape.size), np.ones((4, 1))], 1))
        x, y, zz = footprint_points(K, centers, patch_corners(shape.size)[None], np.full(40, shape.focal),
                                    np.tile(np.asarray(shape.size, float), (40, 1)), "warp", rotation)
        front = z > 1e-3
        assert np.array_equal(front, zz > 1e-3)
        assert np.allclose(x[front], xy[..., 0][front], atol=1e-7)
        assert np.allclose(y[front], xy[..., 1][front], atol=1e-7)


@pytest.mark.parametrize("method,rotation,padding", [("warp", "upright", 0.0), ("warp", "upright", 0.1),
                                                     ("warp", "paper", 0.0), ("crop", "upright", 0.25)])
def test_batched_intervals_equal_the_sampling_reference(method, rotation, padding):
    """Every admissible range of centres, along rows and columns, is bitwise the reference's."""
    rng = np.random.default_rng(1)
    for _ in range(6):
        size, K = random_camera(rng)
        shapes = [random_shape(rng, size, K, method, rotation) for _ in range(5)]
        queries = [(sh, along, float(rng.uniform(0, size[0] if along == "x" else size[1])))
                   for sh in shapes for along in ("x", "y")]
        fast = I._solve_intervals(K, size, padding, queries)
        slow = [solve_interval(K, size, sh, padding, along=along, at=at) for sh, along, at in queries]
        assert fast == slow


def test_admissible_ranges_match_a_dense_brute_force_check():
    rng = np.random.default_rng(2)
    for _ in range(5):
        size, K = random_camera(rng)
        shape = random_shape(rng, size, K)
        y = (size[0] - 1) / 2
        iv = I._solve_intervals(K, size, 0.0, [(shape, "x", y)])[0]
        xs = np.linspace(-0.5, size[1] - 0.5, 4001)
        ok = I._admissible(K, size, np.stack([xs, np.full_like(xs, y)], 1), shape, 0.0)
        if iv is None:
            assert not ok.any()
            continue
        inside = (xs >= iv[0] + 0.01) & (xs <= iv[1] - 0.01)
        outside = (xs < iv[0] - 0.01) | (xs > iv[1] + 0.01)
        assert ok[inside].all() and not ok[outside].any()


@pytest.mark.parametrize("method", ["warp", "crop"])
def test_counted_coverage_equals_the_rasterised_count(method):
    rng = np.random.default_rng(3)
    for _ in range(8):
        size, K = random_camera(rng)
        shape = random_shape(rng, size, K, method)
        n = int(rng.integers(1, 6))
        centers = np.stack([rng.uniform(0.2, 0.8, n) * size[1], rng.uniform(0.3, 0.7, n) * size[0]], 1)
        for step in (1, 3, 7):
            grid = grid_points(size, step)
            assert coverage_fast(K, size, step, shape, centers) == coverage_reference(K, shape, centers, grid)
        rows, cols = len(range(0, size[0], 2)), len(range(0, size[1], 2))
        assert np.array_equal(C.seen_map(K, size, 2, shape, centers),
                              seen_reference(K, shape, centers, grid_points(size, 2)).reshape(rows, cols))


def test_column_spans_are_within_a_pixel_of_the_rasterised_columns():
    rng = np.random.default_rng(4)
    for _ in range(5):
        size, K = random_camera(rng)
        shape = random_shape(rng, size, K)
        centers = rng.uniform([0.3 * size[1], 0.4 * size[0]], [0.7 * size[1], 0.6 * size[0]], (3, 2))
        M = FP.patch_to_image(K, centers, shape)
        xy, _ = FP.map_points(M, np.concatenate([patch_corners(shape.size), np.ones((4, 1))], 1))
        lo, hi, _, _ = column_spans(xy, np.arange(size[1], dtype=float), 1, size[0])
        H = np.linalg.inv(M)
        grid = grid_points(size, 1)
        for k in range(3):
            seen = inside_patch(grid @ H[k].T, shape.size).reshape(size)
            assert np.abs(np.maximum(hi[k] - lo[k] + 1, 0) - seen.sum(axis=0)).max() <= 1


def test_batched_rows_of_centres_equal_the_reference():
    rng = np.random.default_rng(5)
    for _ in range(5):
        size, K = random_camera(rng)
        items = []
        for _ in range(4):
            shape = random_shape(rng, size, K)
            y = float(rng.uniform(0.4, 0.6) * size[0])
            iv = solve_interval(K, size, shape, 0.0, along="x", at=y)
            if iv is not None:
                items.append((shape, iv, y))
        fast = P._row_centers_many(K, items, None)
        for (shape, iv, y), got in zip(items, fast):
            assert np.array_equal(got, row_centers(K, shape, iv, y, None))


@pytest.mark.parametrize("rows", [1, 2])
def test_plan_coverage_is_the_rasterised_coverage(rows):
    layout = plan_layout(KITTI_SIZE, KITTI_K, rows=rows)
    assert layout.coverage == float(coverage_mask(layout).mean())
    assert C.layout_coverage(layout, 3) == float(coverage_mask(layout, 3).mean())


def test_root_searched_interval_ends_equal_the_refinement_scans():
    """Ends found by the root search (where it does not fall back) are bitwise the three scans' ends."""
    rng = np.random.default_rng(6)
    checked = 0
    for _ in range(6):
        size, K = random_camera(rng)
        shapes = [random_shape(rng, size, K, rotation=rot) for rot in ("upright", "paper") for _ in range(3)]
        along = np.array([k % 2 == 0 for k in range(len(shapes))])
        at = np.array([float(rng.uniform(0.3, 0.7) * (size[0] if a else size[1])) for a in along])
        extent = np.where(along, size[1], size[0])
        s = np.array([np.linspace(-0.5, e - 0.5, I._ROW_SAMPLES) for e in extent])
        ok = I._lines_admissible(K, size, shapes, I._line_centers(along, at, s), 0.0)
        keep = [i for i in range(len(shapes)) if ok[i].any() and not ok[i].all()]
        if not keep:
            continue
        ends = []
        for i in keep:
            lo_in, lo_out, hi_in, hi_out = I._chosen_run(s[i], ok[i], (extent[i] - 1) / 2)
            ends.append([[lo_in, lo_out], [hi_in, hi_out]])
        sub = [shapes[i] for i in keep]
        got, failed = I._refined_ends(K, size, sub, along[keep], at[keep], np.array(ends))
        ref = I._scanned_ends(K, size, sub, along[keep], at[keep], np.array(ends), 0.0)
        assert np.array_equal(got[~failed], ref[~failed])
        checked += int((~failed).sum())
    assert checked > 0


@pytest.mark.parametrize("step", [1, 3, 7])
def test_column_pair_spans_equal_the_rasterised_spans(step):
    rng = np.random.default_rng(7)
    for _ in range(4):
        size, K = random_camera(rng)
        shape = random_shape(rng, size, K)
        centers = np.stack([rng.uniform(0.2, 0.8, 4) * size[1], rng.uniform(0.3, 0.7, 4) * size[0]], 1)
        M = FP.patch_to_image(K, centers, shape)
        xy, _ = FP.map_points(M, np.concatenate([patch_corners(shape.size), np.ones((4, 1))], 1))
        Hs = np.linalg.inv(M)
        sizes = np.tile(np.asarray(shape.size, float), (4, 1))
        p, c, lo, hi = C._spans(size, step, xy, Hs.__getitem__, sizes)
        ref_lo, ref_hi = spans_reference(size, step, Hs, sizes)
        dense_lo, dense_hi = np.full_like(ref_lo, len(range(0, size[0], step))), np.full_like(ref_hi, -1)
        dense_lo[p, c], dense_hi[p, c] = lo, hi
        assert np.array_equal(dense_hi, ref_hi)
        assert np.array_equal(np.where(dense_hi >= dense_lo, dense_lo, 0), np.where(ref_hi >= ref_lo, ref_lo, 0))


def test_bit_mask_unions_equal_the_sorted_unions():
    rng = np.random.default_rng(8)
    for rows in (5, 64, 65, 200):
        lo = rng.integers(-1, rows, (6, 30))
        hi = np.minimum(lo + rng.integers(-3, rows // 2 + 2, (6, 30)), rows - 1)
        lo = np.maximum(lo, 0)
        key = np.broadcast_to(np.arange(30), (6, 30)).ravel()
        assert np.array_equal(union_sizes(key, lo.ravel(), hi.ravel(), 30, rows), union_counts(lo, hi))
        c = key
        assert np.array_equal(pair_union_mask(c, lo.ravel(), hi.ravel(), rows, 30), union_mask(lo, hi, rows))


def test_grouped_linspaces_equal_numpy():
    rng = np.random.default_rng(9)
    lo, hi = rng.uniform(-10, 500, 40), rng.uniform(-10, 1500, 40)
    hi[:3] = lo[:3]
    n = rng.integers(2, 20, 40)
    got = P._linspaces(lo, hi, n)
    assert np.array_equal(got, np.concatenate([np.linspace(a, b, k) for a, b, k in zip(lo, hi, n)]))
