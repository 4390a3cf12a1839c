"""patchwrap.evals.datasets: every reader on small files written in its real layout, and the manifests of ../shared/data."""

from __future__ import annotations

import hashlib
import json
import math

import cv2
import numpy as np
import pytest
from conftest import SHARED_DATA, require_data

from patchwrap.evals.datasets import NYU_K, Cityscapes, KITTIEigen, ManifestDataset, NYUv2

RGB = (np.arange(4 * 6 * 3) % 256).astype(np.uint8).reshape(4, 6, 3)


def write_rgb(path, rgb=RGB):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def write_u16(path, values):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.asarray(values, np.uint16))


def test_kitti_eigen_layout(tmp_path):
    raw, gt = tmp_path / "raw", tmp_path / "depth"
    drive = "2011_09_26_drive_0002_sync"
    write_rgb(raw / "2011_09_26" / drive / "image_02" / "data" / "0000000069.png")
    write_rgb(raw / "2011_09_26" / drive / "image_02" / "data" / "0000000070.png")
    (raw / "2011_09_26" / "calib_cam_to_cam.txt").write_text(
        "calib_time: 09-Jan-2012\nP_rect_02: 7.215377e+02 0 6.095593e+02 4.485728e+01 0 7.215377e+02 1.728540e+02 "
        "2.163791e-01 0 0 1 2.745884e-03\n")
    depth = np.zeros((4, 6), np.uint16)
    depth[1, 2] = 256
    write_u16(gt / "val" / drive / "proj_depth" / "groundtruth" / "image_02" / "0000000069.png", depth)
    split = tmp_path / "eigen_test_files.txt"
    split.write_text(f"2011_09_26/{drive}/image_02/data/0000000069.png x 721.5377\n"
                     f"2011_09_26/{drive} 70 l\n")
    ds = KITTIEigen(raw, gt, split)
    assert len(ds) == 1 and ds.skipped == [f"{drive}/0000000070"]
    item = ds[0]
    assert item["depth"][1, 2] == 1.0 and item["depth"].sum() == 1.0  # 256 -> 1.0 m
    assert np.array_equal(item["image"], RGB)
    assert item["K"][0, 0] == pytest.approx(721.5377) and item["K"][1, 2] == pytest.approx(172.854)
    fp = ds.fingerprint()
    assert fp["type"] == "KITTIEigen" and fp["names"] == [f"{drive}/0000000069"] and fp["count"] == 1
    assert fp["raw_root"] == str(raw.resolve()) and fp["depth_root"] == str(gt.resolve())


def test_kitti_reader_takes_k_from_the_core_calibration_reader(tmp_path, monkeypatch):
    import patchwrap.cameras.files
    import patchwrap.evals.datasets as datasets

    assert datasets.read_kitti_calib is patchwrap.cameras.files.read_kitti_calibration  # one reader, the old name kept
    seen = []

    def spy(path, camera="02"):
        seen.append(path)
        return patchwrap.cameras.files.read_kitti_calibration(path, camera)

    monkeypatch.setattr(datasets, "read_kitti_calibration", spy)
    raw, gt = tmp_path / "raw", tmp_path / "depth"
    drive = "2011_09_26_drive_0002_sync"
    write_rgb(raw / "2011_09_26" / drive / "image_02" / "data" / "0000000069.png")
    (raw / "2011_09_26" / "calib_cam_to_cam.txt").write_text(
        "P_rect_02: 700 0 300 44.8 0 710 170 0.2 0 0 1 0.003\n")
    write_u16(gt / drive / "proj_depth" / "groundtruth" / "image_02" / "0000000069.png", np.ones((4, 6)))
    (tmp_path / "split.txt").write_text(f"2011_09_26/{drive} 69 l\n")
    ds = KITTIEigen(raw, gt, tmp_path / "split.txt")
    np.testing.assert_allclose(ds[0]["K"], [[700, 0, 300], [0, 710, 170], [0, 0, 1]])
    ds[0]
    assert seen == [raw / "2011_09_26" / "calib_cam_to_cam.txt"]  # read once per calibration file


def test_nyu_bts_layout(tmp_path):
    write_rgb(tmp_path / "bathroom" / "rgb_00045.jpg")
    write_u16(tmp_path / "bathroom" / "sync_depth_00045.png", np.full((4, 6), 1000))
    write_rgb(tmp_path / "bathroom" / "rgb_00046.jpg")  # no depth: skipped
    ds = NYUv2(tmp_path)
    assert len(ds) == 1 and ds.skipped == ["bathroom/rgb_00046.jpg"]
    item = ds[0]
    assert ds.names() == [item["name"]] == ["bathroom/rgb_00045"]
    assert (item["depth"] == 1.0).all()  # 1000 -> 1.0 m
    assert np.array_equal(item["K"], NYU_K)
    (tmp_path / "split.txt").write_text("bathroom/rgb_00045.jpg bathroom/sync_depth_00045.png 518.8579\n")
    assert len(NYUv2(tmp_path, tmp_path / "split.txt")) == 1


