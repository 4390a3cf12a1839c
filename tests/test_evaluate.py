"""patchwrap.evals.evaluate and `patchwrap eval`: oracles score perfectly, common pixels, resuming (only into
a folder whose run.json is the run's own), the seam column and its reference on dense ground truth."""

from __future__ import annotations

import json
import os
import re

import cv2
import numpy as np
import pytest

from patchwrap import PatchWrapper
from patchwrap.cli import main
from patchwrap.evals.datasets import ManifestDataset
from patchwrap.evals.evaluate import RunMismatchError, evaluate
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
    figures = sorted(p.name for p in tmp_path.glob("figure_*.png"))
    assert figures == ["figure_000_scene_0.png"]  # one figure, named after its frame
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


class Interrupted(Exception):
    pass


def test_resuming_gives_the_same_report(tmp_path):
    calls, crash_at = [], []

    class Counting(DistanceOracle):
        def forward(self, images, K):
            calls.append(images.shape[0])
            if len(calls) in crash_at:
                raise Interrupted
            return super().forward(images, K)

    items = scene_items(3)
    make = lambda: {"warp": PatchWrapper(Counting(), patch_size=(96, 144))}  # noqa: E731
    evaluate(make(), items, tmp_path / "straight", progress=False, figures=0)
    assert len(calls) == 3  # one model call per image
    calls.clear()
    crash_at.append(3)
    with pytest.raises(Interrupted):  # the run stops at the third image
        evaluate(make(), items, tmp_path / "resumed", progress=False, figures=0)
    with open(tmp_path / "resumed" / "per_image.jsonl", "a") as fh:
        fh.write('{"name": "scene_2", "comm')  # a line cut by the crash
    calls.clear()
    crash_at.clear()
    evaluate(make(), items, tmp_path / "resumed", progress=False, figures=0)
    assert len(calls) == 1  # only the third image was predicted again
    a = json.loads((tmp_path / "straight" / "summary.json").read_text())
    b = json.loads((tmp_path / "resumed" / "summary.json").read_text())
    a["run"].pop("Date"), b["run"].pop("Date")  # when each report was written
    assert a == b
    assert (tmp_path / "straight" / "per_image.csv").read_text() == (tmp_path / "resumed" / "per_image.csv").read_text()
    calls.clear()
    evaluate(make(), items, tmp_path / "resumed", progress=False, figures=0)  # the same run again: all reused
    assert calls == []
    rows = (tmp_path / "resumed" / "per_image.jsonl").read_text().splitlines()
    assert sum(r.startswith('{"name": "scene_2", "common"') for r in rows) == 1  # the new row is not glued to the cut one


def log_rows(out):
    return [json.loads(line) for line in (out / "per_image.jsonl").read_text().splitlines()]


def test_resuming_into_another_evaluation_is_refused_unless_forced(tmp_path):
    calls = []

    class Counting(DistanceOracle):
        def forward(self, images, K):
            calls.append(images.shape[0])
            return super().forward(images, K)

    items = scene_items(2)
    warp = lambda **kw: PatchWrapper(Counting(), patch_size=(96, 144), **kw)  # noqa: E731
    evaluate({"warp": warp()}, items, tmp_path, progress=False, figures=0)
    fingerprint = json.loads((tmp_path / "run.json").read_text())
    assert fingerprint["methods"] == ["warp"] and fingerprint["dataset"]["names"] == ["scene_0", "scene_1"]
    assert fingerprint["wrappers"]["warp"]["settings"]["patch_size"] == [96, 144]
    assert fingerprint["wrappers"]["warp"]["model"].endswith("Counting")
    first = log_rows(tmp_path)
    calls.clear()
    other_methods = {"warp": warp(), "full": PatchWrapper(Counting(), method="full")}
    with pytest.raises(RunMismatchError, match=r'methods: \["warp"\] -> \["full", "warp"\].*force=True') as info:
        evaluate(other_methods, items, tmp_path, progress=False, figures=0)
    assert isinstance(info.value, ValueError) and "--force" in str(info.value)
    with pytest.raises(ValueError, match="settings.rows: 1 -> 2"):
        evaluate({"warp": warp(rows=2)}, items, tmp_path, progress=False, figures=0)
    with pytest.raises(ValueError, match="options.max_depth: 80.0 -> 30.0"):
        evaluate({"warp": warp()}, items, tmp_path, progress=False, figures=0, max_depth=30.0)
    with pytest.raises(ValueError, match="dataset.names"):
        evaluate({"warp": warp()}, items[:1], tmp_path, progress=False, figures=0)
    with pytest.raises(ValueError, match="extra.checkpoint"):
        evaluate({"warp": warp()}, items, tmp_path, progress=False, figures=0, fingerprint_extra={"checkpoint": "b"})
    assert calls == [] and log_rows(tmp_path) == first  # nothing was predicted, the old results are intact
    summary = evaluate(other_methods, items, tmp_path, progress=False, figures=0, force=True)
    assert len(calls) == 2 * len(items)  # everything predicted again, by both methods
    rows = log_rows(tmp_path)
    assert [r["name"] for r in rows] == ["scene_0", "scene_1"] and all(set(r["own"]) == {"full", "warp"} for r in rows)
    assert summary["methods"] == ["warp", "full"]
    assert json.loads((tmp_path / "run.json").read_text())["methods"] == ["full", "warp"]
    calls.clear()
    again = {"full": PatchWrapper(Counting(), method="full", batch_size=4), "warp": warp(batch_size=4)}
    evaluate(again, items, tmp_path, progress=False, figures=0)  # the same run (batch size aside) resumes
    assert calls == [] and log_rows(tmp_path) == rows


