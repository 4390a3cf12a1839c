"""merge_patches (DESIGN.md "Merge" and "Depth between frames") against an independent float64 reference.

The reference below never calls patchwrap.merging.merge: for image pixel p, q = H p gives the continuous patch
coordinate u = (q_x, q_y) / q_z and r_z = q_z; the patch is reached iff r_z > 0 and u lies in
[-0.5, w - 0.5) x [-0.5, h - 0.5); its estimate is z'(nearest patch pixel) / r_z; the log-weight is
-((u_x - c'_x)^2 + (u_y - c'_y)^2) / (w + h) (+ log confidence), merged in the log domain in float64.
Pixels within 1e-3 pixel of a patch border (or, where patch maps vary, of a nearest-pixel boundary) are
left out of exact comparisons: there float32 and float64 may legitimately decide differently.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from patchwrap.merging.merge import MergedDepth, footprint_box, merge_patches
from patchwrap.planning.patch import PatchLayout, coverage_mask, make_patch
from patchwrap.planning.plan import plan_layout

# KITTI P_rect_02 of 2011_09_26 (the K of ../shared/data/kitti_raw), 375 x 1242
KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
KITTI_SIZE = (375, 1242)
AMBIGUOUS = 1e-3


# ---------------------------------------------------------------------------------------------
# independent reference


class _Coords:
    """Float64 patch coordinates of every image pixel for one patch."""

    def __init__(self, H: np.ndarray, image_size: tuple[int, int], size: tuple[int, int]):
        H_img, W_img = image_size
        h, w = size
        Y, X = np.mgrid[0:H_img, 0:W_img].astype(np.float64)
        qz = H[2, 0] * X + H[2, 1] * Y + H[2, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            self.u = (H[0, 0] * X + H[0, 1] * Y + H[0, 2]) / qz
            self.v = (H[1, 0] * X + H[1, 1] * Y + H[1, 2]) / qz
        self.r_z = qz
        u, v = self.u, self.v
        self.inside = (qz > 0) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
        edge = np.minimum.reduce([np.abs(u + 0.5), np.abs(u - (w - 0.5)), np.abs(v + 0.5), np.abs(v - (h - 0.5))])
        self.near_edge = (qz > 0) & (edge < AMBIGUOUS)

        def frac_near(a):
            f = np.mod(a + 0.5, 1.0)
            return (f < AMBIGUOUS) | (f > 1 - AMBIGUOUS)

        self.near_round = self.inside & (frac_near(u) | frac_near(v))
        self.iu = np.clip(np.floor(np.where(self.inside, u, 0) + 0.5), 0, w - 1).astype(np.int64)
        self.iv = np.clip(np.floor(np.where(self.inside, v, 0) + 0.5), 0, h - 1).astype(np.int64)


def _coords(layout: PatchLayout) -> list[_Coords]:
    return [_Coords(p.H, layout.image_size, layout.patch_size) for p in layout.patches]


def _gaussian_lw(u, v, h, w):
    return -((u - (w - 1) / 2) ** 2 + (v - (h - 1) / 2) ** 2) / (w + h)


class _Reference:
    """Float64 log-domain merge: mean, weighted std, count, valid; plus the per-patch estimates."""

    def __init__(self, layout, depths, coords, weight="gaussian", confidence=None):
        h, w = layout.patch_size
        depths = np.asarray(depths, np.float64)
        L, Z = [], []
        for i, c in enumerate(coords):
            zp = depths[i][c.iv, c.iu]
            if weight == "gaussian":
                lw = _gaussian_lw(c.u, c.v, h, w)
            elif weight == "uniform":
                lw = np.zeros_like(c.u)
            else:
                lw = np.asarray(weight(c.u, c.v, h, w), np.float64)
            ok = c.inside & (zp > 0)
            if confidence is not None:
                cf = np.asarray(confidence, np.float64)[i][c.iv, c.iu]
                ok &= cf > 0
                with np.errstate(divide="ignore"):
                    lw = lw + np.log(np.where(cf > 0, cf, 1.0))
            with np.errstate(invalid="ignore", divide="ignore"):
                L.append(np.where(ok, lw, -np.inf))
                Z.append(np.where(ok, zp / c.r_z, 0.0))
        self.lw = np.stack(L)
        self.z = np.stack(Z)
        self.count = np.isfinite(self.lw).sum(0)
        self.valid = self.count > 0
        m = np.where(self.valid, self.lw.max(0), 0.0)
        e = np.exp(self.lw - m)  # exp(-inf) = 0
        s0 = np.where(self.valid, e.sum(0), 1.0)
        self.e = e / s0
        self.mean = np.where(self.valid, (self.e * self.z).sum(0), 0.0)
        self.std = np.where(self.valid, np.sqrt((self.e * (self.z - self.mean) ** 2).sum(0)), 0.0)
        self.ambiguous = np.logical_or.reduce([c.near_edge for c in coords])
        self.ambiguous_round = self.ambiguous | np.logical_or.reduce([c.near_round for c in coords])


def _constant_depths(layout: PatchLayout, values) -> torch.Tensor:
    h, w = layout.patch_size
    return torch.tensor(values, dtype=torch.float32)[:, None, None].expand(len(layout), h, w).contiguous()


def _plane_oracle(layout: PatchLayout, z_plane: float = 10.0) -> np.ndarray:
    """z' of the fronto-parallel image plane z = z_plane seen by each patch camera, (N, h, w) float64.

    Patch pixel p' has ray r' = K'^-1 p' (r'_z = 1) in the patch frame, R^T r' in the image frame; the
    plane point on it is t R^T r' with t (R^T r')_z = z_plane, whose patch z-depth is t r'_z = t.
    """
    h, w = layout.patch_size
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float64)
    out = []
    for p in layout.patches:
        Kp = p.K
        rx, ry = (gx - Kp[0, 2]) / Kp[0, 0], (gy - Kp[1, 2]) / Kp[1, 1]
        dz = p.R[0, 2] * rx + p.R[1, 2] * ry + p.R[2, 2]  # (R^T r')_z
        with np.errstate(divide="ignore"):
            out.append(np.where(dz > 0, z_plane / dz, 0.0))
    return np.stack(out)


def _merge(depths, layout, **kw) -> MergedDepth:
    out = merge_patches(depths, layout, **kw)
    H_img, W_img = layout.image_size
    assert out.depth.shape == out.valid.shape == out.coverage.shape == out.spread.shape == (H_img, W_img)
    assert out.depth.dtype == torch.float32 and out.spread.dtype == torch.float32 and out.valid.dtype == torch.bool
    assert torch.isfinite(out.depth).all() and torch.isfinite(out.spread).all()
    assert torch.all(out.depth[~out.valid] == 0)
    assert torch.all(out.depth[out.valid] > 0)
    return out


_KITTI_LAYOUTS: dict = {}


def _kitti_layout(variant: str = "default") -> PatchLayout:
    if variant not in _KITTI_LAYOUTS:
        kw = {"default": {}, "focal": {"focal": 0.7 * KITTI_K[0, 0]}, "paper": {"rotation": "paper"}}[variant]
        _KITTI_LAYOUTS[variant] = plan_layout(KITTI_SIZE, KITTI_K, **kw)
    return _KITTI_LAYOUTS[variant]


def _wide_layout(size: tuple[int, int], overlap: float = 14.0) -> PatchLayout:
    """Two warp patches (f' = f) on the principal row whose footprints overlap only by a narrow strip
    between their far side edges (about ``overlap`` pixels wide on that row)."""
    h, w = size
    f = 1.7 * h
    H_img, W_img = int(1.3 * h), int(7.5 * h)
    K = np.array([[f, 0.0, (W_img - 1) / 2], [0.0, f, (H_img - 1) / 2], [0.0, 0.0, 1.0]])
    cx, cy = K[0, 2], K[1, 2]

    def inner_edge(s):  # image x of the right patch's u = -0.5 edge on its centre row
        p = make_patch(K, (cx + s, cy), size)
        q = np.linalg.inv(p.H) @ np.array([-0.5, (h - 1) / 2, 1.0])
        return q[0] / q[2]

    lo, hi = 0.0, 3.0 * w
    for _ in range(60):  # bisection: inner_edge grows with s
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if inner_edge(mid) < cx - overlap / 2 else (lo, mid)
    s = (lo + hi) / 2
    patches = (make_patch(K, (cx - s, cy), size), make_patch(K, (cx + s, cy), size))
    return PatchLayout((H_img, W_img), K, patches, "warp")


# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [(352, 704), (512, 1024)])
def test_far_edges_where_gaussian_underflows_merge_finite_and_exact(size):
    lay = _wide_layout(size)
    assert lay.patch_size == size
    coords = _coords(lay)
    a, b = 7.0, 23.0
    depths = _constant_depths(lay, [a, b])
    ref = _Reference(lay, depths.numpy(), coords)

    # the naive float32 merge sum(c z) / sum(c), computed here, is 0/0 where only far edges reach
    with np.errstate(invalid="ignore", divide="ignore"):
        lw32 = torch.from_numpy(ref.lw.astype(np.float32))  # -inf where the patch does not reach
        c32 = torch.exp(lw32)  # float32: exactly 0 below about -104
        z32 = torch.from_numpy(ref.z.astype(np.float32))
        naive = ((c32 * z32).sum(0) / c32.sum(0)).numpy()
    all_zero = ref.valid & (c32 == 0).all(0).numpy()
    ok = ~ref.ambiguous
    S1 = all_zero & (ref.count == 1) & ok
    S2 = all_zero & (ref.count == 2) & ok
    assert S1.sum() > 1000 and S2.sum() > 100, (S1.sum(), S2.sum())
    assert np.isnan(naive[S1]).all() and np.isnan(naive[S2]).all()
    # in S2 the two estimates genuinely mix (comparable weights, mean far from both)
    with np.errstate(invalid="ignore"):
        mixed = S2 & (np.abs(ref.lw[0] - ref.lw[1]) < math.log(10))
    assert mixed.sum() > 20
    assert np.all(np.abs(ref.mean[mixed] - ref.z[0][mixed]) > 0.05 * ref.mean[mixed])
    assert np.all(np.abs(ref.mean[mixed] - ref.z[1][mixed]) > 0.05 * ref.mean[mixed])

    out = _merge(depths, lay)
    got = out.depth.double().numpy()
    assert out.valid.numpy()[S1 | S2].all()
    # one patch: exactly that patch's value re-projected, z' / r_z
    only = np.where(np.isfinite(ref.lw[0]), a / coords[0].r_z, b / coords[1].r_z)
    np.testing.assert_allclose(got[S1], only[S1], rtol=1e-6)
    # two patches: the log-domain weighted mean
    np.testing.assert_allclose(got[S2], ref.mean[S2], rtol=2e-5)
    assert out.coverage.numpy()[S2].tolist() == [2] * int(S2.sum())
    # and everywhere else too
    np.testing.assert_array_equal(out.valid.numpy()[ok], ref.valid[ok])
    np.testing.assert_allclose(got[ok], ref.mean[ok], rtol=2e-5)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["float16", "bfloat16"])
def test_half_patch_depths_merge_in_float32(dtype):
    lay = _kitti_layout()
    z32 = torch.from_numpy(_plane_oracle(lay, 10.0).astype(np.float32))
    z32 = z32 * torch.linspace(0.5, 3.0, z32.shape[-1])  # depths 5-30 m, varying along the patch
    z16 = z32.to(dtype)
    m16 = _merge(z16, lay)
    m_up = _merge(z16.float(), lay)
    m32 = _merge(z32, lay)
    assert m16.depth.dtype == torch.float32 and m16.spread.dtype == torch.float32
    assert torch.equal(m16.valid, m_up.valid) and torch.equal(m16.valid, m32.valid)
    assert torch.equal(m16.coverage, m_up.coverage)
    # same as merging the upcast input in float32 ...
    np.testing.assert_allclose(m16.depth.numpy(), m_up.depth.numpy(), rtol=1e-6, atol=0)
    np.testing.assert_allclose(m16.spread.numpy(), m_up.spread.numpy(), rtol=1e-4, atol=1e-5)
    # ... and within the input's rounding (float16 2^-11, bfloat16 2^-8) of the float32 merge
    v = m32.valid
    rel = (m16.depth[v] / m32.depth[v] - 1).abs()
    assert float(rel.max()) <= {torch.float16: 2.0 ** -11, torch.bfloat16: 2.0 ** -8}[dtype] + 1e-6
    assert float(rel.max()) > 0  # the half input really was coarser


@pytest.mark.parametrize("variant", ["default", "focal", "paper"])
def test_reprojection_plane_oracle(variant):
    """Patch depths = the true z' of the plane z = 10 in each rotated patch camera: merged == 10."""
    lay = _kitti_layout(variant)
    assert len(lay) >= 3
    oracle = _plane_oracle(lay, 10.0)
    out = _merge(torch.from_numpy(oracle.astype(np.float32)), lay)
    coords = _coords(lay)
    inside_any = np.logical_or.reduce([c.inside for c in coords])
    amb = np.logical_or.reduce([c.near_edge for c in coords])
    valid = out.valid.numpy()
    np.testing.assert_array_equal(valid[~amb], inside_any[~amb])
    np.testing.assert_array_equal(valid, coverage_mask(lay) | (valid & amb))
    assert valid.mean() > 0.8
    rel = np.abs(out.depth.numpy()[valid] / 10.0 - 1.0)
    assert rel.max() < 2e-3, rel.max()

    # the same merge without the division by r_z (z = z'(nearest u)) is off by > 5% at the side patches
    for i in (0, len(lay) - 1):
        c = coords[i]
        sel = c.inside & ~amb
        alt = oracle[i][c.iv[sel], c.iu[sel]]
        assert np.median(np.abs(alt / 10.0 - 1.0)) > 0.05
    # and crop-style patch depths (z' = z = 10, no r_z anywhere) merge visibly wrong at the outer side
    wrong = _merge(torch.full(oracle.shape, 10.0), lay)
    side = coords[0].inside & ~amb & (coords[0].u < lay.patch_size[1] / 4)
    assert np.median(np.abs(wrong.depth.numpy()[side] / 10.0 - 1.0)) > 0.05


def _three_constant(lay):
    return _constant_depths(lay, [6.0, 15.0, 9.0][: len(lay)] + [12.0] * max(0, len(lay) - 3))


def test_uniform_and_callable_weights():
    lay = _kitti_layout()
    coords = _coords(lay)
    depths = _three_constant(lay)
    d = depths.numpy()

    ref_u = _Reference(lay, d, coords, "uniform")
    ok = ~ref_u.ambiguous & ref_u.valid
    two = ok & (ref_u.count == 2)
    assert two.sum() > 500
    out_u = _merge(depths, lay, weight="uniform")
    got_u = out_u.depth.double().numpy()
    np.testing.assert_allclose(got_u[ok], ref_u.mean[ok], rtol=1e-5)
    plain = np.where(np.isfinite(ref_u.lw), ref_u.z, 0).sum(0) / np.maximum(ref_u.count, 1)
    np.testing.assert_allclose(got_u[two], plain[two], rtol=1e-5)

    out_g = _merge(depths, lay)
    assert np.abs(out_g.depth.numpy()[two] / got_u[two] - 1).max() > 0.05  # the weight matters here

    def linear(u, v, h, w):
        return 0.02 * u - 0.01 * v

    ref_l = _Reference(lay, d, coords, linear)
    out_l = _merge(depths, lay, weight=linear)
    np.testing.assert_allclose(out_l.depth.double().numpy()[ok], ref_l.mean[ok], rtol=1e-5)
    assert np.abs(out_l.depth.numpy()[two] / got_u[two] - 1).max() > 0.05

    gauss = _merge(depths, lay, weight=_gaussian_lw)
    np.testing.assert_allclose(gauss.depth.numpy(), out_g.depth.numpy(), rtol=1e-6, atol=0)
    ref_g = _Reference(lay, d, coords, "gaussian")
    np.testing.assert_allclose(out_g.depth.double().numpy()[ok], ref_g.mean[ok], rtol=1e-5)

    # a callable can refuse pixels with -inf: the left half of every patch is then not merged
    def right_half(u, v, h, w):
        return torch.where(u < w / 2, torch.full_like(u, -math.inf), torch.zeros_like(u))

    out_r = _merge(depths, lay, weight=right_half)
    left_only = ok & np.logical_and.reduce([~c.inside | (c.u < lay.patch_size[1] / 2 - 1) for c in coords])
    assert left_only.sum() > 1000
    assert not out_r.valid.numpy()[left_only].any()


def test_confidence_multiplies_weights():
    lay = _kitti_layout()
    coords = _coords(lay)
    h, w = lay.patch_size
    depths = _three_constant(lay)
    d = depths.numpy()
    n = len(lay)

    # a patch with confidence 0 contributes nothing
    conf = torch.ones(n, h, w)
    conf[1] = 0
    for weight in ("uniform", "gaussian"):
        out = _merge(depths, lay, weight=weight, confidence=conf)
        ref = _Reference(lay, d, coords, weight, conf.numpy())
        ok = ~ref.ambiguous
        only1 = ok & coords[1].inside & ~coords[0].inside & ~coords[2].inside
        with01 = ok & coords[1].inside & coords[0].inside
        assert only1.sum() > 1000 and with01.sum() > 100
        assert not out.valid.numpy()[only1].any()
        np.testing.assert_allclose(out.depth.double().numpy()[with01], d[0, 0, 0] / coords[0].r_z[with01], rtol=1e-6)
        np.testing.assert_array_equal(out.valid.numpy()[ok], ref.valid[ok])
        np.testing.assert_allclose(out.depth.double().numpy()[ok], ref.mean[ok], rtol=1e-5)

    # confidence 2 on patch 0, a per-pixel map on patch 1 (read at the nearest patch pixel)
    conf = torch.ones(n, h, w)
    conf[0] = 2.0
    conf[1] = 1.0 + torch.arange(w, dtype=torch.float32) / w
    for weight in ("uniform", "gaussian"):
        out = _merge(depths, lay, weight=weight, confidence=conf)
        base = _merge(depths, lay, weight=weight)
        ref = _Reference(lay, d, coords, weight, conf.numpy())
        ok = ~ref.ambiguous_round & ref.valid
        np.testing.assert_allclose(out.depth.double().numpy()[ok], ref.mean[ok], rtol=1e-5)
        with np.errstate(invalid="ignore"):
            two = ok & (ref.count == 2) & (np.abs(ref.lw[0] - ref.lw[1]) < 1.0)
        assert two.sum() > 50
        assert np.abs(out.depth.numpy()[two] / base.depth.numpy()[two] - 1).max() > 0.01
    # uniform, where patches 0 and 1 overlap: exactly (2 z0 + c1 z1) / (2 + c1)
    out = _merge(depths, lay, weight="uniform", confidence=conf)
    sel = ~ref.ambiguous_round & coords[0].inside & coords[1].inside & ~coords[2].inside
    c1 = 1.0 + coords[1].iu[sel] / w
    z0, z1 = d[0, 0, 0] / coords[0].r_z[sel], d[1, 0, 0] / coords[1].r_z[sel]
    np.testing.assert_allclose(out.depth.double().numpy()[sel], (2 * z0 + c1 * z1) / (2 + c1), rtol=1e-5)

    # no confidence anywhere: nothing valid, no NaN
    out = _merge(depths, lay, confidence=torch.zeros(n, h, w))
    assert not out.valid.any() and torch.all(out.depth == 0) and torch.all(out.coverage == 0)


@pytest.mark.parametrize("weight", ["gaussian", "uniform"])
def test_valid_coverage_and_spread(weight):
    lay = _kitti_layout()
    coords = _coords(lay)
    depths = _three_constant(lay)
    ref = _Reference(lay, depths.numpy(), coords, weight)
    out = _merge(depths, lay, weight=weight)
    ok = ~ref.ambiguous
    valid = out.valid.numpy()
    inside_count = np.sum([c.inside for c in coords], axis=0)
    assert (inside_count == 0).sum() > 1000  # some pixels no patch covers
    assert (inside_count[ok] == 2).sum() > 500
    np.testing.assert_array_equal(valid[ok], inside_count[ok] > 0)
    np.testing.assert_array_equal(out.coverage.numpy()[ok], inside_count[ok])
    assert torch.all(out.depth[~out.valid] == 0) and torch.all(out.spread[~out.valid] == 0)
    one = out.coverage == 1
    assert torch.all(out.spread[one] == 0)
    two = ok & (inside_count == 2)
    got = out.spread.double().numpy()
    # atol: the float32 one-pass variance E[d^2] - E[d]^2 cancels where the first patch's estimate is
    # not the dominant one, about |z_a - z_b| sqrt(4 eps_32) ~ 5e-3 m here; 2-3 orders below the spreads
    np.testing.assert_allclose(got[two], ref.std[two], rtol=1e-3, atol=5e-3)
    assert (ref.std[two] > 0.5).sum() > 100  # the check above is not all zeros
    if weight == "uniform":
        zz = np.where(np.isfinite(ref.lw), ref.z, np.nan)[:, two]
        half_gap = (np.nanmax(zz, 0) - np.nanmin(zz, 0)) / 2
        np.testing.assert_allclose(got[two], half_gap, rtol=1e-4, atol=1e-5)


def test_wrong_input_is_refused():
    lay = _kitti_layout()
    n, (h, w) = len(lay), lay.patch_size
    good = torch.full((n, h, w), 5.0)
    for bad in (torch.ones(n + 1, h, w), torch.ones(n, h, w + 1), torch.ones(n, w, h), torch.ones(h, w),
                torch.ones(n, 2, h, w)):
        with pytest.raises(ValueError, match="patch_depths"):
            merge_patches(bad, lay)
    a = merge_patches(good[:, None], lay)  # (N, 1, h, w) is accepted
    b = merge_patches(good, lay)
    assert torch.equal(a.depth, b.depth)
    for bad_weight in ("median", "Gaussian", ""):
        with pytest.raises(ValueError):
            merge_patches(good, lay, weight=bad_weight)
    with pytest.raises(ValueError, match="confidence"):
        merge_patches(good, lay, confidence=torch.ones(n, h + 1, w))


def test_footprint_box_holds_every_pixel_a_patch_reaches():
    for lay in (_kitti_layout(), _kitti_layout("focal"), _wide_layout((352, 704))):
        for p, c in zip(lay.patches, _coords(lay)):
            x0, x1, y0, y1 = footprint_box(p.H, lay.patch_size, lay.image_size)
            ys, xs = np.nonzero(c.inside)
            assert len(xs) > 0
            assert xs.min() >= x0 and xs.max() < x1 and ys.min() >= y0 and ys.max() < y1
