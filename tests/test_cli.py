"""The patchwrap command line and its output files."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from patchwrap.cli import load_factory, main


def test_predict_demo_writes_depth_close_to_the_exact_scene(tmp_path, capsys):
    out = tmp_path / "demo"
    code = main(["predict", "--demo", "--model", "patchwrap.synthetic:distance_oracle", "--out", str(out),
                 "--patch-size", "240x360", "--focal", "480"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["abs_rel_vs_exact_depth"]["median"] < 3e-3
    depth = np.load(out / "depth.npy")
    png = cv2.imread(str(out / "depth.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and png.shape == depth.shape
    valid = depth > 0
    assert np.allclose(png[valid] / 256.0, depth[valid], atol=1 / 256)
    assert (png[~valid] == 0).all()
    assert "240x360" in capsys.readouterr().out


def test_predict_image_file_with_K(tmp_path):
    img = (np.random.default_rng(0).random((96, 288, 3)) * 200 + 55).astype(np.uint8)  # red > 0: positive depth
    cv2.imwrite(str(tmp_path / "in.png"), img)
    code = main(["predict", "--image", str(tmp_path / "in.png"), "--K", "150,150,143.5,47.5",
                 "--model", "patchwrap.synthetic:distance_oracle", "--method", "crop", "--out", str(tmp_path / "o")])
    assert code == 0
    assert np.load(tmp_path / "o" / "depth.npy").shape == (96, 288)


@pytest.mark.parametrize("argv,message", [
    (["--image", "missing.png", "--K", "1,1,0,0", "--model", "patchwrap.synthetic:distance_oracle"], "cannot read"),
    (["--image", "missing.png", "--model", "patchwrap.synthetic:distance_oracle"], "--K is required"),
    (["--demo", "--model", "no_such_module:f"], "cannot import"),
    (["--demo", "--model", "patchwrap.synthetic"], "module:factory"),
])
def test_errors_are_reported_not_raised(argv, message, capsys, tmp_path):
    assert main(["predict", *argv, "--out", str(tmp_path / "x")]) == 2
    assert message in capsys.readouterr().err


def test_load_factory_calls_the_factory():
    model = load_factory("patchwrap.synthetic:distance_oracle")
    assert callable(model)