def write_manifest(data):
    """Two flat-red images (red 60 and 180) with random sparse depth d0.png, d1.png (uint16 / 256) and a manifest."""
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
    return data


def test_ground_truth_oracle_through_patchwrap_eval(tmp_path, monkeypatch, capsys):
    """A model that returns the ground truth scores d1 = 1 and AbsRel = 0 with method='full'."""
    data = write_manifest(tmp_path / "data")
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


CONST_MODEL = """
import torch

class ConstantDepth(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.depth = torch.nn.Parameter(torch.tensor(5.0))

    def forward(self, images):
        return self.depth.expand(images.shape[0], images.shape[2], images.shape[3]).clone()

def build():
    return ConstantDepth()
"""


def test_patchwrap_eval_refuses_another_checkpoint_or_method_set_without_force(tmp_path, monkeypatch, capsys):
    import torch

    data = write_manifest(tmp_path / "data")
    (tmp_path / "eval_constant_model.py").write_text(CONST_MODEL)
    monkeypatch.syspath_prepend(str(tmp_path))
    a, b = tmp_path / "a.pth", tmp_path / "b.pth"
    torch.save({"depth": torch.tensor(5.0)}, a)
    torch.save({"depth": torch.tensor(9.0)}, b)
    out = tmp_path / "o"
    base = ["eval", str(data), "--model", "eval_constant_model:build", "--adapter", "callable", "--figures", "0",
            "--out", str(out)]
    assert main([*base, "--methods", "full", "--checkpoint", str(a)]) == 0
    first = log_rows(out)
    run = json.loads((out / "run.json").read_text())
    assert run["extra"]["checkpoints"]["full"] == {"path": str(a.resolve()), "size": a.stat().st_size,
                                                   "mtime_ns": a.stat().st_mtime_ns}
    assert run["extra"]["model_factory"] == "eval_constant_model:build" and run["dataset"]["count"] == 2
    capsys.readouterr()

    assert main([*base, "--methods", "full", "--checkpoint", str(b)]) == 2  # another checkpoint file
    err = capsys.readouterr().err
    assert "extra.checkpoints.full.path" in err and "--force" in err and "Traceback" not in err
    assert main([*base, "--methods", "full,crop", "--checkpoint", str(a)]) == 2  # another method set
    err = capsys.readouterr().err
    assert 'methods: ["full"] -> ["crop", "full"]' in err and "--force" in err
    st = a.stat()
    torch.save({"depth": torch.tensor(7.0)}, a)  # the same file, rewritten later with other weights
    os.utime(a, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert main([*base, "--methods", "full", "--checkpoint", str(a)]) == 2
    assert "extra.checkpoints.full.mtime_ns" in capsys.readouterr().err
    assert log_rows(out) == first  # refusals leave the old results alone

    assert main([*base, "--methods", "full", "--checkpoint", str(b), "--force"]) == 0  # recomputed with b
    rows = log_rows(out)
    assert len(rows) == 2 and rows[0]["own"]["full"] != first[0]["own"]["full"]
    assert json.loads((out / "run.json").read_text())["extra"]["checkpoints"]["full"]["path"] == str(b.resolve())
    assert main([*base, "--methods", "full", "--checkpoint", str(b)]) == 0  # the same run: resumes, nothing new
    assert log_rows(out) == rows


def test_report_names_model_adapter_checkpoint_data_crop_depth_range_and_date(tmp_path, monkeypatch):
    import torch

    data = write_manifest(tmp_path / "data")
    (tmp_path / "report_constant_model.py").write_text(CONST_MODEL)
    monkeypatch.syspath_prepend(str(tmp_path))
    ckpt = tmp_path / "c.pth"
    torch.save({"depth": torch.tensor(5.0)}, ckpt)
    out = tmp_path / "o"
    assert main(["eval", str(data), "--model", "report_constant_model:build", "--adapter", "callable",
                 "--checkpoint", str(ckpt), "--methods", "full,crop", "--patch-size", "96x144", "--crop", "garg",
                 "--max-depth", "60", "--figures", "1", "--out", str(out)]) == 0
    lines = (out / "report.md").read_text().splitlines()
    header = {line[2:].split(": ", 1)[0]: line[2:].split(": ", 1)[1] for line in lines[:12] if line.startswith("- ")}
    assert lines[0] == "# Evaluation on 2 images"
    assert header["Model"] == "report_constant_model.ConstantDepth (factory report_constant_model:build)"
    assert header["Adapter"] == "patchwrap.model.adapter.CallableAdapter (--adapter callable)"
    assert header["Checkpoint"].startswith(str(ckpt.resolve()))
    assert header["Data"].startswith(f"ManifestDataset at {data.resolve()}, 2 images (im0, im1)")
    assert header["Crop"] == "garg" and header["Depth range"].startswith("0.001 m to 60 m")
    assert header["Methods"] == "full, crop (patches 96x144)"
    assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d UTC", header["Date"])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"] == header
    assert [p.name for p in out.glob("figure_*.png")] == ["figure_000_im0.png"]


