"""Camera files (patchwrap/cameras/files.py): COLMAP cameras.txt, ROS / OpenCV / JSON calibrations, KITTI-360 yaml.

Every camera read is checked by projecting rays and comparing with an independent reference: cv2.projectPoints,
cv2.fisheye.projectPoints or the Kannala-Brandt formula, under patchwrap's pixel convention (pixel centres at
integer coordinates; COLMAP's principal point is 0.5 px larger).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from patchwrap.cameras import camera_from_dict
from patchwrap.cameras.files import (
    read_camera_file,
    read_colmap_camera,
    read_colmap_cameras,
    read_kitti360_calibration,
    read_opencv_calibration,
)


def rays(max_deg: float) -> np.ndarray:
    """Unit rays from the axis out to max_deg off axis, all around it (N, 3)."""
    theta = np.radians(np.linspace(0.0, max_deg, 9))
    phi = np.linspace(0.0, 2 * np.pi, 13)[:-1]
    t, f = (a.ravel() for a in np.meshgrid(theta, phi))
    return np.stack([np.sin(t) * np.cos(f), np.sin(t) * np.sin(f), np.cos(t)], axis=-1)


def project(camera, X: np.ndarray) -> np.ndarray:
    xy, valid = camera.project(X)
    assert np.all(valid), f"rays unexpectedly invalid for {camera.model}"
    return np.asarray(xy)


def cv_project(K: np.ndarray, D, X: np.ndarray) -> np.ndarray:
    xy, _ = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.asarray(D, dtype=np.float64))
    return xy.reshape(-1, 2)


def kb_project(fx: float, fy: float, cx: float, cy: float, k, X: np.ndarray) -> np.ndarray:
    """Kannala-Brandt, written out: theta_d = theta (1 + k1 theta^2 + ... + k4 theta^8)."""
    k = list(k) + [0.0] * (4 - len(k))
    r = np.hypot(X[:, 0], X[:, 1])
    theta = np.arctan2(r, X[:, 2])
    theta_d = theta * (1 + k[0] * theta**2 + k[1] * theta**4 + k[2] * theta**6 + k[3] * theta**8)
    scale = np.where(r > 0, theta_d / np.where(r > 0, r, 1.0), 1.0)
    return np.stack([fx * scale * X[:, 0] + cx, fy * scale * X[:, 1] + cy], axis=-1)


def K_of(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------------------------
# COLMAP cameras.txt

COLMAP_TEXT = """\
# Camera list with one line of data per camera:
#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]
# Number of cameras: 9
1 SIMPLE_PINHOLE 640 480 500 320.5 240.5
2 PINHOLE 1242 375 721.5377 721.5377 610.0593 173.354
3 SIMPLE_RADIAL 3072 2304 2559.68 1536 1152 -0.0204997
4 RADIAL 1600 1200 1300.5 800.5 600.5 -0.05 0.01
5 OPENCV 1920 1080 1400.2 1401.7 960.3 540.8 -0.12 0.03 0.0004 -0.0002
6 FULL_OPENCV 1920 1080 1400.2 1401.7 960.3 540.8 -0.12 0.03 0.0004 -0.0002 0.001 0.02 -0.004 0.0005
7 OPENCV_FISHEYE 1280 1024 400.5 401.5 640.5 512.5 0.05 -0.01 0.002 -0.0003
8 SIMPLE_RADIAL_FISHEYE 800 800 300 400.5 400.5 0.02
9 RADIAL_FISHEYE 800 800 300 400.5 400.5 0.02 -0.003
"""

# camera id -> (patchwrap model, width, height, reference projection of rays X under patchwrap's convention)
COLMAP_EXPECTED = {
    1: ("pinhole", 640, 480, lambda X: cv_project(K_of(500, 500, 320, 240), [], X)),
    2: ("pinhole", 1242, 375, lambda X: cv_project(K_of(721.5377, 721.5377, 609.5593, 172.854), [], X)),
    3: ("opencv", 3072, 2304, lambda X: cv_project(K_of(2559.68, 2559.68, 1535.5, 1151.5), [-0.0204997, 0, 0, 0], X)),
    4: ("opencv", 1600, 1200, lambda X: cv_project(K_of(1300.5, 1300.5, 800, 600), [-0.05, 0.01, 0, 0], X)),
    5: ("opencv", 1920, 1080, lambda X: cv_project(K_of(1400.2, 1401.7, 959.8, 540.3), [-0.12, 0.03, 0.0004, -0.0002], X)),
    6: ("opencv", 1920, 1080, lambda X: cv_project(K_of(1400.2, 1401.7, 959.8, 540.3),
                                                    [-0.12, 0.03, 0.0004, -0.0002, 0.001, 0.02, -0.004, 0.0005], X)),
    7: ("opencv_fisheye", 1280, 1024, lambda X: kb_project(400.5, 401.5, 640, 512, [0.05, -0.01, 0.002, -0.0003], X)),
    8: ("opencv_fisheye", 800, 800, lambda X: kb_project(300, 300, 400, 400, [0.02], X)),
    9: ("opencv_fisheye", 800, 800, lambda X: kb_project(300, 300, 400, 400, [0.02, -0.003], X)),
}


@pytest.fixture
def colmap_file(tmp_path: Path) -> Path:
    path = tmp_path / "cameras.txt"
    path.write_text(COLMAP_TEXT)
    return path


def test_colmap_principal_point_moves_by_half_a_pixel(colmap_file: Path) -> None:
    """COLMAP's top-left pixel centre is (0.5, 0.5): its cx = 320.5 is patchwrap's 320, the axis lands there."""
    camera = read_colmap_cameras(colmap_file)[1]
    xy = project(camera, np.array([[0.0, 0.0, 1.0], [0.2, -0.1, 1.0]]))
    np.testing.assert_allclose(xy, [[320.0, 240.0], [420.0, 190.0]], atol=1e-9)


@pytest.mark.parametrize("camera_id", sorted(COLMAP_EXPECTED))
def test_colmap_models_project_as_their_reference(colmap_file: Path, camera_id: int) -> None:
    cameras = read_colmap_cameras(colmap_file)
    assert sorted(cameras) == sorted(COLMAP_EXPECTED)
    model, width, height, reference = COLMAP_EXPECTED[camera_id]
    camera = cameras[camera_id]
    assert (camera.model, camera.width, camera.height) == (model, width, height)
    X = rays(40.0 if model != "opencv_fisheye" else 80.0)
    np.testing.assert_allclose(project(camera, X), reference(X), atol=1e-6)


def test_colmap_fisheye_matches_cv2_fisheye(colmap_file: Path) -> None:
    camera = read_colmap_cameras(colmap_file)[7]
    X = rays(80.0)
    expected, _ = cv2.fisheye.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K_of(400.5, 401.5, 640, 512),
                                            np.array([0.05, -0.01, 0.002, -0.0003]))
    np.testing.assert_allclose(project(camera, X), expected.reshape(-1, 2), atol=1e-6)


def test_colmap_one_camera_by_spec(colmap_file: Path, tmp_path: Path) -> None:
    camera = read_colmap_camera(f"{colmap_file}:5")
    np.testing.assert_allclose(project(camera, rays(30.0)), COLMAP_EXPECTED[5][3](rays(30.0)), atol=1e-6)
    single = tmp_path / "single.txt"
    single.write_text("# one camera\n3 PINHOLE 100 50 80 80 50 25\n")
    assert read_colmap_camera(single).principal_point == pytest.approx((49.5, 24.5))
    assert read_colmap_camera(f"{single}:3").principal_point == pytest.approx((49.5, 24.5))
    with pytest.raises(ValueError, match=r"holds 9 COLMAP cameras \(ids 1, 2, 3, 4, 5, 6, 7, 8, 9\); choose one as .*:ID"):
        read_colmap_camera(colmap_file)
    with pytest.raises(ValueError, match=r"has no COLMAP camera 12 \(ids: 1, 2, 3"):
        read_colmap_camera(f"{colmap_file}:12")
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        read_colmap_camera(f"{tmp_path / 'missing.txt'}:1")


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("1 FOV 640 480 500 500 320 240 0.9", r"line 2: COLMAP camera model 'FOV' is not supported \(supported: SIMPLE_PINHOLE"),
        ("1 THIN_PRISM_FISHEYE 640 480 1 1 1 1 0 0 0 0 0 0 0 0", r"'THIN_PRISM_FISHEYE' is not supported.*RADIAL_FISHEYE"),
        ("1 PINHOLE 640 480 500 500 320", r"line 2: PINHOLE takes 4 parameters \(fx, fy, cx, cy\), got 3"),
        ("1 PINHOLE 640.5 480 500 500 320 240", r"line 2: CAMERA_ID, WIDTH and HEIGHT must be integers"),
        ("1 PINHOLE 640 480 500 five 320 240", r"line 2: PINHOLE parameters must be numbers"),
        ("1 PINHOLE 640", r"line 2: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS\.\.\.'"),
        ("1 PINHOLE 640 480 -500 500 320 240", r"line 2 \(camera 1, PINHOLE\): "),
    ],
)
def test_colmap_bad_lines_name_the_line_and_the_problem(tmp_path: Path, line: str, message: str) -> None:
    path = tmp_path / "cameras.txt"
    path.write_text(f"# header\n{line}\n")
    with pytest.raises(ValueError, match=message):
        read_colmap_cameras(path)


def test_colmap_duplicate_id_and_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "cameras.txt"
    path.write_text("1 PINHOLE 64 48 50 50 32 24\n1 PINHOLE 64 48 50 50 32 24\n")
    with pytest.raises(ValueError, match=r"line 2: camera id 1 appears twice"):
        read_colmap_cameras(path)
    with pytest.raises(FileNotFoundError, match=r"COLMAP cameras file not found: .*nope\.txt"):
        read_colmap_cameras(tmp_path / "nope.txt")


# ---------------------------------------------------------------------------------------------
# ROS camera_info, OpenCV FileStorage and JSON calibrations

ROS_PLUMB_BOB = """\
image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [423.3218, 0.0, 314.8027, 0.0, 424.1093, 240.5128, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.3328, 0.1169, 1e-05, -0.00087, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [358.1, 0.0, 314.2, 0.0, 0.0, 395.7, 240.9, 0.0, 0.0, 0.0, 1.0, 0.0]
"""
ROS_K = K_of(423.3218, 424.1093, 314.8027, 240.5128)
ROS_D = [-0.3328, 0.1169, 1e-05, -0.00087, 0.0]

ROS_EQUIDISTANT = """\
image_width: 1280
image_height: 800
camera_name: fisheye_front
camera_matrix:
  rows: 3
  cols: 3
  data: [380.5, 0, 639.2, 0, 381.25, 399.7, 0, 0, 1]
distortion_model: equidistant
distortion_coefficients:
  rows: 1
  cols: 4
  data: [0.0291, -0.0112, 0.0026, -0.0004]
"""


def test_ros_plumb_bob_projects_as_cv2(tmp_path: Path) -> None:
    """Also reads 1e-05, which YAML 1.1 (PyYAML) leaves a string for want of a dot."""
    path = tmp_path / "camera_info.yaml"
    path.write_text(ROS_PLUMB_BOB)
    camera = read_opencv_calibration(path)
    assert (camera.model, camera.width, camera.height) == ("opencv", 640, 480)
    X = rays(35.0)
    np.testing.assert_allclose(project(camera, X), cv_project(ROS_K, ROS_D, X), atol=1e-6)


def test_ros_equidistant_is_kannala_brandt(tmp_path: Path) -> None:
    path = tmp_path / "fisheye.yaml"
    path.write_text(ROS_EQUIDISTANT)
    camera = read_opencv_calibration(path)
    assert (camera.model, camera.width, camera.height) == ("opencv_fisheye", 1280, 800)
    X = rays(85.0)
    expected, _ = cv2.fisheye.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                            K_of(380.5, 381.25, 639.2, 399.7), np.array([0.0291, -0.0112, 0.0026, -0.0004]))
    np.testing.assert_allclose(project(camera, X), expected.reshape(-1, 2), atol=1e-6)


# The layout of OpenCV 4's calibration sample output (out_camera_data.yml).
OPENCV4_CALIBRATION = """\
%YAML:1.0
---
calibration_time: "Mon 01 Jan 2024 12:00:00 CET"
nr_of_frames: 25
image_width: 640
image_height: 480
board_width: 9
board_height: 6
square_size: 25.
flags: 0
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 6.5750000000000000e+02, 0., 3.1950000000000000e+02, 0.,
       6.5825000000000000e+02, 2.3975000000000000e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 5
   cols: 1
   dt: d
   data: [ -4.2000000000000004e-01, 2.1000000000000002e-01,
       1.2000000000000000e-03, -2.9999999999999997e-04,
       5.0000000000000003e-02 ]
avg_reprojection_error: 2.1000000000000002e-01
"""


def test_opencv_filestorage_yaml(tmp_path: Path) -> None:
    """Written by cv2.FileStorage itself (a '%YAML' header, !!opencv-matrix nodes), and OpenCV 4's '%YAML:1.0' text."""
    K = K_of(1100.25, 1099.75, 955.5, 541.25)
    D = np.array([[-0.21], [0.045], [0.0007], [-0.0011], [-0.003]])
    path = tmp_path / "calibration.yml"
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", 1920)
    storage.write("image_height", 1080)
    storage.write("camera_matrix", K)
    storage.write("distortion_coefficients", D)
    storage.write("avg_reprojection_error", 0.21)
    storage.release()
    assert path.read_text().startswith("%YAML") and "!!opencv-matrix" in path.read_text()
    camera = read_opencv_calibration(path)
    assert (camera.model, camera.width, camera.height) == ("opencv", 1920, 1080)
    X = rays(35.0)
    np.testing.assert_allclose(project(camera, X), cv_project(K, D, X), atol=1e-6)

    opencv4 = tmp_path / "out_camera_data.yml"
    opencv4.write_text(OPENCV4_CALIBRATION)
    camera = read_opencv_calibration(opencv4)
    assert (camera.model, camera.width, camera.height) == ("opencv", 640, 480)
    expected = cv_project(K_of(657.5, 658.25, 319.5, 239.75), [-0.42, 0.21, 0.0012, -0.0003, 0.05], X)
    np.testing.assert_allclose(project(camera, X), expected, atol=1e-6)

    fisheye = tmp_path / "fisheye.yml"
    storage = cv2.FileStorage(str(fisheye), cv2.FILE_STORAGE_WRITE)
    storage.write("width", 1280)
    storage.write("height", 960)
    storage.write("K", K_of(350.0, 350.5, 640.25, 480.75))
    storage.write("D", np.array([[0.01], [-0.002], [0.0003], [-0.00004]]))
    storage.write("distortion_model", "fisheye")
    storage.release()
    camera = read_opencv_calibration(fisheye)
    assert (camera.model, camera.width, camera.height) == ("opencv_fisheye", 1280, 960)
    X = rays(85.0)
    np.testing.assert_allclose(project(camera, X), kb_project(350.0, 350.5, 640.25, 480.75, [0.01, -0.002, 0.0003, -0.00004], X),
                               atol=1e-6)


def test_json_calibrations(tmp_path: Path) -> None:
    K = K_of(900.0, 901.0, 640.5, 360.25)
    D = [-0.3, 0.12, 0.001, -0.0005, -0.02, 0.05, 0.01, -0.004]
    path = tmp_path / "rational.json"
    path.write_text(json.dumps({"K": K.tolist(), "dist_coeffs": D, "width": 1280, "height": 720}))
    camera = read_opencv_calibration(path)
    assert camera.model == "opencv"
    X = rays(35.0)
    np.testing.assert_allclose(project(camera, X), cv_project(K, D, X), atol=1e-6)

    flat = tmp_path / "pinhole.json"
    flat.write_text(json.dumps({"camera_matrix": K.ravel().tolist(), "image_width": 1280, "image_height": 720}))
    camera = read_opencv_calibration(flat)
    assert (camera.model, camera.width, camera.height) == ("pinhole", 1280, 720)
    np.testing.assert_allclose(project(camera, X), cv_project(K, [], X), atol=1e-9)

    fisheye = tmp_path / "fisheye.json"
    fisheye.write_text(json.dumps({"model": "fisheye", "K": K.tolist(), "D": [0.02, 0.0, 0.0, 0.0], "width": 1280,
                                   "height": 720}))
    camera = read_opencv_calibration(fisheye)
    assert camera.model == "opencv_fisheye"
    X = rays(85.0)
    np.testing.assert_allclose(project(camera, X), kb_project(900.0, 901.0, 640.5, 360.25, [0.02], X), atol=1e-6)


K_LIST = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ({"K": K_LIST, "D": [0.1, 0.0, 0.0, 0.0, 0.0]},
         r"has no image size: give image_width and image_height \(or width and height\)"),
        ({"K": K_LIST, "D": [0.1, 0.0, 0.0, 0.0, 0.0], "width": 640},
         r"has no image size: give image_width and image_height.*none of image_height, height"),
        ({"K": K_LIST, "width": 640.5, "height": 480}, r"width must be a positive integer number of pixels, got 640\.5"),
        ({"D": [0.1, 0.0, 0.0, 0.0], "width": 640, "height": 480}, r"has no camera matrix: give one of camera_matrix, K"),
        ({"K": [[500.0, 2.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]], "width": 640, "height": 480},
         r"K has skew 2\.0 at row 0, column 1"),
        ({"K": K_LIST[:2], "width": 640, "height": 480}, r"K must be a 3x3 matrix \(9 numbers\), got 6"),
        ({"K": K_LIST, "D": [0.1] * 6, "width": 640, "height": 480}, r"D must hold 4, 5, 8, 12 or 14 numbers in OpenCV's order"),
        ({"K": K_LIST, "D": [0.1] * 5, "model": "fisheye", "width": 640, "height": 480},
         r"D of a fisheye \(Kannala-Brandt\) camera must hold 4 numbers k1\.\.k4, got 5"),
        ({"K": K_LIST, "D": [0.1] * 4, "distortion_model": "unified", "width": 640, "height": 480},
         r"distortion_model 'unified' is not supported \(radial-tangential: plumb_bob"),
        ({"K": K_LIST, "D": [0.0] * 8 + [0.001, 0, 0, 0], "width": 640, "height": 480}, r"D has thin-prism or tilt terms"),
        ({"K": {"rows": 3, "cols": 3, "data": [500.0, 0, 320, 0, 500, 240, 0, 0]}, "width": 640, "height": 480},
         r"K says rows=3, cols=3 but its data holds 8 numbers"),
        ({"K": K_LIST, "D": [0.1, "x", 0, 0], "width": 640, "height": 480}, r"D must be a finite number, got 'x'"),
    ],
)
def test_bad_calibrations_say_what_is_wrong(tmp_path: Path, content: dict, message: str) -> None:
    path = tmp_path / "calib.json"
    path.write_text(json.dumps(content))
    with pytest.raises(ValueError, match=message):
        read_opencv_calibration(path)


