"""The manifest.json schema (patchwrap.data.manifest): every real data folder parses; errors name entry and key."""

from __future__ import annotations

import json

import numpy as np
import pytest

from patchwrap.data.manifest import ManifestError, UnsupportedCameraError, read_manifest

K = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]


@pytest.mark.parametrize("folder", ["kitti_raw", "kitti_object", "nuscenes", "nyu", "kitti360_fisheye",
                                    "matterport3d_erp"])
def test_every_real_manifest_parses(folder):
    from conftest import require_data

    manifest, root = read_manifest(require_data(folder))
    assert len(manifest) >= 1
    for entry in manifest:
        assert (root / entry.image).is_file()
        if entry.camera_model == "pinhole":
            assert entry.pinhole_K().shape == (3, 3) and entry.kind_of_depth == "z"
        else:
            assert entry.kind_of_depth == "distance"
            with pytest.raises(UnsupportedCameraError, match=f"camera model '{entry.camera_model}' has no pinhole K.*"
                                                             "source_camera"):
                entry.pinhole_K()


def test_nuscenes_has_one_K_per_camera():
    from conftest import require_data

    manifest, _ = read_manifest(require_data("nuscenes"))
    focals = {e.image: e.pinhole_K()[0, 0] for e in manifest}
    assert focals["CAM_BACK.jpg"] == pytest.approx(809.22, abs=0.01)
    assert 1250 < focals["CAM_FRONT.jpg"] < 1280


def test_pinhole_camera_block_gives_K(tmp_path):
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps([{"image": "a.png", "camera": {"model": "pinhole", "fx": 500, "fy": 500, "cx": 320,
                                                                "cy": 240}}]))
    manifest, root = read_manifest(tmp_path)
    assert root == tmp_path and np.allclose(manifest[0].pinhole_K(), K)


@pytest.mark.parametrize("entries,message", [
    ([{"image": "a.png", "K": K}, {"image": "b.png", "camera": {"model": "mei", "fx": 1, "fy": 1, "cx": 0, "cy": 0}}],
     "entry 1 (b.png): key 'camera.xi': Field required"),
    ([{"image": "a.png", "K": [[0, 0, 0], [0, 1, 0], [0, 0, 1]]}], "entry 0 (a.png): key 'K': Intrinsics focal"),
    ([{"image": "a.png", "K": [[1, 0], [0, 1]]}], "entry 0 (a.png): key 'K'"),
    ([{"image": "a.png"}], "entry 0 (a.png): give 'K' (3x3) or a 'camera' block"),
    ([{"image": "a.png", "K": K, "depth_kind": "ray"}], "key 'depth_kind'"),
    ([{"image": "a.png", "camera": {"model": "kb", "width": 2, "height": 2}}], "key 'camera'"),
    ([{"K": K}], "entry 0: key 'image': Field required"),
    ({"image": "a.png"}, "non-empty JSON list"),
])
def test_errors_name_the_entry_and_the_key(tmp_path, entries, message):
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps(entries))
    with pytest.raises(ManifestError, match=None) as info:
        read_manifest(path)
    assert message in str(info.value) and str(path) in str(info.value)


def test_bad_json_and_missing_file(tmp_path):
    (tmp_path / "manifest.json").write_text("[{")
    with pytest.raises(ManifestError, match="not valid JSON"):
        read_manifest(tmp_path)
    with pytest.raises(FileNotFoundError):
        read_manifest(tmp_path / "nope.json")


# --- issue 12: every camera model of patchwrap.cameras in a manifest's camera block ---

