"""Camera models beyond pinhole (patchwrap/cameras/: base, one module per model, distortion).

Convention under test (DESIGN.md "Any camera"): pixel centres at integer coordinates; camera frame x
right, y down, z forward; unit rays. References: cv2.projectPoints / cv2.undistortPoints (OpenCV),
cv2.fisheye (Kannala-Brandt, only where theta < 90 deg and theta_d < pi/2) and formulas written here
independently of the module (Kannala-Brandt beyond 90 deg, MEI as cv2.projectPoints of the point
(X, Y, Z + xi ||X||)). The real KITTI-360 fisheye frame comes from ../shared/data beside the checkout.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from patchwrap import Intrinsics
from patchwrap.cameras import (
    CAMERA_MODELS,
    PINHOLE_MAX_ANGLE,
    Camera,
    Equirectangular,
    Fisheye,
    Mei,
    OpenCV,
    Pinhole,
    as_camera,
    camera_from_dict,
)
from patchwrap.cameras.distortion import distort_radial_tangential_jacobian as _distort_xy

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

# KITTI-360 image_02 (the camera block of ../shared/data/kitti360_fisheye/manifest.json)
KITTI = dict(
    fx=1336.3220825849971,
    fy=1335.7883350012958,
    cx=716.9432351012632,
    cy=705.7649830822158,
    xi=2.213404750785489,
    k1=0.01679823566011368,
    k2=1.6548773243373522,
    p1=0.00042223943394772046,
    p2=0.00042462134260997584,
)


def kitti(**kw) -> Mei:
    return Mei(**KITTI, width=1400, height=1400, **kw)


def fisheye190() -> Fisheye:
    return Fisheye(300.0, 301.0, 511.3, 512.6, 0.02, -0.005, 0.001, -2e-4, width=1024, height=1024, max_angle=math.radians(95))


def opencv() -> OpenCV:
    return OpenCV(500.0, 502.0, 319.7, 240.2, k1=-0.3, k2=0.1, p1=1e-3, p2=-5e-4, k3=0.0, width=640, height=480)


def panorama() -> Equirectangular:
    return Equirectangular(1024, 512)


def pinhole() -> Pinhole:
    return Pinhole(500.0, 502.0, 319.7, 240.2, 640, 480)


CAMERAS = {"pinhole": pinhole, "opencv": opencv, "fisheye": fisheye190, "mei": kitti, "erp": panorama}


def pixel_grid(cam: Camera, step: int = 1) -> np.ndarray:
    ys, xs = np.mgrid[0 : cam.height : step, 0 : cam.width : step]
    return np.stack((xs, ys), axis=-1).astype(np.float64)


def random_rays(n: int, max_angle: float, seed: int = 0) -> np.ndarray:
    """n unit rays uniform on the sphere cap of that half-angle around +z."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(math.cos(max_angle), 1.0, n)
    phi = rng.uniform(-math.pi, math.pi, n)
    s = np.sqrt(1 - z * z)
    return np.stack((s * np.cos(phi), s * np.sin(phi), z), axis=-1)


def mirrored(X: np.ndarray) -> np.ndarray:
    return X * np.array([-1.0, 1.0, 1.0])


# ------------------------------------------------------------------------------------------------ round trips


@pytest.mark.parametrize("name", ["opencv", "fisheye", "mei", "erp", "pinhole"])
def test_project_of_unproject_is_the_pixel(name):
    cam = CAMERAS[name]()
    grid = pixel_grid(cam, step=1 if name in ("opencv", "pinhole", "erp") else 2)
    rays, ok = cam.unproject(grid)
    assert rays.dtype == np.float64 and ok.dtype == bool and rays.shape == grid.shape[:-1] + (3,)
    assert ok.mean() > 0.5
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-12)
    assert np.all(np.isfinite(rays)) and np.all(rays[~ok] == (0.0, 0.0, 1.0))
    xy, ok2 = cam.project(rays)
    assert ok2[ok].all()
    err = np.linalg.norm(xy - grid, axis=-1)[ok]
    assert err.max() < 1e-6, err.max()


@pytest.mark.parametrize("name", ["opencv", "fisheye", "mei", "erp", "pinhole"])
def test_unproject_of_project_is_the_ray(name):
    cam = CAMERAS[name]()
    cap = math.radians(45) if name in ("pinhole", "opencv") else min(cam.max_angle, math.pi - 1e-6) * 0.999
    rays = random_rays(20000, cap)
    xy, ok = cam.project(rays * np.random.default_rng(1).uniform(0.1, 50.0, (len(rays), 1)))
    if name in ("erp", "fisheye", "mei"):
        assert ok.all()
    back, ok2 = cam.unproject(xy)
    keep = ok & cam.in_image(xy)
    assert keep.mean() > 0.3 and ok2[keep].all()
    assert np.abs(back - rays)[keep].max() < 1e-9


@pytest.mark.parametrize("name", ["opencv", "fisheye", "mei", "erp"])
def test_float32_torch_round_trip_below_1e_3_px(name):
    cam = CAMERAS[name]()
    grid = pixel_grid(cam, step=2)
    rays64, ok64 = cam.unproject(grid)
    g32 = torch.as_tensor(grid, dtype=torch.float32)
    rays, ok = cam.unproject(g32)
    assert rays.dtype == torch.float32 and ok.dtype == torch.bool and isinstance(rays, torch.Tensor)
    xy, ok2 = cam.project(rays)
    err = (xy - g32).norm(dim=-1)[ok & ok2]
    assert err.max() < 1e-3, float(err.max())
    assert (ok.numpy() == ok64).mean() > 0.999
    assert np.abs(rays.numpy() - rays64)[ok.numpy() & ok64].max() < 1e-4