def test_calibration_file_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"OpenCV calibration not found: .*absent\.yaml"):
        read_opencv_calibration(tmp_path / "absent.yaml")
    broken = tmp_path / "broken.json"
    broken.write_text('{"K": [1, 2,')
    with pytest.raises(ValueError, match=r"broken\.json is not valid JSON"):
        read_opencv_calibration(broken)
    storage = tmp_path / "broken.yml"
    storage.write_text("%YAML:1.0\n---\ncamera_matrix: [1, 2\nwidth: {\n")
    with pytest.raises(ValueError, match=r"broken\.yml is not a valid OpenCV FileStorage YAML"):
        read_opencv_calibration(storage)


# ---------------------------------------------------------------------------------------------
# KITTI-360 fisheye (MEI)

# KITTI-360 calibration/image_02.yaml, in the file's own layout; the values are those of the KITTI-360 fisheye
# manifest camera (/work/shared/data/kitti360_fisheye/manifest.json).
KITTI360_IMAGE_02 = """\
%YAML:1.0
---
model_type: MEI
camera_name: image_02
image_width: 1400
image_height: 1400
mirror_parameters:
   xi: 2.2134047507854890e+00
distortion_parameters:
   k1: 1.6798235660113680e-02
   k2: 1.6548773243373522e+00
   p1: 4.2223943394772046e-04
   p2: 4.2462134260997584e-04
projection_parameters:
   gamma1: 1.3363220825849971e+03
   gamma2: 1.3357883350012958e+03
   u0: 7.1694323510126321e+02
   v0: 7.0576498308221585e+02
"""


