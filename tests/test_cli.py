"""The patchwrap command line and its output files."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from patchwrap.cli import load_factory, main, read_calibration

ORACLE = "patchwrap.synthetic:distance_oracle"


def test_predict_demo_writes_depth_close_to_the_exact_scene(tmp_path, capsys):
    out = tmp_path / "demo"
    code = main(["predict", "--demo", "--model", ORACLE, "--out", str(out), "--patch-size", "240x360", "--focal", "480"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["images"][0]["abs_rel_vs_exact_depth"]["median"] < 3e-3
    depth = np.load(out / "demo_depth.npy")
    png = cv2.imread(str(out / "demo_depth.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and png.shape == depth.shape
    valid = depth > 0
    assert np.allclose(png[valid] / 256.0, depth[valid], atol=1 / 256)
    assert (png[~valid] == 0).all()
    color = cv2.imread(str(out / "demo_color.png"))
    assert color.shape == (*depth.shape, 3)
    assert "240x360" in capsys.readouterr().out


def _red_image(path, size=(96, 288)):
    img = (np.random.default_rng(0).random((*size, 3)) * 200 + 55).astype(np.uint8)  # red > 0: positive depth
    cv2.imwrite(str(path), img)


def test_predict_a_folder_with_a_kitti_calibration(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(3):
        _red_image(frames / f"{i:06d}.png")
    calib = tmp_path / "calib_cam_to_cam.txt"
    calib.write_text("calib_time: 09-Jan-2012\nP_rect_02: 150 0 143.5 44.8 0 150 47.5 0.2 0 0 1 0.003\n")
    code = main(["predict", str(frames), "--calib", str(calib), "--model", ORACLE, "--method", "crop",
                 "--out", str(tmp_path / "o")])
    assert code == 0
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert [e["image"] for e in summary["images"]] == ["000000", "000001", "000002"]
    assert summary["K"] == [[150.0, 0.0, 143.5], [0.0, 150.0, 47.5], [0.0, 0.0, 1.0]]
    assert np.load(tmp_path / "o" / "000002_depth.npy").shape == (96, 288)


def test_read_calibration_formats(tmp_path):
    obj = tmp_path / "000008.txt"
    obj.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nP2: 721.5377 0 609.5593 44.85 0 721.5377 172.854 0.2 0 0 1 0.003\n")
    assert read_calibration(obj)[0, 2] == pytest.approx(609.5593)
    js = tmp_path / "m.json"
    js.write_text(json.dumps([{"K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]]}]))
    assert read_calibration(js)[1, 1] == 500
    (tmp_path / "bad.txt").write_text("nothing here\n")
    with pytest.raises(ValueError, match="P_rect_02"):
        read_calibration(tmp_path / "bad.txt")


def test_depths_beyond_the_png_range_are_clipped_and_counted(tmp_path, capsys, monkeypatch):
    (tmp_path / "far_model.py").write_text(
        "import torch\n"
        "def build():\n"
        "    def model(x):\n"
        "        d = torch.full((x.shape[0], x.shape[2], x.shape[3]), 10.0)\n"
        "        d[:, :, :50] = 300.0\n"
        "        return d\n"
        "    return model\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    _red_image(tmp_path / "far.png")
    code = main(["predict", str(tmp_path / "far.png"), "--K", "150,150,143.5,47.5", "--model", "far_model:build",
                 "--method", "full", "--out", str(tmp_path / "o")])
    assert code == 0
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["images"][0]["clipped_above_255.99m"] == 96 * 50
    png = cv2.imread(str(tmp_path / "o" / "far_depth.png"), cv2.IMREAD_UNCHANGED)
    assert (png[:, :50] == 65535).all() and (png[:, 50:] == 2560).all()
    assert "4800 pixels above 255.99 m clipped" in capsys.readouterr().out


def test_adapters_command_lists_the_builtins(capsys):
    assert main(["adapters"]) == 0
    assert "callable" in capsys.readouterr().out


@pytest.mark.parametrize("argv,message", [
    (["missing.png", "--K", "1,1,0,0", "--model", ORACLE], "no image or folder"),
    (["missing.png", "--model", ORACLE], "give the camera"),
    (["--demo", "--model", "no_such_module:f"], "cannot import"),
    (["--demo", "--model", "patchwrap.synthetic"], "module:factory"),
    (["--model", ORACLE], "or --demo"),
    (["--demo", "--model", ORACLE, "--checkpoint", "w.pth"], "needs --adapter"),
    (["--demo", "--model", ORACLE, "--adapter", "nope"], "unknown adapter"),
])
def test_errors_are_reported_not_raised(argv, message, capsys, tmp_path):
    assert main(["predict", *argv, "--out", str(tmp_path / "x")]) == 2
    assert message in capsys.readouterr().err


def test_load_factory_calls_the_factory():
    assert callable(load_factory(ORACLE))


def test_eval_takes_one_checkpoint_per_method_and_its_training_focal(tmp_path, capsys):
    import torch
    from conftest import require_data
    from safetensors.torch import save_model

    from patchwrap.adapters.baseline import BaselineDepthNet

    data = require_data("kitti_raw")
    files = {}
    for method, depth, focal in (("full", 12.0, 721.5377), ("warp", 30.0, 700.0)):
        net = BaselineDepthNet("resnet18", init_depth=depth, focal=focal)
        with torch.no_grad():
            net.head.weight.zero_()  # a constant map: which checkpoint ran is told by the depth it gives
        files[method] = tmp_path / f"{method}.safetensors"
        save_model(net, str(files[method]))
    argv = ["eval", str(data), "--model", "patchwrap.adapters.baseline:BaselineDepthNet", "--adapter", "baseline", "--methods",
            "full,warp", "--checkpoint", f"full={files['full']},warp={files['warp']}", "--figures", "0",
            "--out", str(tmp_path / "eval")]
    assert main(argv) == 0
    rows = [json.loads(line) for line in (tmp_path / "eval" / "per_image.jsonl").read_text().splitlines()]
    assert len(rows) == 3
    assert "f'=700.0" in rows[0]["layout"]["warp"]  # the warp checkpoint's training focal planned the patches
    summary = json.loads((tmp_path / "eval" / "summary.json").read_text())
    assert summary["common"]["full"]["all"]["abs_rel"] != summary["common"]["warp"]["all"]["abs_rel"]
    assert main([*argv[:-2], "--checkpoint", "crop=x.pth", "--out", str(tmp_path / "e2")]) == 2
    assert "method=FILE" in capsys.readouterr().err