def test_cityscapes_layout(tmp_path):
    name = "frankfurt_000000_000294"
    write_rgb(tmp_path / "leftImg8bit" / "val" / "frankfurt" / f"{name}_leftImg8bit.png")
    disp = np.array([[257, 0, 1, 513, 2, 257]] * 4)
    write_u16(tmp_path / "disparity" / "val" / "frankfurt" / f"{name}_disparity.png", disp)
    cam = {"extrinsic": {"baseline": 0.209313}, "intrinsic": {"fx": 2262.52, "fy": 2265.30, "u0": 1096.98, "v0": 513.137}}
    path = tmp_path / "camera" / "val" / "frankfurt" / f"{name}_camera.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(cam))
    item = Cityscapes(tmp_path, "val")[0]
    bf = 0.209313 * 2262.52
    assert item["depth"][0, 0] == pytest.approx(bf)  # p = 257: d = 1 -> baseline fx metres
    assert item["depth"][0, 3] == pytest.approx(bf / 2)  # p = 513: d = 2
    assert item["depth"][0, 1] == 0 and item["depth"][0, 2] == 0  # p <= 1: invalid
    assert item["depth"][0, 4] == pytest.approx(bf * 256)  # p = 2: d = 1/256
    assert item["K"][0, 2] == pytest.approx(1096.98)


