"""The patchwrap command line and its output files."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from patchwrap.cli import MissingInputError, UsageError, load_factory, main, read_calibration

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
    assert color.shape[1] == depth.shape[1] and color.shape[0] > depth.shape[0]  # the map, a title and a bar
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
    with pytest.raises(UsageError, match="P_rect_02"):
        read_calibration(tmp_path / "bad.txt")
    (tmp_path / "bad.json").write_text('{"k": 1}')
    with pytest.raises(UsageError, match="not JSON with a 3x3 'K'"):
        read_calibration(tmp_path / "bad.json")
    with pytest.raises(UsageError, match="--calib: no file"):
        read_calibration(tmp_path / "missing.txt")


def test_cli_calibration_goes_through_the_core_reader(tmp_path, monkeypatch):
    import patchwrap.camera
    import patchwrap.cli

    seen = []

    def spy(path, camera="02"):
        seen.append((path, camera))
        return patchwrap.camera.read_kitti_calibration(path, camera)

    monkeypatch.setattr(patchwrap.cli, "read_kitti_calibration", spy)
    calib = tmp_path / "000008.txt"
    calib.write_text("P2: 721.5377 0 609.5593 44.85 0 721.5377 172.854 0.2 0 0 1 0.003\n")
    assert read_calibration(calib)[1, 2] == pytest.approx(172.854)
    assert seen == [(calib, "02")]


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
    (["--demo", "--model", ORACLE, "--adapter", "callable", "--checkpoint", "missing.pth"], "--checkpoint: no file"),
    (["--demo", "--model", ORACLE, "--K", "700,700,600"], "--K must hold 4 values"),
    (["--demo", "--model", ORACLE, "--K", "0,700,600,180"], "--K: Intrinsics focal lengths must be > 0"),
    (["missing.png", "--model", ORACLE, "--calib", "no_calib.txt"], "--calib: no file"),
    (["--demo", "--model", ORACLE, "--constraints", "{stride: 32"], "--constraints"),
    (["--demo", "--model", ORACLE, "--constraints", '{"stride": 0}'], "--constraints"),
    (["--demo", "--model", ORACLE, "--method", "crop", "--focal", "500"], "focal is refused with method='crop'"),
    (["--demo", "--model", ORACLE, "--batch-size", "0"], "positive integer"),
    (["--demo", "--model", ORACLE, "--device", "gpu0"], "not a torch device"),
])
def test_errors_are_reported_not_raised(argv, message, capsys, tmp_path):
    assert main(["predict", *argv, "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_a_missing_input_is_a_usage_error_and_a_file_not_found_error(tmp_path):
    assert issubclass(MissingInputError, UsageError) and issubclass(MissingInputError, FileNotFoundError)
    assert issubclass(UsageError, ValueError)


BROKEN_MODELS = """
import torch

def type_error():
    def model(images):
        raise TypeError("a bug inside the model's forward")
    return model

def negative_depth():
    def model(images):
        return -torch.ones(images.shape[0], images.shape[2], images.shape[3])
    return model

def factory_bug():
    return torch.nn.Linear(in_features="three")
"""


@pytest.mark.parametrize("factory,error,message", [
    ("type_error", TypeError, "a bug inside the model's forward"),
    ("negative_depth", ValueError, "non-finite or non-positive depth"),  # the library's own ValueError
    ("factory_bug", TypeError, None),
])
def test_errors_of_the_model_propagate_with_their_traceback(factory, error, message, tmp_path, monkeypatch, capsys):
    (tmp_path / "cli_broken_models.py").write_text(BROKEN_MODELS)
    monkeypatch.syspath_prepend(str(tmp_path))
    _red_image(tmp_path / "a.png")
    with pytest.raises(error, match=message):
        main(["predict", str(tmp_path / "a.png"), "--K", "150,150,143.5,47.5", "--model", f"cli_broken_models:{factory}",
              "--method", "full", "--out", str(tmp_path / "o")])
    assert "patchwrap: error" not in capsys.readouterr().err


def test_a_model_error_fails_the_command_with_a_traceback(tmp_path):
    (tmp_path / "cli_broken_models.py").write_text(BROKEN_MODELS)
    _red_image(tmp_path / "a.png")
    argv = [sys.executable, "-m", "patchwrap", "predict", str(tmp_path / "a.png"), "--K", "150,150,143.5,47.5",
            "--method", "full", "--out", str(tmp_path / "o"), "--model"]
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    broken = subprocess.run([*argv, "cli_broken_models:type_error"], capture_output=True, text=True, env=env)
    assert broken.returncode not in (0, 2)
    assert "Traceback" in broken.stderr and "TypeError: a bug inside the model's forward" in broken.stderr


ORDER_MODEL = """
import torch

