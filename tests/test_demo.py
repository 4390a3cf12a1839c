"""The bundled street-world model and ``patchwrap demo``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from patchwrap.evals.demo import DEMO_MODEL, DEMO_PATCH_SIZE, DEMO_PRESET, load_demo_model
from patchwrap.evals.metrics import depth_metrics
from patchwrap.evals.world import TEST_SEEDS, TRAIN_SEEDS, render_frame


def test_bundled_model_is_small_and_carries_its_training_focal():
    assert DEMO_MODEL.is_file()
    assert DEMO_MODEL.stat().st_size <= 15 * 2**20
    adapter = load_demo_model()
    K = render_frame(TEST_SEEDS[0], DEMO_PRESET)["K"]
    assert adapter.render_focal == pytest.approx(float(K[1, 1]))


def test_bundled_model_beats_a_constant_depth_on_unseen_frames():
    from patchwrap import PatchWrapper

    adapter = load_demo_model()
    wrapper = PatchWrapper(adapter, method="warp", patch_size=DEMO_PATCH_SIZE, constraints=adapter.constraints)
    train_depth = np.concatenate([d[(d > 1e-3) & (d < 80)] for d in (render_frame(s, DEMO_PRESET)["depth"]
                                                                      for s in TRAIN_SEEDS[:4])])
    constant = float(np.median(train_depth))
    model_rel, constant_rel = [], []
    for seed in TEST_SEEDS[1:4]:
        item = render_frame(seed, DEMO_PRESET)
        pred = wrapper.predict(item["image"], item["K"])
        model_rel.append(depth_metrics(pred.depth, item["depth"], pred.valid)["abs_rel"])
        constant_rel.append(depth_metrics(np.full_like(item["depth"], constant), item["depth"], pred.valid)["abs_rel"])
    assert np.mean(model_rel) < 0.8 * np.mean(constant_rel), (model_rel, constant_rel)


def test_patchwrap_demo_runs_end_to_end(tmp_path, capsys):
    from patchwrap.cli import main

    assert main(["demo", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    for method in ("full", "crop", "warp"):
        assert f"| {method} |" in printed
    for name in ("report.md", "summary.json", "per_image.csv"):
        assert (tmp_path / name).is_file(), name
    frame = render_frame(TEST_SEEDS[0], DEMO_PRESET)["name"]
    assert [p.name for p in tmp_path.glob("figure_*.png")] == [f"figure_000_{frame}.png"]
    report = (tmp_path / "report.md").read_text()
    assert f"- Checkpoint: {DEMO_MODEL.resolve()}" in report and "- Adapter: patchwrap.adapters.baseline." in report
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["methods"]) == {"full", "crop", "warp"}
    assert all(summary["common"][m]["all"]["pixels"] > 10_000 for m in ("full", "crop", "warp"))
