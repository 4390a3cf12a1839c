"""The patchwrap command line and its output files."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from patchwrap.cli import main
from patchwrap.cli.camera_options import read_calibration
from patchwrap.cli.common import MissingInputError, UsageError
from patchwrap.cli.factory import load_factory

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
    import patchwrap.cameras.files
    import patchwrap.cli.camera_options

    seen = []

    def spy(path, camera="02"):
        seen.append((path, camera))
        return patchwrap.cameras.files.read_kitti_calibration(path, camera)

    monkeypatch.setattr(patchwrap.cli.camera_options, "read_kitti_calibration", spy)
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
    for fragment in ("(default: warp)", "(default: auto)", "(default: 1)", "(default: outputs/predict)",
                     "default 02", "--manifest FILE", "--glob PATTERN", "current directory is on the import path",
                     "--camera FILE", "--colmap CAMERAS.TXT:ID", "<stem>.camera.json", "<stem>.camera.yaml",
                     "{warp,crop,full,undistort}", "--depth-kind {z,distance}", "(default: 0,1,0)",
                     "(default: 120.0)", "default: 0 for pinhole cameras, 0.25 for others"):
        assert fragment in text, fragment
    assert main(["eval", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "default: full,crop,warp, or full,undistort,warp where the data has non-pinhole cameras" in text
    assert "(default: 80.0)" in text
    assert main(["demo", "--help"]) == 0
    assert "{pinhole,fisheye,panorama}" in capsys.readouterr().out


def test_the_help_defaults_are_the_core_defaults():
    from patchwrap.cli.common import FOV_PADDING, UNDISTORT_FOV_DEG
    from patchwrap.cli.parser import build_parser
    from patchwrap.options import DEFAULT_DOWN, DEFAULT_FOV_PADDING, DEFAULT_UNDISTORT_FOV

    assert UNDISTORT_FOV_DEG == DEFAULT_UNDISTORT_FOV and FOV_PADDING == DEFAULT_FOV_PADDING
    args = build_parser().parse_args(["predict", "--demo", "--model", ORACLE])
    assert args.down == DEFAULT_DOWN and args.padding is None and args.depth_kind is None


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


# --- issue 12: any source camera (--camera FILE, --colmap FILE:ID, camera files beside images, camera manifests) ---

FISHEYE_BLOCK = {"model": "opencv_fisheye", "width": 128, "height": 128, "fx": 37.5, "fy": 37.5, "cx": 63.5,
                 "cy": 63.5, "k1": 0.02, "k2": -0.003, "k3": 0.0, "k4": 0.0, "max_angle_deg": 95.0}


def _fisheye():
    """A 190-degree Kannala-Brandt fisheye, scaled to 128 x 128 (a small camera keeps the tests fast)."""
    import math

    from patchwrap.cameras import Fisheye

    return Fisheye(fx=300.0, fy=300.0, cx=511.5, cy=511.5, k1=0.02, k2=-0.003, width=1024, height=1024,
                   max_angle=math.radians(95.0)).scaled(0.125)


def _mei():
    """KITTI-360's image_02 (MEI, xi 2.21, image circle 100 degrees), scaled to 140 x 140."""
    from patchwrap.cameras import camera_from_dict

    return camera_from_dict({"model": "mei", "width": 1400, "height": 1400, "fx": 1336.322, "fy": 1335.788,
                             "cx": 716.943, "cy": 705.765, "xi": 2.2134, "k1": 0.0168, "k2": 1.6549, "p1": 0.00042,
                             "p2": 0.00042, "max_angle_deg": 100.0}).scaled(0.1)


def _render_png(path, camera, bits=16):
    """The analytic scene seen by ``camera`` as an RGB PNG (16 bits: the distance oracle reads the red channel,
    which 8 bits would round to 0.25 m); returns its exact distance and z-depth."""
    from patchwrap.synthetic import render_scene

    image, distance = render_scene(camera.image_size, camera, "distance")
    rgb = image.permute(1, 2, 0).numpy().astype(np.float64)
    top = 65535 if bits == 16 else 255
    pixels = np.round(rgb * top).astype(np.uint16 if bits == 16 else np.uint8)
    assert cv2.imwrite(str(path), cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR))
    return distance.numpy(), render_scene(camera.image_size, camera, "z")[1].numpy()