@pytest.fixture
def kitti360_file(tmp_path: Path) -> Path:
    path = tmp_path / "image_02.yaml"
    path.write_text(KITTI360_IMAGE_02)
    return path


def test_kitti360_equals_the_manifest_camera(kitti360_file: Path) -> None:
    from conftest import require_data

    manifest = json.loads((require_data("kitti360_fisheye") / "manifest.json").read_text())
    expected = camera_from_dict(manifest[0]["camera"])
    camera = read_kitti360_calibration(kitti360_file, max_angle_deg=100.0)
    assert camera.model == expected.model == "mei"
    assert camera.image_size == expected.image_size == (1400, 1400)
    assert camera.max_angle == pytest.approx(expected.max_angle, abs=1e-12)
    X = rays(110.0)
    xy, valid = camera.project(X)
    xy_expected, valid_expected = expected.project(X)
    np.testing.assert_array_equal(valid, valid_expected)
    assert valid.sum() == (np.degrees(np.arccos(X[:, 2])) <= 100.0 + 1e-9).sum()
    np.testing.assert_allclose(np.asarray(xy)[valid], np.asarray(xy_expected)[valid], rtol=0, atol=1e-9)


def test_kitti360_parameters_and_angle_limit(kitti360_file: Path) -> None:
    camera = read_kitti360_calibration(kitti360_file)
    assert (camera.fx, camera.fy) == (1336.3220825849971, 1335.7883350012958)
    assert (camera.cx, camera.cy) == (716.94323510126321, 705.76498308221585)
    assert (camera.xi, camera.k1, camera.k2, camera.p1, camera.p2) == (
        2.213404750785489, 0.01679823566011368, 1.6548773243373522, 0.00042223943394772046, 0.00042462134260997584)
    fold = math.acos(-1.0 / camera.xi)
    assert math.radians(100.0) < camera.max_angle <= fold + 1e-12
    assert read_kitti360_calibration(kitti360_file, max_angle_deg=100.0).max_angle == pytest.approx(math.radians(100.0))
    xy, valid = camera.project(np.array([[0.0, 0.0, 1.0]]))
    assert bool(valid[0]) and np.allclose(xy, [[716.94323510126321, 705.76498308221585]], atol=1e-9)


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("model_type: MEI", "model_type: KANNALA_BRANDT", r"model_type must be 'MEI' \(KITTI-360's fisheye yaml\), got 'KANN"),
        ("   xi: 2.2134047507854890e+00\n", "   chi: 2.2\n", r"mirror_parameters has no xi"),
        ("   u0: 7.1694323510126321e+02", "   u0: left", r"projection_parameters\.u0 must be a finite number, got 'left'"),
        ("image_height: 1400\n", "", r"has no image size: give image_width and image_height; none of image_height"),
    ],
)
def test_kitti360_bad_files(tmp_path: Path, old: str, new: str, message: str) -> None:
    assert old in KITTI360_IMAGE_02
    path = tmp_path / "image_02.yaml"
    path.write_text(KITTI360_IMAGE_02.replace(old, new))
    with pytest.raises(ValueError, match=message):
        read_kitti360_calibration(path)
    with pytest.raises(FileNotFoundError, match="KITTI-360 calibration not found"):
        read_kitti360_calibration(tmp_path / "image_03.yaml")


