"""Intrinsics (patchwrap/cameras/intrinsics.py) and patch intrinsics (patchwrap/planning/geometry.py).

Convention under test (DESIGN.md): pixel centres at integer coordinates; resize by (sx, sy):
fx' = sx fx, cx' = sx (cx + 0.5) - 0.5; crop at (x0, y0): c' = c - (x0, y0); horizontal flip of a
W-wide image: cx' = W - 1 - cx; warp patch K' has its principal point at ((w - 1) / 2, (h - 1) / 2).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from patchwrap import Intrinsics
from patchwrap.cameras.files import read_kitti_calibration
from patchwrap.planning.geometry import patch_intrinsics

# KITTI raw 2011_09_26, P_rect_02 (the 4th column carries the stereo baseline).
KITTI_F, KITTI_CX, KITTI_CY = 721.5377, 609.5593, 172.854
KITTI_P = [
    [KITTI_F, 0.0, KITTI_CX, 44.857],
    [0.0, KITTI_F, KITTI_CY, 0.2163],
    [0.0, 0.0, 1.0, 0.002745],
]
KITTI_K = [[KITTI_F, 0.0, KITTI_CX], [0.0, KITTI_F, KITTI_CY], [0.0, 0.0, 1.0]]


def project(intr: Intrinsics, X: np.ndarray) -> np.ndarray:
    """Pixel of the 3D point X (camera frame) under intr."""
    return np.array([intr.fx * X[0] / X[2] + intr.cx, intr.fy * X[1] / X[2] + intr.cy])


# ---------------------------------------------------------------------------------------------
# construction


def test_from_projection_kitti_p_rect():
    intr = Intrinsics.from_projection(np.array(KITTI_P))
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (KITTI_F, KITTI_F, KITTI_CX, KITTI_CY)
    # nested list and tensor inputs give the same camera
    assert Intrinsics.from_projection(KITTI_P) == intr
    assert Intrinsics.from_projection(torch.tensor(KITTI_P, dtype=torch.float64)) == intr


def test_from_matrix_round_trips_through_matrix_and_numpy():
    intr = Intrinsics.from_matrix(np.array(KITTI_K))
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (KITTI_F, KITTI_F, KITTI_CX, KITTI_CY)
    M = intr.matrix()
    assert isinstance(M, torch.Tensor) and M.dtype == torch.float64 and M.shape == (3, 3)
    assert torch.equal(M, torch.tensor(KITTI_K, dtype=torch.float64))
    assert intr.matrix(dtype=torch.float32).dtype == torch.float32
    np.testing.assert_array_equal(intr.numpy(), np.array(KITTI_K))
    assert Intrinsics.from_matrix(M) == intr
    assert Intrinsics.from_matrix(KITTI_K) == intr
    # fx != fy and the matrix layout: fx at [0,0], fy at [1,1], cx at [0,2], cy at [1,2]
    other = Intrinsics(500.0, 480.0, 320.5, 240.25)
    np.testing.assert_array_equal(other.numpy(), [[500.0, 0, 320.5], [0, 480.0, 240.25], [0, 0, 1]])
    assert Intrinsics.from_matrix(other.numpy()) == other


def test_fields_are_floats():
    intr = Intrinsics(np.float32(700), 700, np.int64(600), 170.5)
    for v in (intr.fx, intr.fy, intr.cx, intr.cy):
        assert type(v) is float


@pytest.mark.parametrize(
    "args, exc",
    [
        ((float("nan"), 700.0, 600.0, 170.0), ValueError),
        ((700.0, float("inf"), 600.0, 170.0), ValueError),
        ((700.0, 700.0, float("-inf"), 170.0), ValueError),
        ((700.0, 700.0, 600.0, float("nan")), ValueError),
        ((0.0, 700.0, 600.0, 170.0), ValueError),
        ((700.0, -1.0, 600.0, 170.0), ValueError),
        (("700", 700.0, 600.0, 170.0), TypeError),
        ((700.0, None, 600.0, 170.0), TypeError),
        ((True, 700.0, 600.0, 170.0), TypeError),
    ],
)
def test_constructor_rejects_bad_values(args, exc):
    with pytest.raises(exc):
        Intrinsics(*args)


@pytest.mark.parametrize(
    "K",
    [
        [[700.0, 0, 600.0], [0, 700.0, 170.0]],  # 2x3
        np.eye(4),
        [[700.0, 0, 600.0, 1.0], [0, 700.0, 170.0, 0.0], [0, 0, 1, 0]],  # a 3x4 P is not a K
        [[700.0, 2.5, 600.0], [0, 700.0, 170.0], [0, 0, 1]],  # skew
        [[700.0, 0, 600.0], [3.0, 700.0, 170.0], [0, 0, 1]],  # lower-triangle entry
        [[700.0, 0, 600.0], [0, 700.0, 170.0], [0, 0, 2.0]],  # last row not (0, 0, 1)
        [[700.0, 0, 600.0], [0, 700.0, 170.0], [0.001, 0, 1.0]],
        [[float("nan"), 0, 600.0], [0, 700.0, 170.0], [0, 0, 1]],
        [[700.0, 0, float("inf")], [0, 700.0, 170.0], [0, 0, 1]],
        [[0.0, 0, 600.0], [0, 700.0, 170.0], [0, 0, 1]],  # fx = 0
        [[700.0, 0, 600.0], [0, -700.0, 170.0], [0, 0, 1]],  # fy < 0
    ],
)
def test_from_matrix_rejects_bad_matrices(K):
    with pytest.raises(ValueError):
        Intrinsics.from_matrix(np.array(K, dtype=np.float64))


def test_from_matrix_rejects_non_numeric():
    with pytest.raises(TypeError):
        Intrinsics.from_matrix("not a matrix")
    with pytest.raises(TypeError):
        Intrinsics.from_matrix([[700.0, 0, "a"], [0, 700.0, 170.0], [0, 0, 1]])


@pytest.mark.parametrize("P", [np.array(KITTI_K), np.zeros((4, 4)), np.array(KITTI_P).T])
def test_from_projection_rejects_wrong_shape(P):
    with pytest.raises(ValueError):
        Intrinsics.from_projection(P)


def test_from_projection_rejects_skew_and_non_finite():
    P = np.array(KITTI_P)
    P[0, 1] = 1.0
    with pytest.raises(ValueError):
        Intrinsics.from_projection(P)
    P = np.array(KITTI_P)
    P[1, 2] = np.nan
    with pytest.raises(ValueError):
        Intrinsics.from_projection(P)


def test_transform_arguments_are_checked():
    intr = Intrinsics.from_matrix(KITTI_K)
    for bad in (0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            intr.scaled(bad)
        with pytest.raises(ValueError):
            intr.scaled(1.0, bad)
    for bad in (True, "2", None):
        with pytest.raises(TypeError):
            intr.scaled(bad)
    assert intr.scaled(np.float32(0.5)).fx == pytest.approx(intr.fx / 2)
    for bad in (1.5, "3", None, True):
        with pytest.raises(TypeError):
            intr.cropped(bad, 0)
        with pytest.raises(TypeError):
            intr.cropped(0, bad)
    for bad in (0, -5, 12.0, True):
        with pytest.raises(ValueError):
            intr.flipped(bad)


# ---------------------------------------------------------------------------------------------
# scaled / cropped / flipped: values


def test_scaled_formula_values():
    intr = Intrinsics(700.0, 650.0, 600.25, 170.75)
    s = intr.scaled(0.5, 2.0)
    assert s.fx == pytest.approx(350.0) and s.fy == pytest.approx(1300.0)
    assert s.cx == pytest.approx(0.5 * (600.25 + 0.5) - 0.5)  # 299.875, not 300.125
    assert s.cy == pytest.approx(2.0 * (170.75 + 0.5) - 0.5)  # 342.0, not 341.5
    iso = intr.scaled(1.5)  # sy defaults to sx
    assert iso.fy == pytest.approx(1.5 * 650.0) and iso.cy == pytest.approx(1.5 * 171.25 - 0.5)
    # the KITTI frame 1242 x 375 halved to 621 x 187.5 -> image pixel 0 spans [-0.5, 0.5]: its centre
    # maps to 0.5 * (0 + 0.5) - 0.5 = -0.25 (left edge -0.5 stays at -0.5)
    k = Intrinsics.from_matrix(KITTI_K).scaled(0.5)
    assert k.cx == pytest.approx(0.5 * (KITTI_CX + 0.5) - 0.5)
    assert k.cx != pytest.approx(0.5 * KITTI_CX)


def _blob(W: int, H: int, center: np.ndarray, sigma: float) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    return np.exp(-((xx - center[0]) ** 2 + (yy - center[1]) ** 2) / (2 * sigma**2)).astype(np.float32)


def _centroid(img: np.ndarray) -> np.ndarray:
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]].astype(np.float64)
    w = img.astype(np.float64)
    return np.array([(w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()])


@pytest.mark.parametrize(
    "new_size, interp",
    [
        ((240, 112), cv2.INTER_LINEAR),  # sx = 2.5, sy = 1.75
        ((173, 150), cv2.INTER_CUBIC),  # sx ~ 1.80, sy ~ 2.34
        ((48, 40), cv2.INTER_AREA),  # sx = 0.5, sy = 0.625
    ],
)
def test_scaled_matches_cv2_resize(new_size, interp):
    """A 3D point projected with K.scaled lands on the blob that cv2.resize moved there."""
    W, H = 96, 64
    intr = Intrinsics(100.0, 90.0, 47.3, 30.8)
    X = np.array([0.1, -0.05, 1.0])
    p = project(intr, X)
    img = _blob(W, H, p, sigma=3.0)
    np.testing.assert_allclose(_centroid(img), p, atol=1e-3)  # the blob sits at p
    Wn, Hn = new_size
    out = cv2.resize(img, (Wn, Hn), interpolation=interp)
    scaled = intr.scaled(Wn / W, Hn / H)
    expected = project(scaled, X)
    got = _centroid(out)
    np.testing.assert_allclose(got, expected, atol=0.05)
    # the naive cx' = sx cx would be off by 0.5 (sx - 1) px: make sure the test can tell them apart
    naive = np.array([Wn / W * p[0], Hn / H * p[1]])
    assert np.max(np.abs(got - naive)) > 0.1


def test_scaled_matches_nearest_exact_block():
    """An integer upscale with INTER_NEAREST_EXACT: a marked block's centre maps by sx (x + 0.5) - 0.5."""
    W, H, s = 40, 30, 3
    img = np.zeros((H, W), np.uint8)
    img[7:10, 11:15] = 255  # rows 7..9, columns 11..14: centre (12.5, 8.0)
    out = cv2.resize(img, (W * s, H * s), interpolation=cv2.INTER_NEAREST_EXACT)
    ys, xs = np.nonzero(out)
    centre = np.array([(xs.min() + xs.max()) / 2, (ys.min() + ys.max()) / 2])
    intr = Intrinsics(50.0, 50.0, 12.5, 8.0)  # principal point on the block centre
    sc = intr.scaled(float(s))
    np.testing.assert_allclose(centre, [sc.cx, sc.cy], atol=1e-12)
    np.testing.assert_allclose(centre, [s * 13.0 - 0.5, s * 8.5 - 0.5], atol=1e-12)