def _rel_error(depth, truth):
    ok = (depth > 0) & (truth > 0)
    return np.abs(depth[ok] - truth[ok]) / truth[ok], ok


def _one_error_line(capsys):
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("patchwrap: error: ") and "Traceback" not in err, err
    return lines[0]


# "full" runs the oracle on the raw image: it returns 0 where the fisheye sees nothing (masked, with a warning)
FULL = ["--model", ORACLE, "--method", "full", "--invalid-depth", "mask"]


@pytest.mark.filterwarnings("ignore:masking", "ignore:z-depth is undefined")
@pytest.mark.parametrize("kind", ["default", "distance", "z"])
def test_a_camera_file_gives_the_exact_depth_of_its_kind(tmp_path, kind, capsys):
    camera = _fisheye()
    distance, z = _render_png(tmp_path / "fish.png", camera)
    (tmp_path / "fish_cam.json").write_text(json.dumps(camera.to_dict()))
    out = tmp_path / "o"
    extra = [] if kind == "default" else ["--depth-kind", kind]
    assert main(["predict", str(tmp_path / "fish.png"), "--camera", str(tmp_path / "fish_cam.json"), *FULL, *extra,
                 "--out", str(out)]) == 0
    summary = _summary(out)
    entry = summary["images"][0]
    want = "z" if kind == "z" else "distance"  # a fisheye's own kind: distance along the ray
    assert entry["depth_kind"] == want and summary["depth_kind"] == want
    assert entry["camera"] == FISHEYE_BLOCK and entry["K"] is None
    assert entry["camera_source"] == f"--camera {tmp_path / 'fish_cam.json'}"
    depth = np.load(out / "fish_depth.npy")
    rel, ok = _rel_error(depth, z if want == "z" else distance)
    assert np.median(rel) < 1e-3 and np.percentile(rel, 99) < 5e-3
    assert ok.sum() >= 0.95 * ((z if want == "z" else distance) > 0).sum()  # nearly every pixel that sees the scene
    if want == "z":  # z of rays at and past 90 degrees is undefined: masked
        past_90 = (distance > 0) & (z <= 0)
        assert past_90.any() and (depth[past_90] == 0).all()
    png = cv2.imread(str(out / "fish_depth.png"), cv2.IMREAD_UNCHANGED)
    assert np.allclose(png[ok] / 256.0, depth[ok], atol=1 / 256)
    words = {"z": "z-depth", "distance": "distance along each ray"}[want]
    assert words in capsys.readouterr().out


@pytest.mark.filterwarnings("ignore:masking")
def test_an_8_bit_png_would_not_carry_the_oracle_depth(tmp_path):
    """What makes the test above able to fail: the 16 bits of the PNG reach the model."""
    camera = _fisheye()
    distance, _ = _render_png(tmp_path / "fish.png", camera, bits=8)
    (tmp_path / "fish_cam.json").write_text(json.dumps(camera.to_dict()))
    assert main(["predict", str(tmp_path / "fish.png"), "--camera", str(tmp_path / "fish_cam.json"), *FULL,
                 "--out", str(tmp_path / "o")]) == 0
    rel, _ = _rel_error(np.load(tmp_path / "o" / "fish_depth.npy"), distance)
    assert np.median(rel) > 1e-3


COLMAP_CAMERAS = """# Camera list with one line of data per camera:
#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]
# Number of cameras: 2
1 PINHOLE 288 96 150 150 144 48
2 OPENCV_FISHEYE 128 128 37.5 37.5 64 64 0.02 -0.003 0 0
"""


