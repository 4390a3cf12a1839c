"""Ground truth into patch cameras (DESIGN.md "Depth between frames"), on the real frames of ../shared/data.

Every expected value here is computed independently of patchwrap.sampling.extract, in float64 numpy, from the
patch camera's homography H = K' R K^-1 alone:
- splatting: each valid image pixel p goes to the patch pixel (floor(u + 0.5), floor(v + 0.5)) with
  (u, v) = ((Hp)_x, (Hp)_y) / (Hp)_z, (Hp)_z > 0; its patch depth is z * r_z with r_z = (Hp)_z; the
  nearest depth wins a patch pixel, the others are counted as collisions;
- inverse nearest sampling: each patch pixel p' reads the image pixel nearest H^-1 p';
- crops: plain slices of the depth map.

`pytest -s` prints the table of splat / inverse-nearest statistics per dataset and layout.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import require_data

from patchwrap.planning.patch import PatchLayout, make_patch
from patchwrap.planning.plan import plan_layout
from patchwrap.sampling.extract import SPARSE_DENSITY, extract_depth

SPARSE_SETS = ("kitti_raw", "kitti_object", "nuscenes")
WARP_METHODS = ("warp_default", "warp_size", "warp_focal")
METHODS = WARP_METHODS + ("crop",)


def _need_data(name: str) -> Path:
    return require_data(name)


@functools.cache
def _frames(name: str) -> tuple:
    """(depth float32 metres (H, W), K float64, label) for every frame of a data folder."""
    cv2 = pytest.importorskip("cv2")
    folder = _need_data(name)
    out = []
    for s in json.loads((folder / "manifest.json").read_text()):
        raw = cv2.imread(str(folder / s["depth"]), cv2.IMREAD_UNCHANGED)
        assert raw is not None and raw.dtype == np.uint16 and raw.ndim == 2, s["depth"]
        z = raw.astype(np.float32) / np.float32(s["depth_scale"])
        out.append((z, np.asarray(s["K"], np.float64), s["depth"]))
    return tuple(out)


def _patch_size_for(image_size: tuple[int, int]) -> tuple[int, int]:
    return (256, 384) if image_size[0] < 500 else (512, 768)


@functools.cache
def _layout_cached(image_size: tuple[int, int], K_key: tuple, method: str) -> PatchLayout:
    K = np.asarray(K_key, np.float64).reshape(3, 3)
    if method == "warp_default":
        return plan_layout(image_size, K)
    if method == "warp_size":
        return plan_layout(image_size, K, patch_size=_patch_size_for(image_size))
    if method == "warp_focal":
        return plan_layout(image_size, K, focal=0.7 * K[0, 0])
    if method == "crop":
        return plan_layout(image_size, K, method="crop")
    raise AssertionError(method)


def _layout(z: np.ndarray, K: np.ndarray, method: str) -> PatchLayout:
    lay = _layout_cached(tuple(z.shape), tuple(K.ravel().tolist()), method)
    assert (lay.method == "crop") == (method == "crop")
    if method == "warp_focal":
        assert lay.focal == pytest.approx(0.7 * K[0, 0])
    if method == "warp_size":
        assert lay.patch_size == _patch_size_for(z.shape)
    return lay


# ---------------------------------------------------------------------------------------------
# independent references (numpy float64, from H only)


def _project(H: np.ndarray, x: np.ndarray, y: np.ndarray):
    qx = H[0, 0] * x + H[0, 1] * y + H[0, 2]
    qy = H[1, 0] * x + H[1, 1] * y + H[1, 2]
    qz = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return qx / qz, qy / qz, qz


class _Splat:
    """Independent splat of one sparse map into one patch."""

    def __init__(self, z: np.ndarray, H: np.ndarray, size: tuple[int, int]):
        h, w = size
        ys, xs = np.nonzero(z > 0)
        zz = z[ys, xs].astype(np.float64)
        u, v, r_z = _project(H, xs.astype(np.float64), ys.astype(np.float64))
        iu, iv = np.floor(u + 0.5), np.floor(v + 0.5)
        hit = (r_z > 0) & (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
        flat = (iv[hit] * w + iu[hit]).astype(np.int64)
        zp = zz[hit] * r_z[hit]
        zmin = np.full(h * w, np.inf)
        np.minimum.at(zmin, flat, zp)
        zmax = np.full(h * w, -np.inf)
        np.maximum.at(zmax, flat, zp)
        self.in_patch = int(hit.sum())
        self.kept = int(np.isfinite(zmin).sum())
        self.collided = self.in_patch - self.kept
        self.zmin = zmin.reshape(h, w)
        self.zmax = zmax.reshape(h, w)
        #: image pixels (flat index y * W + x) whose projection lies in the patch
        self.source = (ys[hit].astype(np.int64) * z.shape[1] + xs[hit])


class _Inverse:
    """Independent inverse nearest sampling of one map into one patch."""

    def __init__(self, z: np.ndarray, H: np.ndarray, size: tuple[int, int]):
        h, w = size
        H_img, W_img = z.shape
        gy, gx = np.mgrid[0:h, 0:w].astype(np.float64)
        x, y, s = _project(np.linalg.inv(H), gx, gy)
        xi, yi = np.floor(x + 0.5), np.floor(y + 0.5)
        ok = (s > 0) & (xi >= 0) & (xi < W_img) & (yi >= 0) & (yi < H_img)
        xi = np.where(ok, xi, 0).astype(np.int64)
        yi = np.where(ok, yi, 0).astype(np.int64)
        zs = z[yi, xi].astype(np.float64)
        good = ok & (zs > 0)
        r_z = H[2, 0] * xi + H[2, 1] * yi + H[2, 2]  # at the source pixel
        self.depth = np.where(good, zs * r_z, 0.0)
        self.read = np.unique(yi[good] * W_img + xi[good])  # distinct source points read
        self.filled = int(good.sum())


@functools.cache
def _splat_case(name: str, frame: int, method: str):
    z, K, label = _frames(name)[frame]
    lay = _layout(z, K, method)
    dp = extract_depth(z, lay, sparse=True)
    ref = [_Splat(z, p.H, lay.patch_size) for p in lay.patches]
    return lay, dp, ref


@functools.cache
def _inverse_case(name: str, frame: int, method: str):
    """(library sparse=False result, independent inverse references, distinct in-patch points read per patch)."""
    lay, dp, ref = _splat_case(name, frame, method)
    z, K, label = _frames(name)[frame]
    dn = extract_depth(z, lay, sparse=False)
    inv = [_Inverse(z, p.H, lay.patch_size) for p in lay.patches]
    read_in_patch = [int(np.intersect1d(a.read, r.source).size) for a, r in zip(inv, ref)]
    return dn, inv, read_in_patch


def _frame_ids(name: str):
    return range(len(_frames(name)))


# ---------------------------------------------------------------------------------------------
# statistics for the printed table: (dataset, method) -> sums over frames and patches

_STATS: dict[tuple[str, str], dict] = {}


def _stats(name: str, method: str) -> dict:
    key = (name, method)
    if key in _STATS:
        return _STATS[key]
    st = {"in_patch": 0, "kept": 0, "collided": 0, "inv_kept": 0, "inv_dup": 0, "layout": ""}
    for f in _frame_ids(name):
        lay, dp, ref = _splat_case(name, f, method)
        z, K, _ = _frames(name)[f]
        st["layout"] = f"{len(lay)}x{lay.patch_size[0]}x{lay.patch_size[1]} f'={lay.focal:.0f}"
        st["in_patch"] += int(dp.in_patch.sum())
        st["kept"] += int(dp.kept.sum())
        st["collided"] += int(dp.collided.sum())
        if method != "crop":
            dn, inv, read_in_patch = _inverse_case(name, f, method)
            st["inv_kept"] += sum(read_in_patch)
            st["inv_dup"] += sum(a.filled - a.read.size for a in inv)  # patch pixels reading an already-read point
        else:
            st["inv_kept"] = st["kept"]  # crops: inverse sampling == slicing == splat (test_crop_splat_equals_slicing)
    _STATS[key] = st
    return st


# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", SPARSE_SETS)
def test_splat_counts_match_independent_projection(name, method):
    """in_patch / kept / collided per patch equal an independent projection; kept + collided = in_patch."""
    for f in _frame_ids(name):
        lay, dp, ref = _splat_case(name, f, method)
        n = len(lay)
        h, w = lay.patch_size
        assert dp.depth.shape == (n, h, w)
        assert dp.in_patch.shape == dp.kept.shape == dp.collided.shape == (n,)
        assert dp.in_patch.tolist() == [r.in_patch for r in ref]
        assert dp.kept.tolist() == [r.kept for r in ref]
        assert dp.collided.tolist() == [r.collided for r in ref]
        assert (dp.kept + dp.collided).tolist() == dp.in_patch.tolist()
        assert (dp.depth > 0).flatten(1).sum(1).tolist() == dp.kept.tolist()
        assert all(r.in_patch > 0 for r in ref), "every patch of these layouts sees LiDAR points"
        if method == "crop":
            assert dp.collided.tolist() == [0] * n
    if name == "kitti_raw" and method in ("warp_default", "warp_focal"):
        # the DESIGN claim this guards: collisions exist at side patches and where f' < f
        st = _stats(name, method)
        assert st["collided"] > 0.01 * st["in_patch"]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", SPARSE_SETS)
def test_splat_depth_is_nearest_z_times_rz(name, method):
    """Each splatted pixel holds min over the points landing on it of z * r_z, r_z = (Hp)_z; others 0."""
    n_conflicts = 0
    for f in _frame_ids(name):
        lay, dp, ref = _splat_case(name, f, method)
        for i, r in enumerate(ref):
            got = dp.depth[i].double().numpy()
            filled = np.isfinite(r.zmin)
            np.testing.assert_array_equal(got > 0, filled)
            np.testing.assert_allclose(got[filled], r.zmin[filled], rtol=1e-6, atol=0)
            # collisions with clearly different depths: the nearest must win, not the last or the farthest
            conflict = filled & (r.zmax > 1.01 * r.zmin)
            n_conflicts += int(conflict.sum())
            assert np.all(got[conflict] < r.zmax[conflict] / 1.005)
    if name == "kitti_raw" and method != "crop":
        assert n_conflicts > 0, "the min-vs-other-rule check must be exercised"


@pytest.mark.parametrize("method", WARP_METHODS)
@pytest.mark.parametrize("name", SPARSE_SETS)
def test_splat_keeps_more_points_than_inverse_nearest(name, method):
    """sparse=False reads each patch pixel's nearest source pixel (z * r_z at the source pixel); on a
    sparse map it keeps fewer distinct points than splatting."""
    for f in _frame_ids(name):
        lay, dp, ref = _splat_case(name, f, method)
        dn, inv, read_in_patch = _inverse_case(name, f, method)
        assert dn.collided.tolist() == [0] * len(lay)
        for i, a in enumerate(inv):
            got = dn.depth[i].double().numpy()
            np.testing.assert_array_equal(got > 0, a.depth > 0)
            np.testing.assert_allclose(got, a.depth, rtol=1e-6, atol=0)
            assert int(dn.kept[i]) == a.filled
    st = _stats(name, method)
    assert st["kept"] > st["inv_kept"]


@pytest.mark.parametrize("name", SPARSE_SETS)
def test_crop_splat_equals_slicing(name):
    """Crop patches: splatting, inverse sampling and numpy slicing agree bit for bit (also partly outside)."""
    for f, (z, K, label) in enumerate(_frames(name)):
        H_img, W_img = z.shape
        lay, splat, ref = _splat_case(name, f, "crop")
        cases = [(lay, splat)]
        if f == 0:
            # a hand-built crop layout whose patches stick out of the image on every side
            hh, ww = H_img // 2 + 7, W_img // 3 + 5
            centers = [(-ww / 4, -hh / 4), ((W_img - 1) / 2 + 0.3, (H_img - 1) / 2),
                       (W_img - 1 + ww / 4, H_img - 1 + hh / 4)]
            hand = PatchLayout((H_img, W_img), K, tuple(make_patch(K, c, (hh, ww), method="crop") for c in centers),
                               "crop")
            assert hand.patches[0].crop_offset[0] < 0 and hand.patches[0].crop_offset[1] < 0
            assert hand.patches[2].crop_offset[0] + ww > W_img and hand.patches[2].crop_offset[1] + hh > H_img
            cases.append((hand, extract_depth(z, hand, sparse=True)))
        for layout, ds in cases:
            ph, pw = layout.patch_size
            expect = np.zeros((len(layout), ph, pw), np.float32)
            pad = np.zeros((H_img + 2 * ph, W_img + 2 * pw), np.float32)
            pad[ph:ph + H_img, pw:pw + W_img] = z
            for i, p in enumerate(layout.patches):
                x0, y0 = p.crop_offset
                np.testing.assert_allclose(p.H, [[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], atol=1e-9)
                expect[i] = pad[ph + y0:ph + y0 + ph, pw + x0:pw + x0 + pw]
            dn = extract_depth(z, layout, sparse=False)
            assert ds.depth.dtype == torch.float32
            np.testing.assert_array_equal(ds.depth.numpy(), expect)
            np.testing.assert_array_equal(dn.depth.numpy(), expect)
            nz = (expect > 0).reshape(len(layout), -1).sum(1).tolist()
            assert ds.in_patch.tolist() == ds.kept.tolist() == nz
            assert ds.collided.tolist() == [0] * len(layout)


def test_auto_picks_dense_for_nyu_and_sparse_for_kitti():
    """sparse="auto": NYU Kinect maps (~70% valid) take inverse sampling, KITTI annotated depth is splatted."""
    nyu = _frames("nyu")
    for k, (z, K, label) in enumerate(nyu[:2]):
        assert (z > 0).mean() > SPARSE_DENSITY
        lay = _layout(z, K, "warp_focal")  # f' < f: splat and inverse sampling differ
        auto = extract_depth(z, lay)
        assert auto.collided.tolist() == [0] * len(lay)
        assert (auto.depth > 0).flatten(1).sum(1).tolist() == auto.kept.tolist() == auto.in_patch.tolist()
        # the dense path equals an independent inverse nearest sampling
        for i, p in enumerate(lay.patches):
            inv = _Inverse(z, p.H, lay.patch_size)
            np.testing.assert_allclose(auto.depth[i].double().numpy(), inv.depth, rtol=1e-6, atol=0)
        if k == 0:
            splat = extract_depth(z, lay, sparse=True)
            assert int(splat.collided.sum()) > 0
            assert not torch.equal(auto.depth, splat.depth)
    kitti = _frames("kitti_raw")
    for f, (z, K, label) in enumerate(kitti[:1]):
        assert (z > 0).mean() < SPARSE_DENSITY
        lay, splat, ref = _splat_case("kitti_raw", f, "warp_default")
        dense, inv, _ = _inverse_case("kitti_raw", f, "warp_default")
        auto = extract_depth(z, lay)
        assert torch.equal(auto.depth, splat.depth)
        assert auto.collided.tolist() == splat.collided.tolist() == [r.collided for r in ref]
        assert int(auto.collided.sum()) > 0
        assert not torch.equal(auto.depth, dense.depth)
    with pytest.raises(ValueError):
        extract_depth(kitti[0][0], _layout(kitti[0][0], kitti[0][1], "crop"), sparse="yes")


def test_print_sparse_statistics_table():
    """The table of DESIGN.md's claim: splatting loses only collided points (kept + collided = 100%) and
    keeps more than inverse nearest sampling on every warp layout; inverse nearest drops a sizeable
    share even at f' = f."""
    rows = []
    for name in SPARSE_SETS:
        _need_data(name)
        for method in METHODS:
            st = _stats(name, method)
            n = st["in_patch"]
            rows.append((name, method, st["layout"], n, 100 * st["kept"] / n, 100 * st["collided"] / n,
                         100 * st["inv_kept"] / n, 100 * st["inv_dup"] / n))
    head = (f"{'dataset':<13}{'method':<13}{'layout (last frame)':<24}{'points':>9}{'kept%':>8}{'collid%':>9}"
            f"{'inv-kept%':>11}{'inv-dup%':>10}")
    lines = [head, "-" * len(head)]
    lines += [f"{a:<13}{b:<13}{c:<24}{n:>9d}{k:>8.2f}{col:>9.2f}{inv:>11.2f}{dup:>10.2f}"
              for a, b, c, n, k, col, inv, dup in rows]
    for name, method, _, n, kept, coll, inv, dup in rows:
        assert kept + coll == pytest.approx(100.0)
        if method == "crop":
            assert kept == 100.0 and inv == 100.0
        else:
            assert kept > inv, (name, method)
    # at f' = f on KITTI's annotated depth, inverse nearest loses several percent more than splatting
    warp_kitti = [r for r in rows if r[0] == "kitti_raw" and r[1] == "warp_default"][0]
    assert warp_kitti[4] - warp_kitti[6] > 3.0
    assert warp_kitti[7] > 1.0  # ... and reads other points twice (DESIGN: "duplicates others")