def test_cropped_moves_projections_by_offset():
    intr = Intrinsics(700.0, 690.0, 600.3, 170.1)
    c = intr.cropped(37, -12)
    assert (c.fx, c.fy) == (700.0, 690.0)
    assert c.cx == pytest.approx(600.3 - 37) and c.cy == pytest.approx(170.1 + 12)
    c2 = intr.cropped(np.int64(5), np.int32(6))
    assert c2.cx == pytest.approx(595.3) and c2.cy == pytest.approx(164.1)
    # a pixel block in the image lands, in the crop, exactly where the cropped K projects its 3D point
    X = np.array([-0.2, 0.1, 2.0])
    p = project(intr, X)
    np.testing.assert_allclose(project(c, X), p - [37, -12], atol=1e-12)


def test_flipped_mirrors_projections():
    W = 1242
    intr = Intrinsics.from_matrix(KITTI_K)
    f = intr.flipped(W)
    assert (f.fx, f.fy, f.cy) == (intr.fx, intr.fy, intr.cy)
    assert f.cx == pytest.approx(W - 1 - KITTI_CX)  # 631.4407, not W - cx
    # a point's mirror image (-X, Y, Z) projects at W - 1 - x in the flipped image
    X = np.array([0.7, -0.3, 5.0])
    p = project(intr, X)
    q = project(f, X * [-1, 1, 1])
    np.testing.assert_allclose(q, [W - 1 - p[0], p[1]], atol=1e-9)
    # and that is the pixel-index mirror of a flipped array (column i -> W - 1 - i)
    img = np.zeros((3, W))
    img[1, 100] = 1.0
    assert np.argmax(img[:, ::-1][1]) == W - 1 - 100