def test_torch_and_numpy_agree_and_keep_dtype():
    cam = kitti()
    X = random_rays(500, math.radians(100))
    xy, ok = cam.project(X)
    xy_t, ok_t = cam.project(torch.as_tensor(X))
    assert xy_t.dtype == torch.float64 and np.array_equal(xy_t.numpy(), xy) and np.array_equal(ok_t.numpy(), ok)
    xy_h, _ = cam.project(torch.as_tensor(X, dtype=torch.float16))
    assert xy_h.dtype == torch.float16
    xy_n32, _ = cam.project(X.astype(np.float32))
    assert xy_n32.dtype == np.float32
    assert cam.project(X, return_valid=False).shape == (500, 2)


@pytest.mark.parametrize("name", ["opencv", "fisheye", "mei", "erp", "pinhole"])
def test_torch_math_matches_numpy_math(name):
    # tensors that need gradients (and CUDA tensors) are computed with torch, the rest with numpy
    cam = CAMERAS[name]()
    grid = pixel_grid(cam, step=9)
    t = torch.as_tensor(grid).requires_grad_(True)
    rays, ok = cam.unproject(t)
    ref, ok_ref = cam.unproject(grid)
    assert rays.requires_grad and np.array_equal(ok.numpy(), ok_ref)
    assert np.abs(rays.detach().numpy() - ref).max() < 1e-12
    X = torch.as_tensor(ref).requires_grad_(True)
    xy, ok = cam.project(X)
    xy.sum().backward()
    assert np.abs(xy.detach().numpy() - cam.project(ref)[0]).max() < 1e-9 and torch.isfinite(X.grad).all()


def test_distortion_jacobian_matches_finite_differences():
    k, p = (-0.3, 0.1, 0.01, 0.02, -0.01, 0.003), (1e-2, -2e-2)
    m = np.random.default_rng(15).uniform(-0.6, 0.6, (200, 2))
    _, _, a, b, c, d = _distort_xy(m[:, 0], m[:, 1], k, p)
    h = 1e-6
    for col, (dx, dy) in ((0, (a, c)), (1, (b, d))):
        e = np.zeros(2)
        e[col] = h
        hi = _distort_xy((m + e)[:, 0], (m + e)[:, 1], k, p)
        lo = _distort_xy((m - e)[:, 0], (m - e)[:, 1], k, p)
        np.testing.assert_allclose(dx, (hi[0] - lo[0]) / (2 * h), atol=1e-7)
        np.testing.assert_allclose(dy, (hi[1] - lo[1]) / (2 * h), atol=1e-7)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    cam = kitti()
    grid = torch.as_tensor(pixel_grid(cam, step=4))
    rays, ok = cam.unproject(grid.cuda())
    assert rays.device.type == "cuda"
    ref, ok_ref = cam.unproject(grid)
    assert torch.equal(ok.cpu(), ok_ref) and (rays.cpu() - ref).abs().max() < 1e-12


# ------------------------------------------------------------------------------------------------ against OpenCV


def cv2_project(X: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    return cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)


@pytest.mark.parametrize(
    "coeffs",
    [
        dict(k1=-0.3, k2=0.1, p1=1e-3, p2=-5e-4),
        dict(k1=0.05, k2=-0.01, p1=-2e-3, p2=1e-3, k3=0.002, k4=0.01, k5=-0.002, k6=0.001),
    ],
)
def test_opencv_matches_cv2(coeffs):
    cam = OpenCV(500.0, 502.0, 319.7, 240.2, **coeffs, width=640, height=480)
    K = cam.pinhole_K()
    dist = np.array([getattr(cam, n) for n in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")])
    X = random_rays(5000, math.radians(50), seed=3)
    xy, ok = cam.project(X)
    assert ok.all()
    np.testing.assert_allclose(xy, cv2_project(X, K, dist), rtol=0, atol=1e-9)
    # unproject against cv2.undistortPoints run to tight convergence, and our rays projected by cv2
    grid = pixel_grid(cam, step=8).reshape(-1, 2)
    rays, ok = cam.unproject(grid)
    assert ok.all()
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 500, 1e-15)
    ref = cv2.undistortPoints(grid.reshape(-1, 1, 2), K, dist, criteria=criteria).reshape(-1, 2)
    np.testing.assert_allclose(rays[:, :2] / rays[:, 2:], ref, rtol=0, atol=1e-7)
    np.testing.assert_allclose(cv2_project(rays, K, dist), grid, rtol=0, atol=1e-6)


def kb_reference(X: np.ndarray, fx, fy, cx, cy, k) -> np.ndarray:
    """Kannala-Brandt written out: theta from arccos, azimuth from atan2."""
    theta = np.arccos(X[:, 2] / np.linalg.norm(X, axis=1))
    phi = np.arctan2(X[:, 1], X[:, 0])
    td = theta * (1 + k[0] * theta**2 + k[1] * theta**4 + k[2] * theta**6 + k[3] * theta**8)
    return np.stack((fx * td * np.cos(phi) + cx, fy * td * np.sin(phi) + cy), axis=1)


def test_fisheye_matches_cv2_fisheye_below_90_degrees():
    cam = fisheye190()
    K, D = cam.pinhole_K(), np.array([cam.k1, cam.k2, cam.k3, cam.k4])
    X = random_rays(5000, math.radians(89), seed=4)
    xy, ok = cam.project(X)
    assert ok.all()
    ref = cv2.fisheye.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)[0].reshape(-1, 2)
    np.testing.assert_allclose(xy, ref, rtol=0, atol=1e-8)
    rays, ok = cam.unproject(xy)
    assert ok.all()
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    und = cv2.fisheye.undistortPoints(xy.reshape(-1, 1, 2), K, D, criteria=criteria).reshape(-1, 2)
    theta_d = np.hypot((xy[:, 0] - cam.cx) / cam.fx, (xy[:, 1] - cam.cy) / cam.fy)
    usable = theta_d < math.pi / 2 - 0.05
    assert usable.mean() > 0.9
    np.testing.assert_allclose((rays[:, :2] / rays[:, 2:])[usable], und[usable], rtol=1e-7, atol=1e-7)