EVENTS = []

def build():
    def model(images):
        EVENTS.append("predict")
        return torch.full((images.shape[0], images.shape[2], images.shape[3]), 10.0)
    return model
"""


def test_predict_streams_a_folder_one_image_at_a_time(tmp_path, monkeypatch, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(3):
        _red_image(frames / f"{i:06d}.png")
    (tmp_path / "cli_order_model.py").write_text(ORDER_MODEL)
    monkeypatch.syspath_prepend(str(tmp_path))
    import cli_order_model

    imread = cv2.imread

    def recording_imread(path, *args):
        cli_order_model.EVENTS.append(f"read {path.rsplit('/', 1)[-1]}")
        return imread(path, *args)

    monkeypatch.setattr(cv2, "imread", recording_imread)
    assert main(["predict", str(frames), "--K", "150,150,143.5,47.5", "--model", "cli_order_model:build",
                 "--method", "full", "--out", str(tmp_path / "o")]) == 0
    # each image is read, predicted (and saved) before the next is read
    assert cli_order_model.EVENTS == ["read 000000.png", "predict", "read 000001.png", "predict",
                                      "read 000002.png", "predict"]


def test_predict_writes_each_image_before_reading_the_next(tmp_path, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    _red_image(frames / "000000.png")
    (frames / "000001.png").write_bytes(b"not a png")  # corrupt
    _red_image(frames / "000002.png")
    out = tmp_path / "o"
    assert main(["predict", str(frames), "--K", "150,150,143.5,47.5", "--model", ORACLE, "--method", "full",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "cannot read image" in err and "000001.png" in err
    assert (out / "000000_depth.npy").is_file() and (out / "000000_color.png").is_file()
    assert not (out / "000002_depth.npy").exists()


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


# --- issue 11: manifests with one K per image, depth maps in folders, --K with negatives, --version, help ---

K_A = [[150.0, 0.0, 143.5], [0.0, 150.0, 47.5], [0.0, 0.0, 1.0]]
K_B = [[300.0, 0.0, 143.5], [0.0, 300.0, 47.5], [0.0, 0.0, 1.0]]


def _depth_png(path, size=(96, 288)):
    cv2.imwrite(str(path), np.full(size, 2560, np.uint16))


def _manifest_folder(tmp_path, entries=None):
    folder = tmp_path / "data"
    folder.mkdir()
    for name in ("a", "b"):
        _red_image(folder / f"{name}.png")
        _depth_png(folder / f"{name}_lidar.png")
    entries = entries or [{"image": "a.png", "depth": "a_lidar.png", "depth_scale": 256.0, "K": K_A},
                          {"image": "b.png", "depth": "b_lidar.png", "depth_scale": 256.0, "K": K_B}]
    (folder / "manifest.json").write_text(json.dumps(entries))
    return folder


def _summary(out):
    return json.loads((out / "summary.json").read_text())


@pytest.mark.parametrize("how", ["folder", "manifest", "calib"])
def test_a_manifest_gives_each_image_its_own_K(tmp_path, capsys, how):
    folder = _manifest_folder(tmp_path)
    argv = {"folder": [str(folder)], "manifest": ["--manifest", str(folder / "manifest.json")],
            "calib": [str(folder), "--calib", str(folder / "manifest.json")]}[how]
    out = tmp_path / "o"
    assert main(["predict", *argv, "--model", ORACLE, "--method", "full", "--out", str(out)]) == 0
    summary = _summary(out)
    assert [e["image"] for e in summary["images"]] == ["a", "b"]  # exactly the manifest's images: no *_lidar.png
    assert [e["K"] for e in summary["images"]] == [K_A, K_B]
    assert summary["K"] is None  # no single K for the run
    assert "skipped" not in capsys.readouterr().err


def test_calib_manifest_looks_up_listed_files_and_refuses_unlisted_ones(tmp_path, capsys):
    folder = _manifest_folder(tmp_path)
    out = tmp_path / "o"
    assert main(["predict", str(folder / "b.png"), "--calib", str(folder / "manifest.json"), "--model", ORACLE,
                 "--method", "full", "--out", str(out)]) == 0
    assert _summary(out)["images"][0]["K"] == K_B
    _red_image(tmp_path / "other.png")
    assert main(["predict", str(tmp_path / "other.png"), "--calib", str(folder / "manifest.json"), "--model", ORACLE,
                 "--method", "full", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "holds 2 cameras with different K and does not say which applies" in err
    assert "a.png (fx=150.0)" in err and "b.png (fx=300.0)" in err


def test_one_K_for_many_images_and_K_overrides_a_manifest(tmp_path):
    folder = _manifest_folder(tmp_path)
    out = tmp_path / "o"
    assert main(["predict", str(folder), "--K", "200,200,143.5,47.5", "--model", ORACLE, "--method", "full",
                 "--out", str(out)]) == 0
    summary = _summary(out)
    K = [[200.0, 0.0, 143.5], [0.0, 200.0, 47.5], [0.0, 0.0, 1.0]]
    assert summary["K"] == K and [e["K"] for e in summary["images"]] == [K, K]


def test_non_pinhole_cameras_are_refused(tmp_path, capsys):
    mei = {"model": "mei", "width": 288, "height": 96, "fx": 100, "fy": 100, "cx": 143.5, "cy": 47.5, "xi": 2.2}
    folder = _manifest_folder(tmp_path, [{"image": "a.png", "depth_kind": "distance", "camera": mei}])
    for extra in ([], ["--K", "150,150,143.5,47.5"]):
        assert main(["predict", str(folder), *extra, "--model", ORACLE, "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert "camera model 'mei' is not supported yet: only pinhole" in err and "Traceback" not in err


def test_a_bad_manifest_names_the_entry_and_key(tmp_path, capsys):
    folder = _manifest_folder(tmp_path, [{"image": "a.png", "K": K_A}, {"image": "b.png", "K": [[1, 2, 3]]}])
    assert main(["predict", str(folder), "--model", ORACLE, "--out", str(tmp_path / "o")]) == 2
    assert "entry 1 (b.png): key 'K'" in capsys.readouterr().err


def test_kitti_calibration_camera_choice(tmp_path, capsys):
    calib = tmp_path / "calib_cam_to_cam.txt"
    calib.write_text("P_rect_00: 100 0 143.5 0 0 100 47.5 0 0 0 1 0\nP_rect_03: 150 0 143.5 0 0 150 47.5 0 0 0 1 0\n")
    assert read_calibration(calib, "03")[0, 0] == 150
    with pytest.raises(UsageError, match=r"has no camera '02': it holds 2 cameras \(00, 03\); choose one with --camera"):
        read_calibration(calib)
    _red_image(tmp_path / "a.png")
    assert main(["predict", str(tmp_path / "a.png"), "--calib", str(calib), "--camera", "00", "--model", ORACLE,
                 "--method", "full", "--out", str(tmp_path / "o")]) == 0
    assert _summary(tmp_path / "o")["images"][0]["K"][0][0] == 100


def test_a_folder_without_manifest_skips_depth_maps_once_with_a_notice(tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    for name in ("CAM_A", "CAM_B"):
        _red_image(folder / f"{name}.png")
        _depth_png(folder / f"{name}_lidar.png")
    _depth_png(folder / "sync_depth_00000.png")
    out = tmp_path / "o"
    assert main(["predict", str(folder), "--K", "150,150,143.5,47.5", "--model", ORACLE, "--method", "full",
                 "--out", str(out)]) == 0
    assert [e["image"] for e in _summary(out)["images"]] == ["CAM_A", "CAM_B"]
    err = capsys.readouterr().err
    assert err.count("skipped 3 single-channel 16-bit files") == 1 and "--glob" in err
    assert main(["predict", str(folder), "--glob", "CAM_A.*", "--K", "150,150,143.5,47.5", "--model", ORACLE,
                 "--method", "full", "--out", str(tmp_path / "g")]) == 0
    assert [e["image"] for e in _summary(tmp_path / "g")["images"]] == ["CAM_A"]
    assert "skipped" not in capsys.readouterr().err


def test_K_values_may_start_with_a_minus(tmp_path, capsys):
    _red_image(tmp_path / "a.png")
    base = ["predict", str(tmp_path / "a.png"), "--model", ORACLE, "--method", "full", "--out", str(tmp_path / "o")]
    # reaches the K check (argparse alone says "expected one argument")
    assert main([*base, "--K", "-150,150,143.5,47.5"]) == 2
    assert "--K: Intrinsics focal lengths must be > 0" in capsys.readouterr().err
    assert main([*base, "--K", "-150,0,143.5,0,150,47.5,0,0,1"]) == 2  # the 9-value form too
    assert "--K: Intrinsics focal lengths must be > 0" in capsys.readouterr().err
    assert main([*base, "--K", "150,150,143.5,47.5"]) == 0


def test_version(capsys):
    import patchwrap

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"patchwrap {patchwrap.__version__}"


def test_help_shows_every_default_and_no_markup(capsys):
    assert main(["--help"]) == 0
    top = capsys.readouterr().out
    assert "``" not in top and "--version" in top
    assert main(["predict", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for fragment in ("(default: warp)", "(default: auto)", "(default: 1)", "(default: 0.0)", "(default: outputs/predict)",
                     "(default: 02)", "--manifest FILE", "--glob PATTERN", "current directory is on the import path"):
        assert fragment in text, fragment
    assert main(["eval", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: full,crop,warp)" in text and "(default: 80.0)" in text


def test_help_imports_neither_torch_nor_numpy_from_the_cli():
    # the package's own __init__ imports torch (not this module's doing): a bare package shows what cli costs
    code = ("import sys, types, contextlib, io\n"
            "pkg = types.ModuleType('patchwrap'); pkg.__path__ = [sys.argv[1]]; sys.modules['patchwrap'] = pkg\n"
            "from patchwrap.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    assert main(['--help']) == 0 and main(['predict', '--help']) == 0\n"
            "print(sorted(m for m in ('torch', 'numpy', 'cv2', 'pydantic') if m in sys.modules))\n")
    folder = os.path.dirname(os.path.abspath(__import__("patchwrap.cli").cli.__file__))
    done = subprocess.run([sys.executable, "-c", code, folder], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_model_from_the_current_directory(tmp_path, monkeypatch, capsys):
    (tmp_path / "cli_cwd_model.py").write_text(ORDER_MODEL)
    _red_image(tmp_path / "a.png")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "cli_cwd_model", raising=False)
    assert main(["predict", "a.png", "--K", "150,150,143.5,47.5", "--model", "cli_cwd_model:build", "--method", "full",
                 "--out", "o"]) == 0
    out = capsys.readouterr().out
    assert "1 patches" not in out and "1 image;" in out


def test_a_K_of_another_image_and_a_file_that_is_no_checkpoint_are_usage_errors(tmp_path, capsys):
    image = tmp_path / "tiny.png"
    cv2.imwrite(str(image), np.zeros((10, 10, 3), np.uint8))
    common = [str(image), "--model", "patchwrap.evals.reproduce:small_net", "--out", str(tmp_path / "out")]
    assert main(["predict", *common, "--K", "721.5,721.5,609.6,172.9"]) == 2
    err = capsys.readouterr().err
    assert "K does not match an image of 10 x 10" in err and "cx = 609.6" in err and "Traceback" not in err
    text = tmp_path / "weights.pth"
    text.write_text("not weights\n")
    assert main(["predict", *common, "--K", "721.5,721.5,4.5,4.5", "--adapter", "baseline",
                 "--checkpoint", str(text)]) == 2
    assert "--checkpoint: not a checkpoint (.pth/.safetensors) file" in capsys.readouterr().err