def test_report_without_caller_details_says_the_checkpoint_is_not_recorded(tmp_path):
    evaluate({"warp": PatchWrapper(DistanceOracle(), patch_size=(96, 144))}, scene_items(1), tmp_path,
             progress=False, figures=0)
    report = (tmp_path / "report.md").read_text()
    assert "- Model: patchwrap.synthetic.DistanceOracle\n" in report
    assert "- Checkpoint: not recorded" in report and "- Data: in-memory items, 1 images (scene_0)" in report
    assert "- Crop: none" in report


def seam_row(report, method):
    """The seam and seam (GT) cells of ``method`` in the report's first table."""
    lines = report.splitlines()
    header = next(line for line in lines if line.startswith("| method | abs_rel | sq_rel"))
    cols = [c.strip() for c in header.strip("|").split("|")]
    row = next(line for line in lines if line.startswith(f"| {method} |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    return cells[cols.index("seam")], cells[cols.index("seam (GT)")]


def test_seam_column_beside_abs_rel_and_its_reference_on_dense_ground_truth(tmp_path):
    wrappers = {"full": PatchWrapper(DistanceOracle(), method="full"),
                "crop": PatchWrapper(DistanceOracle(), method="crop", patch_size=(96, 144)),
                "warp": PatchWrapper(DistanceOracle(), method="warp", patch_size=(96, 144))}
    summary = evaluate(wrappers, scene_items(2), tmp_path, progress=False, figures=0)
    seam = summary["seam"]
    assert seam["dense_images"] == 2 and seam["sparse_images"] == 0
    for m in ("crop", "warp"):  # an oracle's merge is as smooth across its seams as the scene
        s = seam["methods"][m]
        assert s["images"] == s["reference_images"] == 2
        assert 0.5 < s["prediction"] < 1.2 and 0.5 < s["ground_truth"] < 1.2, (m, s)
        assert all(np.isfinite(float(c)) for c in seam_row(summary["report"], m))
    assert seam["methods"]["full"]["prediction"] is None and seam_row(summary["report"], "full") == ("-", "-")
    assert "over the 2 image(s) with dense ground truth" in summary["report"]
    header, row = (tmp_path / "per_image.csv").read_text().splitlines()[:2]
    assert header.endswith(",pixels,seam,seam_ground_truth") and row.startswith("scene_0,full,") and row.endswith(",,")

    sparse = scene_items(1)
    keep = np.random.default_rng(0).random(sparse[0]["depth"].shape) < 0.2  # LiDAR-like: a fifth of the pixels
    sparse[0]["depth"] = np.where(keep, sparse[0]["depth"], 0.0).astype(np.float32)
    summary = evaluate({"warp": wrappers["warp"]}, sparse, tmp_path / "sparse", progress=False, figures=0)
    assert summary["seam"]["methods"]["warp"]["ground_truth"] is None
    assert np.isfinite(summary["seam"]["methods"]["warp"]["prediction"])
    assert "seam (GT): not computed: the ground truth is sparse" in summary["report"]


def test_seam_reference_on_a_real_nyu_frame(tmp_path):
    """NYU's Kinect depth is dense (about 70% of the pixels, more inside the Eigen crop): warp's seam and its
    reference on the ground truth are both reported, finite."""
    from conftest import require_data

    item = next(iter(ManifestDataset(require_data("nyu"))))
    warp = PatchWrapper(DistanceOracle(), method="warp", invalid_depth="mask")
    with pytest.warns(RuntimeWarning, match="masking"):  # the oracle reads depth 0 off black pixels: masked
        summary = evaluate({"warp": warp}, [item], tmp_path, progress=False, figures=0, crop="nyu_eigen",
                           max_depth=10.0)
    seam = summary["seam"]
    assert seam["dense_images"] == 1 and seam["max_ground_truth_density"] > 0.5
    s = seam["methods"]["warp"]
    assert np.isfinite(s["prediction"]) and np.isfinite(s["ground_truth"])
    cells = seam_row(summary["report"], "warp")
    assert all(np.isfinite(float(c)) for c in cells)