def test_fisheye_beyond_90_degrees_matches_the_formula():
    cam = fisheye190()
    X = random_rays(5000, cam.max_angle, seed=5)
    X = X[np.arccos(X[:, 2]) > math.radians(85)]
    xy, ok = cam.project(X)
    assert ok.all() and len(X) > 500
    ref = kb_reference(X, cam.fx, cam.fy, cam.cx, cam.cy, (cam.k1, cam.k2, cam.k3, cam.k4))
    np.testing.assert_allclose(xy, ref, rtol=0, atol=1e-8)
    assert cam.project(np.array([0.0, 0.0, 1.0]))[0] == pytest.approx(cam.principal_point, abs=1e-12)


def mei_reference(X: np.ndarray, c: dict) -> np.ndarray:
    """MEI as cv2.projectPoints of (X, Y, Z + xi ||X||) with the radial-tangential k1, k2, p1, p2."""
    Xs = X / np.linalg.norm(X, axis=1, keepdims=True)
    P = Xs + np.array([0.0, 0.0, c["xi"]])
    K = np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1.0]])
    return cv2_project(P, K, np.array([c["k1"], c["k2"], c["p1"], c["p2"], 0.0]))


def test_mei_matches_the_formula():
    cam = kitti()
    X = random_rays(5000, cam.max_angle, seed=6) * 7.0
    xy, ok = cam.project(X)
    assert ok.all()
    np.testing.assert_allclose(xy, mei_reference(X, KITTI), rtol=0, atol=1e-8)
    rays, ok = cam.unproject(xy)
    assert ok.all() and np.abs(rays - X / 7.0).max() < 1e-9


def test_mei_matches_cv2_omnidir():
    omnidir = getattr(cv2, "omnidir", None)
    if omnidir is None:
        pytest.skip("cv2.omnidir is not in this OpenCV build (opencv-contrib)")
    cam = kitti()
    X = random_rays(2000, cam.max_angle, seed=7)
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
    D = np.array([[cam.k1, cam.k2, cam.p1, cam.p2]])
    ref = omnidir.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, cam.xi, D)[0].reshape(-1, 2)
    np.testing.assert_allclose(cam.project(X)[0], ref, rtol=0, atol=1e-6)


# ------------------------------------------------------------------------------------------------ validity, folds


def test_kitti360_numbers():
    cam = kitti(max_angle=math.radians(100))
    assert cam.focal_per_radian == pytest.approx(KITTI["fy"] / (1 + KITTI["xi"]))
    assert cam.focal_per_radian == pytest.approx(416, abs=1)
    assert math.degrees(kitti().max_angle) == pytest.approx(math.degrees(math.acos(-1 / KITTI["xi"])), abs=1e-6)
    assert math.degrees(kitti().max_angle) == pytest.approx(116.9, abs=0.05)
    K = cam.pinhole_K()
    assert K[0, 0] == pytest.approx(KITTI["fx"] / (1 + KITTI["xi"])) and (K[0, 2], K[1, 2]) == (KITTI["cx"], KITTI["cy"])
    assert cam.default_depth_kind == "distance" and cam.model == "mei"


def test_mei_fold_and_behind():
    cam = kitti()
    fold = math.acos(-1 / KITTI["xi"])
    angles = np.array([fold - 1e-3, fold + 1e-3, math.pi - 1e-3])
    X = np.stack((np.sin(angles), 0 * angles, np.cos(angles)), axis=1)
    assert cam.project(X)[1].tolist() == [True, False, False]
    # xi < 1: valid while Z + xi ||X|| > 0
    small = Mei(300.0, 300.0, 320.0, 240.0, 0.5, width=640, height=480)
    limit = math.acos(-0.5)
    assert small.max_angle == pytest.approx(limit)
    a = np.array([limit - 1e-3, limit + 1e-3])
    assert small.project(np.stack((np.sin(a), 0 * a, np.cos(a)), axis=1))[1].tolist() == [True, False]


def test_fisheye_monotonic_limit():
    k1 = -0.1  # theta_d' = 1 - 0.3 theta^2 reaches 0 at theta = sqrt(1 / 0.3)
    cam = Fisheye(300.0, 300.0, 511.5, 511.5, k1, width=1024, height=1024)
    limit = math.sqrt(1 / 0.3)
    assert cam.max_angle == pytest.approx(limit, abs=1e-6)
    a = np.array([limit - 1e-3, limit + 1e-3])
    X = np.stack((np.sin(a), 0 * a, np.cos(a)), axis=1)
    xy, ok = cam.project(X)
    assert ok.tolist() == [True, False]
    r_max = 300 * limit * (1 + k1 * limit**2)
    _, ok = cam.unproject(np.array([[511.5 + r_max - 0.5, 511.5], [511.5 + r_max + 0.5, 511.5]]))
    assert ok.tolist() == [True, False]
    assert Fisheye(300.0, 300.0, 511.5, 511.5, width=1024, height=1024).max_angle == pytest.approx(math.pi)