@pytest.mark.filterwarnings("ignore:masking", "ignore:z-depth is undefined")
def test_a_colmap_camera_with_its_half_pixel_convention(tmp_path, capsys):
    camera = _fisheye()  # COLMAP's principal point (64, 64) is patchwrap's (63.5, 63.5)
    _, z = _render_png(tmp_path / "fish.png", camera)
    _red_image(tmp_path / "wide.png")
    cams = tmp_path / "cameras.txt"
    cams.write_text(COLMAP_CAMERAS)
    out = tmp_path / "o"
    # z of a fisheye goes through each pixel's ray: a principal point off by half a pixel moves it by ~1%
    assert main(["predict", str(tmp_path / "fish.png"), "--colmap", f"{cams}:2", *FULL, "--depth-kind", "z",
                 "--out", str(out)]) == 0
    entry = _summary(out)["images"][0]
    assert entry["camera"]["cx"] == 63.5 and entry["camera"]["cy"] == 63.5 and entry["camera"]["model"] == "opencv_fisheye"
    assert entry["camera_source"] == f"--colmap {cams}:2"
    rel, _ = _rel_error(np.load(out / "fish_depth.npy"), z)
    assert np.median(rel) < 1e-3
    assert main(["predict", str(tmp_path / "wide.png"), "--colmap", f"{cams}:1", "--model", ORACLE, "--method", "full",
                 "--out", str(tmp_path / "p")]) == 0
    entry = _summary(tmp_path / "p")["images"][0]
    assert entry["K"] == [[150.0, 0.0, 143.5], [0.0, 150.0, 47.5], [0.0, 0.0, 1.0]] and entry["depth_kind"] == "z"
    # a cameras.txt of two cameras as --camera: which one is asked on the command line
    assert main(["predict", str(tmp_path / "fish.png"), "--camera", str(cams), *FULL, "--out", str(out)]) == 2
    assert "holds 2 COLMAP cameras (ids 1, 2); choose one with --colmap FILE:ID" in _one_error_line(capsys)