# ---------------------------------------------------------------------------------------------
# properties

finite_focal = st.floats(min_value=1.0, max_value=1e4, allow_nan=False, allow_infinity=False)
finite_pp = st.floats(min_value=-5e3, max_value=5e3, allow_nan=False, allow_infinity=False)
intrinsics_st = st.builds(Intrinsics, finite_focal, finite_focal, finite_pp, finite_pp)


def _close(a: Intrinsics, b: Intrinsics, tol: float = 1e-9) -> None:
    for name in ("fx", "fy", "cx", "cy"):
        x, y = getattr(a, name), getattr(b, name)
        assert math.isclose(x, y, rel_tol=tol, abs_tol=tol), (name, x, y)


@settings(max_examples=200, deadline=None)
@given(intrinsics_st, st.floats(min_value=0.05, max_value=20.0), st.floats(min_value=0.05, max_value=20.0))
def test_scaled_round_trip(intr, sx, sy):
    _close(intr.scaled(sx, sy).scaled(1.0 / sx, 1.0 / sy), intr)
    _close(intr.scaled(sx).scaled(1.0 / sx), intr)


@settings(max_examples=200, deadline=None)
@given(intrinsics_st, st.floats(min_value=0.05, max_value=20.0), st.floats(min_value=0.05, max_value=20.0))
def test_scaled_composes(intr, a, b):
    """Resizing twice is one resize by the product (pixel-centre offsets must cancel between the two)."""
    _close(intr.scaled(a).scaled(b), intr.scaled(a * b), tol=1e-9)