BLOCKS = {
    "pinhole": {"model": "pinhole", "width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5},
    "opencv": {"model": "opencv", "width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5,
               "k1": -0.1, "k2": 0.01, "p1": 1e-3, "p2": -1e-3},
    "opencv_fisheye": {"model": "opencv_fisheye", "width": 64, "height": 64, "fx": 20.0, "fy": 20.0, "cx": 31.5,
                       "cy": 31.5, "k1": 0.02, "k2": -0.003, "max_angle_deg": 95.0},
    "mei": {"model": "mei", "width": 70, "height": 70, "fx": 66.8, "fy": 66.8, "cx": 35.3, "cy": 34.8, "xi": 2.21,
            "k1": 0.0168, "k2": 1.65, "p1": 4e-4, "p2": 4e-4, "max_angle_deg": 100.0},
    "equirectangular": {"model": "equirectangular", "width": 64, "height": 32},
}


def _write(tmp_path, entries):
    (tmp_path / "manifest.json").write_text(json.dumps(entries))
    return tmp_path


@pytest.mark.parametrize("model", list(BLOCKS))
def test_every_camera_model_parses_and_gives_its_camera(tmp_path, model):
    import cv2

    from patchwrap.cameras import CAMERA_MODELS

    block = BLOCKS[model]
    H, W = block["height"], block["width"]
    mask = np.full((H, W), 255, np.uint8)
    mask[H - 5:] = 0  # an ego car along the bottom rows
    assert cv2.imwrite(str(tmp_path / "mask.png"), mask)
    kind = "z" if model in ("pinhole", "opencv") else "distance"
    _write(tmp_path, [{"image": "a.png", "camera": block, "depth_kind": kind, "valid_mask": "mask.png"},
                      {"image": "b.png", "camera": block}])
    manifest, root = read_manifest(tmp_path)
    entry = manifest[0]
    assert entry.camera_model == model and entry.kind_of_depth == kind
    camera = entry.source_camera(root)
    assert isinstance(camera, CAMERA_MODELS[model]) and camera.image_size == (H, W)
    assert camera.to_dict()["model"] == model
    valid = camera.valid_mask()
    assert not valid[H - 5:].any() and valid[: H - 5].any()  # the mask PNG applied
    assert manifest[1].source_camera(root).valid_mask()[H - 5:].any()  # without the mask those rows are seen
    if model == "pinhole":
        np.testing.assert_allclose(entry.pinhole_K(), camera.pinhole_K())
    else:
        with pytest.raises(UnsupportedCameraError, match="source_camera"):
            entry.pinhole_K()
    with pytest.raises(ManifestError, match=rf"key 'camera.width'/'camera.height'.*is for {W}x{H} images"):
        entry.source_camera(root, image_size=(H + 1, W))
    assert cv2.imwrite(str(tmp_path / "small_mask.png"), np.full((3, 3), 255, np.uint8))
    _write(tmp_path, [{"image": "a.png", "camera": block, "valid_mask": "small_mask.png"}])
    with pytest.raises(ManifestError, match=r"a.png: key 'valid_mask': small_mask.png is 3x3, the camera's images are"):
        read_manifest(tmp_path)[0][0].source_camera(tmp_path)


def test_a_K_entry_and_a_sizeless_pinhole_block_take_the_image_size(tmp_path):
    import cv2

    from patchwrap.cameras import Pinhole

    assert cv2.imwrite(str(tmp_path / "a.png"), np.zeros((48, 64, 3), np.uint8))
    _write(tmp_path, [{"image": "a.png", "K": K},
                      {"image": "a.png", "camera": {"model": "pinhole", "fx": 500, "fy": 500, "cx": 320, "cy": 240}}])
    manifest, root = read_manifest(tmp_path)
    for entry in manifest:
        camera = entry.source_camera(root)  # the size read from the image
        assert isinstance(camera, Pinhole) and camera.image_size == (48, 64) and camera.mask is None
        np.testing.assert_allclose(camera.pinhole_K(), K)
        assert entry.source_camera(root, image_size=(10, 20)).image_size == (10, 20)


@pytest.mark.parametrize("block,message", [
    ({**BLOCKS["mei"], "xi": float("nan")}, "key 'camera.xi': Mei.xi must be a finite number"),
    ({k: v for k, v in BLOCKS["mei"].items() if k != "width"}, "key 'camera.width': Field required"),
    ({k: v for k, v in BLOCKS["opencv_fisheye"].items() if k != "fx"}, "key 'camera.fx': Field required"),
    ({**BLOCKS["opencv_fisheye"], "alpha": 0.1}, "key 'camera.alpha'"),
    ({**BLOCKS["opencv"], "k7": 0.1}, "key 'camera.k7': not a key of camera model 'opencv'"),
    ({**BLOCKS["pinhole"], "fx": -5.0}, "key 'camera.fx': Pinhole.fx must be a focal length > 0"),
    ({**BLOCKS["pinhole"], "fy": "500"}, "key 'camera.fy': Pinhole.fy must be a real number"),
    ({**BLOCKS["opencv"], "k1": -2.0}, "key 'camera': OpenCV distortion"),
    ({**BLOCKS["opencv_fisheye"], "max_angle_deg": 300.0}, "key 'camera.max_angle_deg'"),
    ({**BLOCKS["equirectangular"], "width": 64.5}, "key 'camera.width'"),
    ({**BLOCKS["equirectangular"], "lat_min_deg": 10.0, "lat_max_deg": 5.0}, "key 'camera.lat_min_deg'"),
    ("mei", "key 'camera': Input should be a valid dictionary"),
])
def test_bad_camera_blocks_name_the_key(tmp_path, block, message):
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps([{"image": "a.png", "K": K}, {"image": "b.png", "camera": block}]))
    with pytest.raises(ManifestError) as info:
        read_manifest(path)
    assert f"{path}: entry 1 (b.png): {message}" in str(info.value)


def test_K_and_a_camera_block_must_agree(tmp_path):
    block = {"model": "pinhole", "width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 320, "cy": 240}
    _write(tmp_path, [{"image": "a.png", "K": K, "camera": block}])
    assert read_manifest(tmp_path)[0][0].pinhole_K()[0, 0] == 500
    _write(tmp_path, [{"image": "a.png", "K": K, "camera": {**block, "fx": 400}}])
    with pytest.raises(ManifestError, match="entry 0 .*'K' and the pinhole camera block differ"):
        read_manifest(tmp_path)
    _write(tmp_path, [{"image": "a.png", "K": K, "camera": BLOCKS["mei"]}])
    with pytest.raises(ManifestError, match="'K' and a 'mei' camera block contradict"):
        read_manifest(tmp_path)