# ---------------------------------------------------------------------------------------------
# read_camera_file: one entry point, told apart by content

FISHEYE_DICT = {"model": "opencv_fisheye", "width": 1280, "height": 800, "fx": 380.5, "fy": 381.25, "cx": 639.2,
                "cy": 399.7, "k1": 0.0291, "k2": -0.0112, "k3": 0.0026, "k4": -0.0004}


def test_read_camera_file_dispatches_by_content(tmp_path: Path, colmap_file: Path, kitti360_file: Path) -> None:
    ros = tmp_path / "camera_info.yaml"
    ros.write_text(ROS_EQUIDISTANT)
    plain_json = tmp_path / "camera.json"
    plain_json.write_text(json.dumps(FISHEYE_DICT))
    plain_yaml = tmp_path / "camera.yaml"
    plain_yaml.write_text("".join(f"{k}: {v}\n" for k, v in FISHEYE_DICT.items()).replace("-0.0004", "-4e-4"))
    expected = camera_from_dict(FISHEYE_DICT).to_dict()
    assert read_camera_file(ros).to_dict() == read_opencv_calibration(ros).to_dict() == expected
    assert read_camera_file(plain_json).to_dict() == expected
    assert read_camera_file(plain_yaml).to_dict() == expected
    assert read_camera_file(kitti360_file).to_dict() == read_kitti360_calibration(kitti360_file).to_dict()
    assert read_camera_file(colmap_file, camera_id=7).to_dict() == read_colmap_cameras(colmap_file)[7].to_dict()
    with pytest.raises(ValueError, match=r"holds 9 COLMAP cameras .*; choose one with camera_id"):
        read_camera_file(colmap_file)
    with pytest.raises(ValueError, match=r"camera_id=2 applies to a COLMAP cameras\.txt only"):
        read_camera_file(plain_json, camera_id=2)