@settings(max_examples=200, deadline=None)
@given(intrinsics_st, st.integers(-10_000, 10_000), st.integers(-10_000, 10_000))
def test_cropped_round_trip(intr, x0, y0):
    back = intr.cropped(x0, y0).cropped(-x0, -y0)
    _close(back, intr)
    assert back.fx == intr.fx and back.fy == intr.fy


@settings(max_examples=200, deadline=None)
@given(intrinsics_st, st.integers(1, 100_000))
def test_flipped_twice_is_identity(intr, W):
    f = intr.flipped(W)
    _close(f.flipped(W), intr)
    assert math.isclose(f.cx + intr.cx, W - 1, rel_tol=1e-12, abs_tol=1e-9)


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 4000), st.integers(1, 4000), st.floats(min_value=1.0, max_value=1e4))
def test_patch_intrinsics_centre(h, w, f):
    Kp = patch_intrinsics((h, w), f)
    assert Kp.shape == (3, 3)
    assert Kp[0, 2] == (w - 1) / 2 and Kp[1, 2] == (h - 1) / 2
    assert Kp[0, 0] == f and Kp[1, 1] == f
    np.testing.assert_array_equal(Kp[2], [0.0, 0.0, 1.0])
    assert Kp[0, 1] == 0 and Kp[1, 0] == 0
    # the geometric centre: a flipped patch keeps its K' (DESIGN.md)
    intr = Intrinsics.from_matrix(Kp)
    _close(intr.flipped(w), intr, tol=1e-12)


# ---------------------------------------------------------------------------------------------
# KITTI calibration files


def test_read_kitti_calibration_reads_both_kitti_formats(tmp_path):
    raw = tmp_path / "calib_cam_to_cam.txt"
    raw.write_text("calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.950000e-02\n"
                   "P_rect_00: 7.215377e+02 0 6.095593e+02 0 0 7.215377e+02 1.728540e+02 0 0 0 1 0\n"
                   "P_rect_02: " + " ".join(f"{v:e}" for row in KITTI_P for v in row) + "\n"
                   "P_rect_03: 7.215377e+02 0 6.095593e+02 -3.395242e+02 0 7.215377e+02 1.728540e+02 2.199936e+00 "
                   "0 0 1 2.729905e-03\n")
    obj = tmp_path / "000008.txt"
    obj.write_text("P0: 707.0493 0 604.0814 0 0 707.0493 180.5066 0 0 0 1 0\n"
                   "P2: " + " ".join(str(v) for row in KITTI_P for v in row) + "\n"
                   "R0_rect: 1 0 0 0 1 0 0 0 1\n")
    for path in (raw, obj):
        for camera in ("02", "2", 2):
            K = read_kitti_calibration(path, camera)
            assert K.dtype == np.float64 and K.shape == (3, 3)
            np.testing.assert_allclose(K, KITTI_K)
    assert read_kitti_calibration(raw)[0, 2] == pytest.approx(KITTI_CX)  # camera 02 by default
    assert read_kitti_calibration(obj, "00")[1, 2] == pytest.approx(180.5066)
    assert read_kitti_calibration(raw, 3)[0, 0] == pytest.approx(KITTI_F)


def test_read_kitti_calibration_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="KITTI calibration not found"):
        read_kitti_calibration(tmp_path / "none.txt")
    path = tmp_path / "calib.txt"
    path.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(ValueError, match="calib.txt has no P_rect_02 or P2 line"):
        read_kitti_calibration(path)
    path.write_text("P2: 721.5 0 609.6 0 0 721.5\n")
    with pytest.raises(ValueError, match="P2 must hold 12 numbers"):
        read_kitti_calibration(path)
    path.write_text("P_rect_02: 721.5 3 609.6 0 0 721.5 172.9 0 0 0 1 0\n")  # skew: not a pinhole K
    with pytest.raises(ValueError, match="calib.txt: P_rect_02: K must have the form"):
        read_kitti_calibration(path)
    with pytest.raises(ValueError, match="camera must be a KITTI camera number"):
        read_kitti_calibration(path, "left")