def test_opencv_fold_inside_the_image_is_refused_unless_excluded():
    k1 = -0.5  # d(r (1 + k1 r^2))/dr = 1 - 1.5 r^2: fold at r = sqrt(2/3), pixel radius 500 * 0.544 = 272
    r_fold = math.sqrt(1 / (3 * -k1))
    with pytest.raises(ValueError, match="max_angle"):
        OpenCV(500.0, 500.0, 319.5, 239.5, k1, width=640, height=480)
    cam = OpenCV(500.0, 500.0, 319.5, 239.5, k1, width=640, height=480, max_angle=math.atan(r_fold) - 1e-6)
    assert cam.fold_angle == pytest.approx(math.atan(r_fold), abs=1e-9)
    v = cam.valid_mask()
    assert 0.3 < v.mean() < 0.9 and v[240, 320] and not v[0, 0]
    ys, xs = np.mgrid[0:480, 0:640]
    circle = np.hypot(xs - 319.5, ys - 239.5) < 500 * r_fold * (1 + k1 * r_fold**2) - 2
    with pytest.raises(ValueError, match="max_angle"):
        OpenCV(500.0, 500.0, 319.5, 239.5, k1, width=640, height=480, mask=~circle)
    assert OpenCV(500.0, 500.0, 319.5, 239.5, k1, width=640, height=480, mask=circle).valid_mask().sum() == circle.sum()
    # a fold outside the image is fine, and points beyond it are invalid
    small = OpenCV(200.0, 200.0, 63.5, 47.5, k1, width=128, height=96)
    a = np.array([r_fold * 0.99, r_fold * 1.01])
    assert small.project(np.stack((a, 0 * a, 1 + 0 * a), axis=1))[1].tolist() == [True, False]


def test_pinhole_domain_and_defaults():
    cam = pinhole()
    X = np.array([[0.1, 0.2, 1.0], [0.1, 0.2, -1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [np.nan, 0, 1]])
    xy, ok = cam.project(X)
    assert ok.tolist() == [True, False, False, False, False] and np.all(np.isfinite(xy))
    assert cam.max_angle == PINHOLE_MAX_ANGLE < math.pi / 2
    _, ok = cam.unproject(np.array([[np.inf, 0.0], [np.nan, 1.0], [10.0, 20.0]]))
    assert ok.tolist() == [False, False, True]


def test_max_angle_limits_project_and_unproject():
    cam = fisheye190().with_max_angle(math.radians(60))
    a = np.radians([59.9, 60.1])
    X = np.stack((np.sin(a), 0 * a, np.cos(a)), axis=1)
    xy, ok = cam.project(X)
    assert ok.tolist() == [True, False]
    assert cam.unproject(xy)[1].tolist() == [True, False]
    assert fisheye190().project(X)[1].all()


def test_pixel_rays_valid_mask_and_angles():
    cam = fisheye190().scaled(0.25)
    rays, ok = cam.pixel_rays(dtype=torch.float32)
    assert rays.shape == (256, 256, 3) and ok.shape == (256, 256) and rays.dtype == torch.float32
    v = cam.valid_mask()
    assert (ok.numpy() == v).mean() > 0.999
    angle = cam.off_axis_angle()
    assert np.isnan(angle[~v]).all() and np.nanmax(angle) <= cam.max_angle
    # the image circle of 95 degrees: pixels whose theta_d is below theta_d(95 deg)
    td = math.radians(95) * (1 + 0.02 * math.radians(95) ** 2 - 0.005 * math.radians(95) ** 4)
    td += math.radians(95) ** 7 * 0.001 - 2e-4 * math.radians(95) ** 9
    ys, xs = np.mgrid[0:256, 0:256]
    r = np.hypot((xs - cam.cx) / cam.fx, (ys - cam.cy) / cam.fy)
    assert np.array_equal(v[np.abs(r - td) > 1e-2], (r < td)[np.abs(r - td) > 1e-2])
    mask = np.zeros((256, 256), bool)
    mask[:, :100] = True
    assert np.array_equal(cam.with_mask(mask).valid_mask(), v & mask)
    assert np.array_equal(cam.with_mask(mask).pixel_rays()[1].numpy(), v & mask)
    # copies that share the per-pixel rays agree with cameras built from scratch
    narrow = cam.with_max_angle(math.radians(70))
    fresh = camera_from_dict({**cam.to_dict(), "max_angle_deg": 70.0})
    assert np.array_equal(narrow.valid_mask(), fresh.valid_mask()) and narrow.valid_mask().sum() < v.sum()
    assert np.array_equal(narrow.off_axis_angle(), fresh.off_axis_angle(), equal_nan=True)


def test_in_image():
    cam = pinhole()
    xy = np.array([[-0.5, -0.5], [639.5, 479.5], [-0.51, 0.0], [0.0, 479.6]])
    assert cam.in_image(xy).tolist() == [True, True, False, False]
    assert cam.in_image(torch.as_tensor(xy)).tolist() == [True, True, False, False]


# ------------------------------------------------------------------------------------------------ pinhole


def test_opencv_with_zero_coefficients_is_pinhole():
    ph = pinhole()
    cv = OpenCV(ph.fx, ph.fy, ph.cx, ph.cy, width=640, height=480)
    assert cv.is_pinhole and ph.is_pinhole and not opencv().is_pinhole
    assert not OpenCV(ph.fx, ph.fy, ph.cx, ph.cy, p2=1e-9, width=640, height=480).is_pinhole
    X = random_rays(2000, math.radians(80), seed=8) * 3.0
    assert np.array_equal(cv.project(X)[0], ph.project(X)[0])
    assert np.array_equal(cv.project(X)[1], ph.project(X)[1])
    grid = pixel_grid(ph, step=5)
    assert np.array_equal(cv.unproject(grid)[0], ph.unproject(grid)[0])
    assert np.array_equal(cv.pinhole_K(), ph.pinhole_K()) and cv.focal_per_radian == ph.focal_per_radian == ph.fy
    assert np.array_equal(cv.valid_mask(), ph.valid_mask()) and ph.valid_mask().all()
    K = np.array([[ph.fx, 0, ph.cx], [0, ph.fy, ph.cy], [0, 0, 1.0]])
    xy = ph.project(X)[0]
    np.testing.assert_allclose(xy, (X @ K.T)[:, :2] / X[:, 2:], rtol=0, atol=1e-9)


def test_pinhole_from_matrix_and_as_camera():
    K = np.array([[500.0, 0, 319.7], [0, 502.0, 240.2], [0, 0, 1]])
    ph = Pinhole.from_matrix(K, image_size=(480, 640))
    assert (ph.width, ph.height, ph.image_size) == (640, 480, (480, 640)) and np.array_equal(ph.numpy(), K)
    for value in (K, torch.as_tensor(K), K.tolist(), Intrinsics.from_matrix(K)):
        assert np.array_equal(as_camera(value, (480, 640)).pinhole_K(), K)
    assert as_camera(ph) is ph and as_camera(ph, (480, 640)) is ph
    assert isinstance(as_camera(kitti().to_dict(), (1400, 1400)), Mei)
    with pytest.raises(ValueError, match="image_size"):
        as_camera(K)
    with pytest.raises(ValueError, match="my_cam"):
        as_camera(ph, (100, 100), name="my_cam")
    with pytest.raises(TypeError, match="camera"):
        as_camera("K")


# ------------------------------------------------------------------------------------------------ equirectangular


def test_equirectangular_conventions():
    cam = panorama()
    assert cam.wraps and cam.principal_point == (511.5, 255.5)
    assert cam.focal_per_radian == pytest.approx(512 / math.pi) == pytest.approx(1024 / (2 * math.pi))
    X = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, -1.0, 0], [-1.0, 0, 0], [0, 0, -1.0]])
    xy, ok = cam.project(X)
    assert ok.all()
    np.testing.assert_allclose(xy[:3], [[511.5, 255.5], [767.5, 255.5], [xy[2, 0], -0.5]], atol=1e-9)
    assert xy[4, 0] in (pytest.approx(-0.5), pytest.approx(1023.5))
    lon, lat = 0.3, -0.4
    ray = np.array([math.cos(lat) * math.sin(lon), -math.sin(lat), math.cos(lat) * math.cos(lon)])
    xy = cam.project(ray)[0]
    np.testing.assert_allclose(xy, [(lon / (2 * math.pi) + 0.5) * 1024 - 0.5, (0.5 - lat / math.pi) * 512 - 0.5], atol=1e-9)
    window = cam.cropped(256, 128, 512, 256)
    assert not window.wraps and window.lon_min == pytest.approx(-math.pi / 2) and window.lat_max == pytest.approx(math.pi / 4)
    assert window.principal_point == pytest.approx((255.5, 127.5))
    np.testing.assert_allclose(window.pinhole_K()[0, 0], 512 / math.pi)


