"""patchwrap.evals.evaluate and `patchwrap eval`: oracles score perfectly, common pixels, resuming."""

from __future__ import annotations

import json

import cv2
import numpy as np

from patchwrap import PatchWrapper
from patchwrap.cli import main
from patchwrap.evals.evaluate import evaluate
from patchwrap.synthetic import DistanceOracle, demo_camera, render_scene

SIZE = (120, 360)
K = demo_camera(SIZE, 90.0)


def scene_items(n=3):
    items = []
    for i in range(n):
        Ki = K.copy()
        Ki[0, 0] = Ki[1, 1] = K[0, 0] * (1 + 0.1 * i)
        image, z = render_scene(SIZE, Ki)
        items.append({"image": image, "depth": z.numpy().astype(np.float32), "K": Ki, "name": f"scene_{i}"})
    return items


def test_camera_aware_oracle_scores_almost_perfectly_with_crop_and_warp(tmp_path):
    wrappers = {"crop": PatchWrapper(DistanceOracle(), method="crop", patch_size=(96, 144)),
                "warp": PatchWrapper(DistanceOracle(), method="warp", patch_size=(96, 144))}
    summary = evaluate(wrappers, scene_items(2), tmp_path, progress=False, figures=1)
    for m in wrappers:
        a = summary["common"][m]["all"]
        assert a["d1"] > 0.999 and a["abs_rel"] < 2e-3, (m, a)
    assert (tmp_path / "figure_000.png").is_file() and not (tmp_path / "figure_001.png").exists()
    report = (tmp_path / "report.md").read_text()
    assert "| crop |" in report and "| warp |" in report and "left | centre | right" in report


def test_common_pixels_shrink_to_what_every_method_predicts(tmp_path):
    wrappers = {"full": PatchWrapper(DistanceOracle(), method="full"),
                "crop": PatchWrapper(DistanceOracle(), method="crop", patch_size=(64, 96), num_patches=2)}
    summary = evaluate(wrappers, scene_items(1), tmp_path, progress=False, figures=0)
    full_own, crop_own = summary["own"]["full"]["all"]["pixels"], summary["own"]["crop"]["all"]["pixels"]
    assert crop_own < full_own
    assert summary["common"]["full"]["all"]["pixels"] == summary["common"]["crop"]["all"]["pixels"] == crop_own
    thirds = sum(summary["common"]["full"][r]["pixels"] for r in ("left", "centre", "right"))
    assert thirds == crop_own


def test_resuming_gives_the_same_report(tmp_path):
    calls = []

    class Counting(DistanceOracle):
        def forward(self, images, K):
            calls.append(images.shape[0])
            return super().forward(images, K)

    items = scene_items(3)
    make = lambda: {"warp": PatchWrapper(Counting(), patch_size=(96, 144))}  # noqa: E731
    evaluate(make(), items, tmp_path / "straight", progress=False, figures=0)
    evaluate(make(), items[:2], tmp_path / "resumed", progress=False, figures=0)  # interrupted after two images
    with open(tmp_path / "resumed" / "per_image.jsonl", "a") as fh:
        fh.write('{"name": "scene_2", "comm')  # a line cut by the crash
    calls.clear()
    evaluate(make(), items, tmp_path / "resumed", progress=False, figures=0)
    assert len(calls) == 1  # only the third image was predicted again
    a = json.loads((tmp_path / "straight" / "summary.json").read_text())
    b = json.loads((tmp_path / "resumed" / "summary.json").read_text())
    assert a == b
    assert (tmp_path / "straight" / "per_image.csv").read_text() == (tmp_path / "resumed" / "per_image.csv").read_text()


def test_ground_truth_oracle_through_patchwrap_eval(tmp_path, monkeypatch, capsys):
    """A model that returns the ground truth scores d1 = 1 and AbsRel = 0 with method='full'."""
    data = tmp_path / "data"
    data.mkdir()
    manifest = []
    rng = np.random.default_rng(0)
    for i, red in enumerate((60, 180)):
        rgb = np.zeros((*SIZE, 3), np.uint8)
        rgb[..., 0] = red
        cv2.imwrite(str(data / f"im{i}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        depth = (rng.uniform(2, 70, SIZE) * 256).astype(np.uint16)
        depth[rng.random(SIZE) < 0.5] = 0
        cv2.imwrite(str(data / f"d{i}.png"), depth)
        manifest.append({"image": f"im{i}.png", "depth": f"d{i}.png", "depth_scale": 256.0, "K": K.tolist()})
    (data / "manifest.json").write_text(json.dumps(manifest))
    (tmp_path / "gt_oracle.py").write_text(
        "import cv2, numpy as np, torch\n"
        f"DATA = {str(data)!r}\n"
        "def build():\n"
        "    gts = {r: cv2.imread(f'{DATA}/d{i}.png', cv2.IMREAD_UNCHANGED) / 256.0 for i, r in enumerate((60, 180))}\n"
        "    def model(x):\n"
        "        red = int(round(float(x[0, 0].mean()) * 255))\n"
        "        gt = torch.as_tensor(gts[red], dtype=torch.float32)\n"
        "        return torch.where(gt > 0, gt, torch.ones_like(gt))[None]\n"
        "    return model\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    code = main(["eval", str(data), "--model", "gt_oracle:build", "--methods", "full", "--out", str(tmp_path / "o"),
                 "--figures", "0"])
    assert code == 0
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    a = summary["common"]["full"]["all"]
    assert a["d1"] == 1.0 and a["abs_rel"] == 0.0 and summary["images"] == 2
    assert "| full |" in capsys.readouterr().out


def test_bad_methods_are_refused(tmp_path, capsys):
    assert main(["eval", str(tmp_path), "--model", "patchwrap.synthetic:distance_oracle", "--methods", "tiles"]) == 2
    assert "--methods" in capsys.readouterr().err
