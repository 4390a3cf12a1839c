"""The manifest.json schema (patchwrap.manifest): every real data folder parses; errors name entry and key."""

from __future__ import annotations

import json

import numpy as np
import pytest

from patchwrap.manifest import ManifestError, UnsupportedCameraError, read_manifest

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
            with pytest.raises(UnsupportedCameraError, match=f"camera model '{entry.camera_model}' is not supported "
                                                             "yet: only pinhole"):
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