@pytest.mark.filterwarnings("ignore:masking")
def test_a_camera_file_beside_each_image_wins_over_the_command_line(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    camera = _fisheye()
    distance, _ = _render_png(frames / "fish.png", camera)
    import yaml

    (frames / "fish.camera.yaml").write_text(yaml.safe_dump(camera.to_dict()))
    _red_image(frames / "wide.png", size=(200, 288))  # no camera file: the command line's K
    out = tmp_path / "o"
    assert main(["predict", str(frames), "--K", "150,150,143.5,99.5", "--model", ORACLE, "--patch-size", "100x100",
                 "--out", str(out)]) == 0
    summary = _summary(out)
    fish, wide = summary["images"]
    assert (fish["image"], wide["image"]) == ("fish", "wide")  # the camera file is not taken for an image
    # nor where a shell glob names it
    assert main(["predict", *map(str, sorted(frames.iterdir())), "--K", "150,150,143.5,99.5", "--model", ORACLE,
                 "--method", "full", "--invalid-depth", "mask", "--out", str(tmp_path / "g")]) == 0
    assert [(e["image"], e["camera"]["model"]) for e in _summary(tmp_path / "g")["images"]] == [
        ("fish", "opencv_fisheye"), ("wide", "pinhole")]
    assert fish["camera_source"] == str(frames / "fish.camera.yaml") and fish["camera"] == FISHEYE_BLOCK
    assert fish["depth_kind"] == "distance" and "opencv_fisheye" in fish["layout"]
    assert len(fish["patch_directions"]) == len(fish["patch_centers"]) > 1  # warp patches over the field of view
    assert wide["camera_source"] == "--K" and wide["depth_kind"] == "z"
    assert wide["K"] == [[150.0, 0.0, 143.5], [0.0, 150.0, 99.5], [0.0, 0.0, 1.0]]
    assert summary["K"] is None and summary["depth_kind"] is None
    # warp patches over the field of view: the merged distance is the scene's (the image's own sampling limits it)
    rel, ok = _rel_error(np.load(out / "fish_depth.npy"), distance)
    assert np.median(rel) < 1e-2 and ok.sum() >= 0.95 * camera.valid_mask().sum()


def test_every_image_needs_a_camera(tmp_path, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    camera = _fisheye()
    _render_png(frames / "fish.png", camera)
    (frames / "fish.camera.json").write_text(json.dumps(camera.to_dict()))
    _red_image(frames / "wide.png")
    assert main(["predict", str(frames), "--model", ORACLE, "--out", str(tmp_path / "o")]) == 2
    line = _one_error_line(capsys)
    assert "give the camera" in line and "no camera for 1 image: " in line and "wide.png" in line
    assert "fish.png" not in line


def _mei_manifest(tmp_path, **extra):
    """A folder whose manifest gives a MEI camera block and a valid mask (the lower rows: an ego car)."""
    folder = tmp_path / "fisheye_data"
    folder.mkdir()
    camera = _mei()
    distance, _ = _render_png(folder / "frame.png", camera)
    mask = np.full(camera.image_size, 255, np.uint8)
    mask[110:] = 0
    cv2.imwrite(str(folder / "valid_mask.png"), mask)
    cv2.imwrite(str(folder / "depth.png"), np.round(distance * 256).astype(np.uint16))
    entry = {"image": "frame.png", "depth": "depth.png", "depth_scale": 256.0, "depth_kind": "distance",
             "valid_mask": "valid_mask.png", "camera": camera.to_dict(), **extra}
    (folder / "manifest.json").write_text(json.dumps([entry]))
    return folder, camera, distance, mask > 0


def test_a_manifest_with_a_camera_block_and_a_valid_mask(tmp_path):
    folder, camera, distance, mask = _mei_manifest(tmp_path)
    out = tmp_path / "o"
    assert main(["predict", str(folder), "--model", ORACLE, "--patch-size", "100x100", "--out", str(out)]) == 0
    entry = _summary(out)["images"][0]
    assert entry["camera"]["model"] == "mei" and entry["depth_kind"] == "distance"
    assert entry["camera_source"] == str(folder / "manifest.json")
    depth = np.load(out / "frame_depth.npy")
    assert (depth[~mask] == 0).all()  # nothing predicted on the ego car
    rel, ok = _rel_error(depth, distance)
    seen = camera.with_mask(mask).valid_mask()
    assert np.median(rel) < 1e-2 and ok.sum() >= 0.95 * seen.sum()


@pytest.mark.parametrize("case", ["with --K", "missing file", "size", "unknown model", "yaml", "colmap id",
                                  "colmap file", "camera beside", "kitti number", "manifest size"])
def test_bad_cameras_are_one_line_errors_naming_the_argument(tmp_path, capsys, case):
    camera = _fisheye()
    _render_png(tmp_path / "fish.png", camera)
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps(camera.to_dict()))
    image = str(tmp_path / "fish.png")
    cams = tmp_path / "cameras.txt"
    cams.write_text(COLMAP_CAMERAS)
    argv, fragments = {
        "with --K": ([image, "--camera", str(cam), "--K", "37.5,37.5,63.5,63.5"],
                     ["--K and --camera both give the camera"]),
        "missing file": ([image, "--camera", str(tmp_path / "nope.json")], [f"--camera: no file {tmp_path}/nope.json"]),
        "size": ([str(tmp_path / "wide.png"), "--camera", str(cam)],
                 [f"--camera {cam}: the camera is for images of 128 x 128 (W x H), but {tmp_path}/wide.png is 288 x 96"]),
        "unknown model": ([image, "--camera", str(tmp_path / "kb.json")],
                          ["--camera: ", "kb.json", "'model' must be one of", "'kannala_brandt'"]),
        "yaml": ([image, "--camera", str(tmp_path / "bad.yaml")], ["--camera: ", "bad.yaml", "is not valid YAML"]),
        "colmap id": ([image, "--colmap", f"{cams}:7"], ["--colmap: ", "has no COLMAP camera 7 (ids: 1, 2)"]),
        "colmap file": ([image, "--colmap", f"{tmp_path}/none.txt:1"], ["--colmap: ", "none.txt"]),
        "camera beside": ([image, "--K", "37.5,37.5,63.5,63.5"], [f"camera file beside {image}: ", "fish.camera.json",
                                                                  "'model' must be one of"]),
        "kitti number": ([image, "--camera", "03"], ["--camera: no camera file 03", "KITTI --calib"]),
        "manifest size": ([str(tmp_path / "data")], ["manifest.json: the camera is for images of 128 x 128 (W x H), "
                                                     f"but {tmp_path}/data/wide.png is 288 x 96"]),
    }[case]
    _red_image(tmp_path / "wide.png")
    (tmp_path / "kb.json").write_text(json.dumps({**camera.to_dict(), "model": "kannala_brandt"}))
    (tmp_path / "bad.yaml").write_text("model: opencv_fisheye\nwidth: [128\nheight: 128\n")
    if case == "camera beside":
        (tmp_path / "fish.camera.json").write_text(json.dumps({**camera.to_dict(), "model": "fisheye42"}))
    if case == "manifest size":
        (tmp_path / "data").mkdir()
        _red_image(tmp_path / "data" / "wide.png")
        (tmp_path / "data" / "manifest.json").write_text(json.dumps([{"image": "wide.png",
                                                                      "camera": camera.to_dict()}]))
    assert main(["predict", *argv, "--model", ORACLE, "--out", str(tmp_path / "o")]) == 2
    line = _one_error_line(capsys)
    for fragment in fragments:
        assert fragment in line, (fragment, line)
    assert not (tmp_path / "o" / "fish_depth.npy").exists()


@pytest.mark.parametrize("argv,message", [
    (["--down", "0,0,0"], "--down must be X,Y,Z"),
    (["--down", "0,1"], "--down must be X,Y,Z"),
    (["--undistort-fov", "180"], "--undistort-fov must be degrees in [1, 179)"),
    (["--depth-kind", "inverse"], "invalid choice: 'inverse'"),
])
def test_bad_camera_options_are_refused(argv, message, capsys, tmp_path):
    assert main(["predict", "--demo", "--model", ORACLE, *argv, "--out", str(tmp_path / "x")]) == 2
    assert message in capsys.readouterr().err


def test_negative_down_and_explicit_padding_still_work(tmp_path):
    _red_image(tmp_path / "a.png")
    base = ["predict", str(tmp_path / "a.png"), "--K", "150,150,143.5,47.5", "--model", ORACLE, "--patch-size", "64x96"]
    assert main([*base, "--out", str(tmp_path / "o")]) == 0
    assert main([*base, "--padding", "0.3", "--down", "-0.1,1,0", "--out", str(tmp_path / "p")]) == 0
    plain, padded = _summary(tmp_path / "o")["images"][0], _summary(tmp_path / "p")["images"][0]
    assert len(padded["patch_centers"]) > len(plain["patch_centers"])  # more overlap: more patches


@pytest.mark.filterwarnings("ignore:masking")
def test_the_demo_scene_through_a_camera_file(tmp_path):
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps(_fisheye().to_dict()))
    assert main(["predict", "--demo", "--camera", str(cam), *FULL, "--out", str(tmp_path / "o")]) == 0
    entry = _summary(tmp_path / "o")["images"][0]
    assert entry["depth_kind"] == "distance" and entry["camera"] == FISHEYE_BLOCK
    assert entry["abs_rel_vs_exact_depth"]["median"] < 1e-5