# ------------------------------------------------------------------------------------------------ transforms


def check_transform(cam: Camera, new: Camera, rays: np.ndarray, pixel_map, mirror: bool = False) -> None:
    """new projects each ray (mirrored for a flip) to pixel_map of cam's pixel; a panorama window only
    inside its image (outside, longitudes are taken within pi of the window's centre)."""
    xy, ok = cam.project(rays)
    xy2, ok2 = new.project(mirrored(rays) if mirror else rays)
    assert np.array_equal(ok, ok2) and ok.mean() > 0.5
    if isinstance(cam, Equirectangular):
        ok = ok & new.in_image(pixel_map(xy))
    np.testing.assert_allclose(xy2[ok], pixel_map(xy[ok]), rtol=0, atol=1e-8)


@pytest.mark.parametrize("name", ["pinhole", "opencv", "fisheye", "mei", "erp"])
def test_scaled(name):
    cam = CAMERAS[name]()
    rays = random_rays(3000, min(cam.max_angle, 3.1) * 0.95, seed=9)
    new = cam.scaled(0.5, 0.25)
    assert new.image_size == (cam.height // 4, cam.width // 2) and type(new) is type(cam)
    check_transform(cam, new, rays, lambda p: np.stack((0.5 * (p[:, 0] + 0.5) - 0.5, 0.25 * (p[:, 1] + 0.5) - 0.5), axis=1))
    with pytest.raises(ValueError, match="sx"):
        cam.scaled(0.333)


@pytest.mark.parametrize("name", ["pinhole", "opencv", "fisheye", "mei", "erp"])
def test_cropped(name):
    cam = CAMERAS[name]()
    rays = random_rays(3000, min(cam.max_angle, 3.1) * 0.95, seed=10)
    new = cam.cropped(37, 21, cam.width - 50, cam.height - 30)
    assert new.image_size == (cam.height - 30, cam.width - 50)
    check_transform(cam, new, rays, lambda p: p - np.array([37.0, 21.0]))
    with pytest.raises(ValueError, match="crop"):
        cam.cropped(37, 21, cam.width, 10)


@pytest.mark.parametrize("name", ["pinhole", "opencv", "fisheye", "mei", "erp"])
def test_flipped(name):
    cam = CAMERAS[name]()
    rays = random_rays(3000, min(cam.max_angle, 3.1) * 0.95, seed=11)
    new = cam.flipped()
    check_transform(cam, new, rays, lambda p: np.stack((cam.width - 1 - p[:, 0], p[:, 1]), axis=1), mirror=True)
    again = new.flipped()
    assert _same_params(again, cam)


def _same_params(a: Camera, b: Camera) -> bool:
    da, db = a.to_dict(), b.to_dict()
    return da.keys() == db.keys() and all(da[k] == pytest.approx(db[k], abs=1e-12) for k in da if k != "model")


def test_flip_changes_the_sign_of_p2_only():
    cam = opencv()
    new = cam.flipped()
    assert (new.p1, new.p2, new.cx) == (cam.p1, -cam.p2, cam.width - 1 - cam.cx)
    wrong = OpenCV(cam.fx, cam.fy, new.cx, cam.cy, cam.k1, cam.k2, -cam.p1, cam.p2, width=640, height=480)
    rays = random_rays(1000, math.radians(40), seed=12)
    xy = cam.project(rays)[0]
    assert np.abs(wrong.project(mirrored(rays))[0][:, 0] - (cam.width - 1 - xy[:, 0])).max() > 1e-3


def test_transforms_carry_the_mask():
    cam = fisheye190()
    mask = np.zeros((1024, 1024), bool)
    mask[100:300, 50:900] = True
    cam = cam.with_mask(mask)
    assert np.array_equal(cam.flipped().mask, mask[:, ::-1])
    assert np.array_equal(cam.cropped(10, 20, 500, 400).mask, mask[20:420, 10:510])
    assert np.array_equal(cam.scaled(0.5).mask, mask[::2, ::2])
    assert cam.scaled(2.0).mask.shape == (2048, 2048) and cam.scaled(2.0).mask.sum() == 4 * mask.sum()


# ------------------------------------------------------------------------------------------------ dicts, depth


@pytest.mark.parametrize("name", ["pinhole", "opencv", "fisheye", "mei", "erp"])
def test_to_dict_round_trip(name):
    cam = CAMERAS[name]()
    d = cam.to_dict()
    assert d["model"] in CAMERA_MODELS and json.loads(json.dumps(d)) == d
    again = camera_from_dict(d)
    assert type(again) is type(cam) and again.max_angle == pytest.approx(cam.max_angle, abs=1e-12)
    rays = random_rays(500, min(cam.max_angle, 3.1), seed=13)
    assert np.array_equal(again.project(rays)[0], cam.project(rays)[0])


def test_manifest_camera_blocks():
    for folder, model in (("kitti360_fisheye", Mei), ("matterport3d_erp", Equirectangular)):
        manifest = DATA / folder / "manifest.json"
        if not manifest.is_file():
            if os.environ.get("CI"):
                pytest.fail(f"{manifest} is missing")
            pytest.skip(f"real data {manifest} is missing")
        block = json.loads(manifest.read_text())[0]["camera"]
        cam = camera_from_dict(block)
        assert isinstance(cam, model) and cam.image_size == (block["height"], block["width"])
    mei = camera_from_dict({**KITTI, "model": "mei", "width": 1400, "height": 1400, "max_angle_deg": 100})
    assert math.degrees(mei.max_angle) == pytest.approx(100)
    erp = {"model": "equirectangular", "width": 512, "height": 256}
    window = camera_from_dict({**erp, "lon_min_deg": -90, "lon_max_deg": 90, "lat_min_deg": -45, "lat_max_deg": 45})
    assert window.lon_max == pytest.approx(math.pi / 2) and not window.wraps
    assert isinstance(camera_from_dict({**PINHOLE_DICT, "fx": 1.0}), Pinhole)


def test_depth_and_distance():
    cam = pinhole().scaled(0.25)
    H, W = cam.image_size
    z = np.random.default_rng(14).uniform(1, 10, (H, W))
    d = cam.distance_from_depth(z)
    ys, xs = np.mgrid[0:H, 0:W]
    norm = np.sqrt(((xs - cam.cx) / cam.fx) ** 2 + ((ys - cam.cy) / cam.fy) ** 2 + 1)
    np.testing.assert_allclose(d, z * norm, rtol=1e-12)
    np.testing.assert_allclose(cam.depth_from_distance(d), z, rtol=1e-12)
    t = cam.depth_from_distance(torch.as_tensor(d, dtype=torch.float32))
    assert t.dtype == torch.float32 and np.allclose(t.numpy(), z, rtol=1e-5)
    # beyond 90 degrees there is no z-depth: 0, never NaN
    fish = fisheye190().scaled(0.125)
    depth = fish.depth_from_distance(np.ones(fish.image_size))
    rays = fish.pixel_rays()[0].numpy()
    assert np.isfinite(depth).all() and (depth[rays[..., 2] <= 0] == 0).all() and (depth > 0).mean() > 0.5
    with pytest.raises(ValueError, match="distance"):
        fish.depth_from_distance(np.ones((3, 3)))


# ------------------------------------------------------------------------------------------------ real data


def test_kitti360_valid_mask_on_the_real_frame():
    folder = DATA / "kitti360_fisheye"
    if not (folder / "manifest.json").is_file():
        if os.environ.get("CI"):
            pytest.fail(f"{folder} is missing")
        pytest.skip(f"real data {folder} is missing")
    entry = json.loads((folder / "manifest.json").read_text())[0]
    calib = camera_from_dict({k: val for k, val in entry["camera"].items() if k != "max_angle_deg"})
    cam = calib.with_max_angle(camera_from_dict(entry["camera"]).max_angle)
    scene = cv2.imread(str(folder / entry["valid_mask"]), cv2.IMREAD_UNCHANGED) > 0
    depth = cv2.imread(str(folder / entry["depth"]), cv2.IMREAD_UNCHANGED)
    assert scene.shape == cam.image_size
    v = cam.valid_mask()
    # the 100-deg image circle, computed here from the radial model (tangential terms < 1 px)
    theta = math.radians(100)
    xi, k1, k2 = KITTI["xi"], KITTI["k1"], KITTI["k2"]
    ru = math.sin(theta) / (math.cos(theta) + xi)
    rd = ru * (1 + k1 * ru**2 + k2 * ru**4)
    ys, xs = np.mgrid[0:1400, 0:1400]
    r = np.hypot((xs - KITTI["cx"]) / KITTI["fx"], (ys - KITTI["cy"]) / KITTI["fy"])
    assert v.mean() == pytest.approx((r < rd).mean(), abs=2e-3)
    assert 0.7 < v.mean() < 0.9
    # the calibration alone reaches 116.9 deg: more valid pixels without max_angle_deg
    assert math.degrees(calib.max_angle) == pytest.approx(116.9, abs=0.05)
    assert calib.valid_mask().mean() > v.mean() + 0.05 and (v <= calib.valid_mask()).all()
    # LiDAR points were projected with this model: they fall on valid pixels
    assert v[depth > 0].all()
    masked = cam.with_mask(scene).valid_mask()
    assert np.array_equal(masked, v & scene) and masked.mean() < v.mean()


# ------------------------------------------------------------------------------------------------ fast solve


FOLD_K1 = -0.5  # OpenCV / MEI distortion with a fold inside the image: d(r (1 + k1 r^2))/dr = 0 at r = sqrt(2/3)

SOLVE_CAMERAS = {
    "opencv": lambda: opencv().scaled(0.5),
    "opencv_rational": lambda: OpenCV(250.0, 251.0, 159.7, 120.2, k1=0.05, k2=-0.01, p1=-2e-3, p2=1e-3, k3=0.002,
                                      k4=0.01, k5=-0.002, k6=0.001, width=320, height=240),
    "fisheye": lambda: fisheye190().scaled(0.25),
    "mei": lambda: kitti().scaled(0.25),
    "mei_100deg": lambda: kitti(max_angle=math.radians(100)).scaled(0.25),
    # folds inside the image: the fast path must leave the pixels near them to the robust solve
    "opencv_fold": lambda: OpenCV(250.0, 250.0, 159.5, 119.5, FOLD_K1, p1=2e-3, p2=-1e-3, width=320, height=240,
                                  max_angle=math.atan(math.sqrt(1 / (3 * -FOLD_K1))) - 1e-6),
    "fisheye_fold": lambda: Fisheye(75.0, 75.0, 127.5, 127.5, -0.1, width=256, height=256),
    "mei_fold": lambda: Mei(150.0, 150.0, 160.0, 120.0, 1.5, k1=-0.6, p2=1e-3, width=320, height=240),
    "mei_small_xi": lambda: Mei(150.0, 150.0, 160.0, 120.0, 0.5, k1=-0.2, k2=0.05, p1=1e-3, width=320, height=240),
}


@pytest.mark.parametrize("name", list(SOLVE_CAMERAS))
def test_fast_solve_agrees_with_the_robust_solve(name):
    # the per-image solve (coarse-grid start) and unproject (table start), each with its fallback, against
    # Newton run to convergence from the distorted point for every pixel: the same valid pixels, the same rays
    cam = SOLVE_CAMERAS[name]()
    grid = pixel_grid(cam)
    u, v = grid[..., 0].ravel(), grid[..., 1].ravel()
    with np.errstate(all="ignore"):
        x, y, z, ok, angle = cam._solve_robust(u, v)
    ref = (ok & (angle <= cam.max_angle)).reshape(cam.image_size)
    ref_rays = np.stack((x, y, z), axis=-1).reshape(grid.shape[:-1] + (3,))
    # a real test: many valid pixels and, except where the whole image is valid, invalid ones
    assert ref.mean() > 0.2 and (not ref.all() or name in ("opencv", "opencv_rational", "mei_small_xi"))
    v_grid = cam.valid_mask()
    rays, ok_un = cam.unproject(grid)
    assert np.array_equal(v_grid, ref) and np.array_equal(ok_un, ref)
    grid_rays = cam.pixel_rays()[0].numpy()
    assert np.abs(grid_rays - ref_rays)[ref].max() < 1e-9 and np.abs(rays - ref_rays)[ref].max() < 1e-9
    assert np.all(grid_rays[~ref] == (0.0, 0.0, 1.0)) and np.all(rays[~ref] == (0.0, 0.0, 1.0))
    for r in (grid_rays, rays):
        xy, ok2 = cam.project(r)
        assert ok2[ref].all() and np.linalg.norm(xy - grid, axis=-1)[ref].max() < 1e-6


def test_pixel_rays_and_valid_mask_share_one_solve(monkeypatch):
    calls = []
    solve = Camera._grid_geometry
    monkeypatch.setattr(Camera, "_grid_geometry", lambda self: calls.append(1) or solve(self))
    cam = fisheye190().scaled(0.25)
    v = cam.valid_mask()
    rays, ok = cam.pixel_rays()
    rays32, ok32 = cam.pixel_rays(dtype=torch.float32)
    assert np.array_equal(ok.numpy(), v) and np.array_equal(ok32.numpy(), v) and rays32.dtype == torch.float32
    assert torch.equal(rays32, rays.to(torch.float32))
    cam.off_axis_angle()
    cam.depth_from_distance(np.ones(cam.image_size))
    narrow = cam.with_max_angle(math.radians(60)).with_mask(np.ones(cam.image_size, bool))
    assert (narrow.valid_mask() <= v).all() and narrow.pixel_rays()[1].sum() < ok.sum()
    assert len(calls) == 1
    # the results are the caller's: writing into them leaves the shared solve alone
    rays[...] = 7.0
    ok[...] = False
    v[...] = False
    assert np.array_equal(cam.pixel_rays()[1].numpy(), cam.valid_mask()) and cam.valid_mask().any()
    assert torch.equal(cam.pixel_rays()[0].to(torch.float32), rays32) and len(calls) == 1
    # a fresh camera with the same parameters solves again
    fisheye190().scaled(0.25).valid_mask()
    assert len(calls) == 2


@pytest.mark.parametrize("name", ["opencv", "fisheye", "mei", "erp", "pinhole"])
def test_unproject_odd_pixels(name):
    # non-finite pixels are invalid; far ones (beyond the start tables) are valid only where they re-project
    cam = CAMERAS[name]()
    cx, cy = cam.principal_point
    xy = np.array([[np.nan, 1.0], [1.0, np.inf], [-np.inf, -np.inf], [cx, cy], [-0.5, -0.5],
                   [cam.width - 0.5, cam.height - 0.5], [1e5, -1e5], [-3e4, 5.0]])
    if name != "pinhole":  # a pinhole's ray of a pixel near 1e300 underflows (no iterative check there)
        xy = np.concatenate([xy, [[1e300, 1e300], [-1e300, 5.0]]])
    for dtype in (np.float64, np.float32):
        with np.errstate(over="ignore"):
            pixels = xy.astype(dtype)
        with np.errstate(all="raise"):  # no numpy warning escapes
            rays, ok = cam.unproject(pixels)
        assert rays.dtype == dtype and np.isfinite(rays).all() and not ok[:3].any() and ok[3]
        assert np.all(rays[~ok] == (0.0, 0.0, 1.0))
        if name != "erp":
            np.testing.assert_allclose(rays[3], (0.0, 0.0, 1.0), atol=1e-6)
        if cam._iterative:
            back, ok2 = cam.project(rays[ok])
            assert ok2.all() and np.linalg.norm(back - pixels[ok], axis=-1).max() < (1e-6 if dtype == np.float64 else 1e-3)
    empty, none = cam.unproject(np.zeros((0, 2)))
    assert empty.shape == (0, 3) and none.shape == (0,)
    assert cam.project(np.zeros((2, 0, 3)))[0].shape == (2, 0, 2)


# ------------------------------------------------------------------------------------------------ bad input


PINHOLE_DICT = {"model": "pinhole", "fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 2, "height": 2}
MEI_DICT = {**KITTI, "model": "mei", "width": 9, "height": 9}

BAD = [
    (lambda: camera_from_dict({"model": "kb", "width": 1, "height": 1}), ValueError, "opencv_fisheye"),
    (lambda: camera_from_dict({k: v for k, v in PINHOLE_DICT.items() if k != "cy"}), ValueError, "cy"),
    (lambda: camera_from_dict({**PINHOLE_DICT, "fz": 1}), ValueError, "fz"),
    (lambda: camera_from_dict({**PINHOLE_DICT, "fx": 0}), ValueError, "fx"),
    (lambda: camera_from_dict({**PINHOLE_DICT, "width": -3}), ValueError, "width"),
    (lambda: camera_from_dict({**MEI_DICT, "mask": "m.png"}), ValueError, "mask"),
    (lambda: camera_from_dict({**MEI_DICT, "max_angle": 1.0}), ValueError, "max_angle"),
    (lambda: camera_from_dict({**MEI_DICT, "fx": float("nan")}), ValueError, "fx"),
    (lambda: camera_from_dict({**MEI_DICT, "xi": None}), TypeError, "xi"),
    (lambda: camera_from_dict({**MEI_DICT, "max_angle_deg": "100"}), TypeError, "max_angle_deg"),
    (lambda: camera_from_dict({**PINHOLE_DICT, "model": "opencv_fisheye", "alpha": 0.1}), ValueError, "alpha"),
    (lambda: camera_from_dict([1, 2]), TypeError, "mapping"),
    (lambda: Fisheye(1.0, 1.0, 0.0, 0.0, alpha=0.1, width=2, height=2), TypeError, "alpha"),
    (lambda: Pinhole(0.0, 1.0, 0.0, 0.0, 2, 2), ValueError, "fx"),
    (lambda: Pinhole(1.0, -1.0, 0.0, 0.0, 2, 2), ValueError, "fy"),
    (lambda: Pinhole(1.0, 1.0, float("inf"), 0.0, 2, 2), ValueError, "cx"),
    (lambda: Pinhole(1.0, 1.0, 0.0, "0", 2, 2), TypeError, "cy"),
    (lambda: Pinhole(1.0, 1.0, 0.0, 0.0, 2.0, 2), TypeError, "width"),
    (lambda: Pinhole(1.0, 1.0, 0.0, 0.0, 2, 0), ValueError, "height"),
    (lambda: Pinhole(1.0, 1.0, 0.0, 0.0, 2, 2, max_angle=4.0), ValueError, "max_angle"),
    (lambda: Pinhole(1.0, 1.0, 0.0, 0.0, 2, 2, mask=np.ones((3, 2), bool)), ValueError, "mask"),
    (lambda: Mei(1.0, 1.0, 0.0, 0.0, -1.0, width=2, height=2), ValueError, "xi"),
    (lambda: Equirectangular(4, 2, lon_min=1.0, lon_max=0.0), ValueError, "lon_min"),
    (lambda: Equirectangular(4, 2, lat_max=2.0), ValueError, "lat_max"),
    (lambda: Pinhole.from_matrix(np.array([[1.0, 0.1, 0], [0, 1, 0], [0, 0, 1]]), (2, 2)), ValueError, "skew"),
    (lambda: pinhole().project(np.ones((4, 2))), ValueError, "X"),
    (lambda: pinhole().unproject(np.ones((4, 3))), ValueError, "xy"),
    (lambda: pinhole().with_mask(np.ones((2, 2))), ValueError, "mask"),
    (lambda: pinhole().with_max_angle(0.0), ValueError, "max_angle"),
    (lambda: pinhole().scaled(-1.0), ValueError, "sx"),
    (lambda: pinhole().cropped(-1, 0, 10, 10), ValueError, "x0"),
]


@pytest.mark.parametrize("make, error, match", BAD)
def test_bad_input_names_the_argument(make, error, match):
    with pytest.raises(error, match=match):
        make()