def test_read_camera_file_refuses_other_files(tmp_path: Path) -> None:
    unknown = tmp_path / "other.json"
    unknown.write_text(json.dumps({"focal": 500, "size": [640, 480]}))
    with pytest.raises(ValueError, match=r"not a camera file this reader knows \(keys: 'focal', 'size'\); accepted: a patchwrap"):
        read_camera_file(unknown)
    text = tmp_path / "notes.txt"
    text.write_text("focal length about 500 px\n")
    with pytest.raises(ValueError, match=r"does not hold a mapping of keys \(got str\); accepted: .*COLMAP cameras\.txt"):
        read_camera_file(text)
    bad_value = tmp_path / "bad_value.json"
    bad_value.write_text(json.dumps({**FISHEYE_DICT, "fx": "wide"}))
    with pytest.raises(ValueError, match=r"bad_value\.json: .*fx.*'wide'"):
        read_camera_file(bad_value)
    bad_model = tmp_path / "bad.json"
    bad_model.write_text(json.dumps({**FISHEYE_DICT, "model": "fisheye62"}))
    with pytest.raises(ValueError, match=r"bad\.json: "):
        read_camera_file(bad_model)
    with pytest.raises(FileNotFoundError, match=r"camera file not found: .*gone\.yaml"):
        read_camera_file(tmp_path / "gone.yaml")