@pytest.mark.filterwarnings("ignore:masking")
def test_eval_a_fisheye_manifest_with_warp_full_and_undistort(tmp_path, capsys):
    folder, _, _, _ = _mei_manifest(tmp_path)
    out = tmp_path / "eval"
    assert main(["eval", str(folder), "--model", ORACLE, "--patch-size", "100x100", "--invalid-depth", "mask",
                 "--figures", "0", "--max-depth", "80", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(summary["methods"]) == ["full", "undistort", "warp"]  # the default for non-pinhole data
    row = json.loads((out / "per_image.jsonl").read_text().splitlines()[0])
    assert "mei" in row["layout"]["warp"] and "undistort" in row["layout"]["undistort"]
    assert summary["own"]["warp"]["all"]["abs_rel"] < 1e-2
    capsys.readouterr()
    assert main(["eval", str(folder), "--model", ORACLE, "--methods", "warp,fisheye", "--out", str(tmp_path / "e")]) == 2
    assert "--methods must list full, crop, warp and/or undistort, got 'warp,fisheye'" in _one_error_line(capsys)


def test_predict_with_alignment(tmp_path, capsys):
    out = tmp_path / "aligned"
    code = main(["predict", "--demo", "--model", ORACLE, "--out", str(out), "--patch-size", "240x360", "--focal", "480",
                 "--align", "overlap"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    entry = summary["images"][0]
    assert entry["abs_rel_vs_exact_depth"]["median"] < 3e-3  # an exact model needs no correction
    assert len(entry["patch_scales"]) == len(entry["patch_centers"]) and entry["overlaps"]
    assert all(abs(s - 1) < 1e-2 for s in entry["patch_scales"])
    capsys.readouterr()
    assert main(["predict", "--demo", "--model", ORACLE, "--out", str(tmp_path / "x"), "--align", "seams"]) == 2
    assert "--align" in capsys.readouterr().err