def test_missing_and_unreadable_files_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="manifest"):
        ManifestDataset(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps([{"image": "a.png", "depth": "a_d.png", "depth_scale": 256,
                                                        "K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}]))
    ds = ManifestDataset(tmp_path)
    with pytest.raises(FileNotFoundError, match="a.png"):
        ds[0]
    (tmp_path / "a.png").write_text("not an image")
    with pytest.raises(ValueError, match="cannot read image .*a.png"):
        ds[0]
    with pytest.raises(FileNotFoundError, match="Cityscapes images not found"):
        Cityscapes(tmp_path, "val")


@pytest.mark.parametrize("name", ["kitti_raw", "kitti_object", "nuscenes", "nyu"])
def test_manifest_dataset_reads_every_shared_manifest(name):
    folder = require_data(name)
    ds = ManifestDataset(folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert len(ds) == len(manifest) > 0
    for item, entry in zip(ds, manifest):
        raw = cv2.imread(str(SHARED_DATA / name / entry["depth"]), cv2.IMREAD_UNCHANGED)
        assert item["image"].shape[:2] == item["depth"].shape == raw.shape
        assert item["image"].dtype == np.uint8 and item["depth"].dtype == np.float32
        np.testing.assert_allclose(item["depth"], raw / entry["depth_scale"], rtol=1e-6)
        assert (item["depth"] > 0).any()
        np.testing.assert_allclose(item["K"], entry["K"])
    fp = ds.fingerprint()
    assert fp["names"] == [item["name"] for item in ds] == ds.names()
    assert fp["count"] == len(manifest) and fp["root"] == str(folder.resolve()) and len(fp["manifest_sha256"]) == 64


# --- issue 12: manifests of any camera ---

@pytest.mark.parametrize("name,model,masked", [("kitti360_fisheye", "mei", True), ("matterport3d_erp", "equirectangular",
                                                                                    False)])
def test_manifest_dataset_gives_the_camera_of_non_pinhole_frames(name, model, masked):
    folder = require_data(name)
    ds = ManifestDataset(folder)
    entry = json.loads((folder / "manifest.json").read_text())[0]
    item = ds[0]
    camera = item["camera"]
    assert camera.model == model and "K" not in item and item["depth_kind"] == "distance"
    assert camera.image_size == item["depth"].shape == item["image"].shape[:2]
    raw = cv2.imread(str(folder / entry["depth"]), cv2.IMREAD_UNCHANGED) / entry["depth_scale"]
    valid = camera.valid_mask()
    assert not item["depth"][~valid].any()  # no ground truth where the camera sees nothing
    np.testing.assert_allclose(item["depth"][valid], raw[valid], rtol=1e-6)
    if masked:  # KITTI-360: the ego car of valid_mask.png and the image circle (100 degrees) are removed
        mask = cv2.imread(str(folder / entry["valid_mask"]), cv2.IMREAD_UNCHANGED) > 0
        assert camera.mask is not None and np.array_equal(camera.mask, mask)
        assert valid.sum() < mask.sum() and not valid[~mask].any()
        assert (raw[~mask] > 0).any()  # the LiDAR did hit the ego car: those points are dropped
        assert math.isclose(math.degrees(camera.max_angle), 100.0)
    else:  # the full panorama: every pixel, wrapping at the seam
        assert camera.mask is None and valid.all() and camera.wraps
    assert ds.camera(0) is camera  # one camera object per camera block: rays computed once
    expected = {"camera": entry["camera"], "depth_kind": "distance", "count": 1}
    if masked:
        sha = hashlib.sha256((folder / entry["valid_mask"]).read_bytes()).hexdigest()
        expected.update({"valid_mask": entry["valid_mask"], "valid_mask_sha256": sha})
    assert ds.fingerprint()["cameras"] == [expected]


def _fisheye_folder(tmp_path, mask_rows=4):
    from patchwrap.cameras import Fisheye

    camera = Fisheye(fx=12.0, fy=12.0, cx=19.5, cy=15.5, k1=0.02, width=40, height=32, max_angle=math.radians(95))
    for i in range(2):
        write_rgb(tmp_path / f"f{i}.png", np.full((32, 40, 3), 90 + i, np.uint8))
        write_u16(tmp_path / f"f{i}_d.png", np.full((32, 40), 2560))  # 10 m everywhere, also outside the circle
    mask = np.full((32, 40), 255, np.uint8)
    mask[32 - mask_rows:] = 0
    assert cv2.imwrite(str(tmp_path / "mask.png"), mask)
    entries = [{"image": f"f{i}.png", "depth": f"f{i}_d.png", "depth_scale": 256.0, "depth_kind": "distance",
                "camera": camera.to_dict(), "valid_mask": "mask.png"} for i in range(2)]
    (tmp_path / "manifest.json").write_text(json.dumps(entries))
    return camera


def test_fisheye_manifest_items_share_one_masked_camera(tmp_path):
    camera = _fisheye_folder(tmp_path)
    ds = ManifestDataset(tmp_path)
    a, b = ds[0], ds[1]
    assert a["camera"] is b["camera"] and a["camera"].model == "opencv_fisheye" and "K" not in a
    assert a["camera"].to_dict() == camera.to_dict()
    sees = camera.valid_mask()
    assert not sees.all()  # the corners lie outside the 95-degree image circle
    sees[-4:] = False  # and the mask removes the bottom rows
    assert np.array_equal(a["depth"] > 0, sees) and np.all(a["depth"][sees] == 10.0)
    fp = ds.fingerprint()
    assert fp["cameras"][0]["count"] == 2 and fp["cameras"][0]["camera"]["model"] == "opencv_fisheye"
    _fisheye_folder(tmp_path, mask_rows=6)  # the same manifest, another mask PNG: another data set
    assert ManifestDataset(tmp_path).fingerprint()["cameras"] != fp["cameras"]


def test_pinhole_manifest_items_carry_a_pinhole_camera_too(tmp_path):
    write_rgb(tmp_path / "a.png")
    write_u16(tmp_path / "a_d.png", np.full((4, 6), 256))
    K = [[5.0, 0, 2.5], [0, 5.0, 1.5], [0, 0, 1]]
    (tmp_path / "manifest.json").write_text(json.dumps([{"image": "a.png", "depth": "a_d.png", "depth_scale": 256,
                                                        "K": K}]))
    item = ManifestDataset(tmp_path)[0]
    assert item["camera"].model == "pinhole" and item["camera"].image_size == (4, 6) and item["depth_kind"] == "z"
    np.testing.assert_allclose(item["camera"].pinhole_K(), K)
    np.testing.assert_allclose(item["K"], K)
    assert (item["depth"] == 1.0).all()


def test_manifest_dataset_refuses_entries_without_depth_and_bad_cameras(tmp_path):
    from patchwrap.data.manifest import ManifestError

    (tmp_path / "manifest.json").write_text(json.dumps([{"image": "a.png", "K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}]))
    with pytest.raises(ValueError, match=r"sample 0 \(a.png\) lacks depth, depth_scale"):
        ManifestDataset(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps([{"image": "a.png", "depth": "d.png", "depth_scale": 1,
                                                        "camera": {"model": "mei", "width": 4, "height": 4}}]))
    with pytest.raises(ManifestError, match=r"entry 0 \(a.png\): key 'camera.fx': Field required"):
        ManifestDataset(tmp_path)
