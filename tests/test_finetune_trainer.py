"""patchwrap.finetune.train: a small fine-tuning run learns, kill + resume is exact, torchrun DDP equals one process,
config errors are readable."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import SHARED_DATA, require_data
from safetensors.torch import load_file

from patchwrap.adapters.baseline import BaselineAdapter, BaselineDepthNet
from patchwrap.evals.datasets import ManifestDataset
from patchwrap.evals.metrics import depth_metrics
from patchwrap.finetune import ConfigError, latest_checkpoint, load_config, train
from patchwrap.finetune.config import ScheduleConfig
from patchwrap.finetune.schedules import lr_factor

REPO = Path(__file__).resolve().parents[1]
KITTI = str(SHARED_DATA / "kitti_raw")


def tiny_net() -> dict:
    """The seed paper's baseline network, ResNet-18 with a slim decoder (random init)."""
    return {"factory": "patchwrap.adapters.baseline:BaselineDepthNet", "adapter": "baseline",
            "kwargs": {"encoder": "resnet18", "decoder_channels": [64, 32, 16, 16, 8]}}


def config(out: Path, **over) -> dict:
    cfg = {
        "model": tiny_net(),
        "data": {"train": {"kind": "manifest", "path": KITTI, "indices": [0, 1]}},
        "patches": {"size": [64, 96], "patches_per_image": 4, "padding": 0.1},
        "optimizer": {"lr_encoder": 1e-3, "lr_decoder": 1e-3},
        "schedule": {"name": "poly"},
        "steps": 6,
        "batch_size": 2,
        "out_dir": str(out),
        "log_every": 1,
        "progress": False,
        "checkpoint_every": 1,
    }
    for k, v in over.items():
        cfg[k] = v
    return cfg


def _env() -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONPATH=str(REPO))
    return env


def _run_cli(cfg_path: Path, *extra: str, torchrun: int = 0, timeout: float = 600) -> subprocess.CompletedProcess:
    if torchrun:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={torchrun}",
               "-m", "patchwrap", "finetune", str(cfg_path), *extra]
    else:
        cmd = [sys.executable, "-m", "patchwrap", "finetune", str(cfg_path), *extra]
    return subprocess.run(cmd, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=timeout)


def _write(path: Path, cfg: dict) -> Path:
    path.write_text(json.dumps(cfg))
    return path


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return load_file(str(path))


# ----------------------------------------------------------------------------------------- learning


def _fixed_patch_loss(adapter, size: tuple[int, int]) -> float:
    """SILog of the adapter on a fixed set of training patches (no augmentation), in eval mode."""
    from patchwrap.finetune import PatchDataset, SILogLoss
    from patchwrap.finetune.trainer import _Subset

    ds = PatchDataset(_Subset(ManifestDataset(KITTI), [0, 1]), patch_size=size, patches_per_image=12, padding=0.1,
                      augment=False, seed=123, fill=adapter.constraints.pad_value)
    xs = [ds[i] for i in range(len(ds))]
    adapter.eval()
    with torch.no_grad():
        depth = adapter.forward_train(torch.stack([x["image"] for x in xs]), torch.stack([x["K"] for x in xs])).depth
    return float(SILogLoss()(depth, torch.stack([x["depth"] for x in xs]), torch.stack([x["valid"] for x in xs])))


def test_a_short_fine_tuning_lowers_the_loss_and_beats_the_median_depth_on_an_unseen_frame(tmp_path, capsys):
    from patchwrap import PatchWrapper

    require_data("kitti_raw")
    size = (128, 192)
    cfg = config(tmp_path / "run", steps=None, epochs=8, checkpoint_every=None,
                 patches={"size": list(size), "patches_per_image": 12, "padding": 0.1},
                 data={"train": {"kind": "manifest", "path": KITTI, "indices": [0, 1]},
                       "val": {"kind": "manifest", "path": KITTI, "indices": [2]}},
                 validation={"every_epochs": 2}, batch_size=4)
    torch.manual_seed(0)
    before = _fixed_patch_loss(BaselineAdapter(BaselineDepthNet("resnet18", decoder_channels=(64, 32, 16, 16, 8))), size)
    best = train(cfg)
    out = tmp_path / "run"
    final = BaselineAdapter(BaselineDepthNet("resnet18", decoder_channels=(64, 32, 16, 16, 8)))
    assert final.load_checkpoint(out / "model.safetensors").ok
    after = _fixed_patch_loss(final, size)
    assert after < 0.85 * before, (before, after)
    # the unseen frame, through the wrapper, against a constant at the median training depth on the same pixels
    ds = ManifestDataset(KITTI)
    train_depth = np.concatenate([ds[i]["depth"][(ds[i]["depth"] > 1e-3) & (ds[i]["depth"] < 80)] for i in (0, 1)])
    item = ds[2]
    adapter = BaselineAdapter(BaselineDepthNet("resnet18", decoder_channels=(64, 32, 16, 16, 8)))
    assert best == out / "best.safetensors" and adapter.load_checkpoint(best).ok
    assert adapter.render_focal == pytest.approx(float(item["K"][1, 1]))  # the training focal travels with the weights
    pred = PatchWrapper(adapter, patch_size=size, padding=0.1).predict(item["image"], item["K"])
    model_abs_rel = depth_metrics(pred.depth, item["depth"], pred.valid)["abs_rel"]
    constant = depth_metrics(np.full_like(item["depth"], np.median(train_depth)), item["depth"], pred.valid)["abs_rel"]
    best_info = json.loads((out / "best.json").read_text())
    assert model_abs_rel == pytest.approx(best_info["metrics"]["abs_rel"], rel=1e-4)
    assert model_abs_rel < 0.9 * constant, (model_abs_rel, constant)
    metrics = _csv(out / "metrics.csv")
    assert [int(r["epoch"]) for r in metrics] == list(range(8))
    assert [bool(r["val_abs_rel"]) for r in metrics] == [False, True] * 4
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 48 and summary["seconds_per_step"] > 0
    with capsys.disabled():
        print(f"\nfine-tuning, 48 steps: fixed-patch SILog {before:.3f} -> {after:.3f}; unseen frame AbsRel "
              f"{model_abs_rel:.3f} vs constant {constant:.3f}; {summary['seconds_per_step']:.2f} s per step")


def _csv(path: Path) -> list[dict]:
    import csv

    with open(path) as f:
        return list(csv.DictReader(f))


# ----------------------------------------------------------------------------------------- resume


def test_a_killed_run_resumes_to_the_same_weights_bit_for_bit(tmp_path):
    require_data("kitti_raw")
    steps = 8
    whole = _write(tmp_path / "whole.json", config(tmp_path / "whole", steps=steps, patches={
        "size": [64, 96], "patches_per_image": 4, "padding": 0.1}))
    broken_cfg = config(tmp_path / "broken", steps=steps)
    broken = _write(tmp_path / "broken.json", broken_cfg)
    r = _run_cli(whole)
    assert r.returncode == 0, r.stderr[-3000:]
    proc = subprocess.Popen([sys.executable, "-m", "patchwrap", "finetune", str(broken)], cwd=REPO, env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    try:
        while time.time() < deadline:
            ck = latest_checkpoint(tmp_path / "broken")
            if ck is not None and int(ck.name.split("_")[1]) >= 3:
                break
            if proc.poll() is not None:
                pytest.fail(f"the run ended before it could be killed: {proc.stderr.read().decode()[-2000:]}")
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    killed_at = latest_checkpoint(tmp_path / "broken")
    assert killed_at is not None and int(killed_at.name.split("_")[1]) < steps
    load_file(str(killed_at / "model.safetensors"))  # the last good checkpoint is readable
    torch.load(killed_at / "training_state.pt", weights_only=True)
    assert not (tmp_path / "broken" / "model.safetensors").exists()
    r = _run_cli(broken)
    assert r.returncode == 2 and "--resume" in r.stderr
    r = _run_cli(broken, "--resume")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming from" in r.stdout
    a, b = _weights(tmp_path / "whole" / "model.safetensors"), _weights(tmp_path / "broken" / "model.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    la, lb = _csv(tmp_path / "whole" / "train_log.csv"), _csv(tmp_path / "broken" / "train_log.csv")
    assert [r["loss"] for r in la] == [r["loss"] for r in lb]


# ----------------------------------------------------------------------------------------- DDP


def _update_difference(a: dict, b: dict, start: dict) -> float:
    """|a - b| / |a - start| over the floating-point tensors: how far two runs' updates differ."""
    num = sum(float(((a[k] - b[k]).double() ** 2).sum()) for k in start if start[k].is_floating_point())
    den = sum(float(((a[k] - start[k]).double() ** 2).sum()) for k in start if start[k].is_floating_point())
    return (num / den) ** 0.5


def test_torchrun_two_processes_equal_one_process_with_the_same_global_batch(tmp_path):
    # NYU's dense depth gives every patch valid pixels, so the per-image loss averages the same images
    # whether one process or two see them; SGD makes the update linear in the averaged gradient
    common = dict(steps=3, loss={"name": "scale_invariant", "per_image": True},
                  optimizer={"name": "sgd", "lr_encoder": 1e-2, "lr_decoder": 1e-2, "freeze_norm": True},
                  patches={"size": [64, 96], "patches_per_image": 4, "augment": True},
                  data={"train": {"kind": "manifest", "path": str(require_data("nyu"))}},
                  schedule={"name": "constant"}, checkpoint_every=2)
    runs = {"single": 4, "ddp": 2, "half": 2}
    for name, batch in runs.items():
        _write(tmp_path / f"{name}.json", config(tmp_path / name, batch_size=batch, **common))
    for name in runs:
        r = _run_cli(tmp_path / f"{name}.json", torchrun=2 if name == "ddp" else 0)
        assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((tmp_path / "ddp" / "summary.json").read_text())
    assert summary["processes"] == 2 and summary["skipped_batches"] == 0
    checks = summary["rank_parameter_checksums"]
    assert len(checks) == 2 and all(len(c) == 2 and c[0] == c[1] for c in checks)  # step 2 and the end
    assert json.loads((tmp_path / "ddp" / "config.json").read_text())["global_batch"] == 4
    torch.manual_seed(0)
    start = BaselineDepthNet("resnet18", decoder_channels=(64, 32, 16, 16, 8)).state_dict()
    single, ddp = _weights(tmp_path / "single" / "model.safetensors"), _weights(tmp_path / "ddp" / "model.safetensors")
    half = _weights(tmp_path / "half" / "model.safetensors")
    assert float(single["focal"]) == float(ddp["focal"]) == pytest.approx(519.46961)  # the NYU frames' fy
    start["focal"] = single["focal"]
    assert single.keys() == ddp.keys() == start.keys()
    assert _update_difference(single, ddp, start) < 1e-4
    assert _update_difference(single, half, start) > 1e-2  # a different batch is told apart
    # rank 0's checkpoint loads through the adapter
    report = BaselineAdapter(BaselineDepthNet("resnet18", decoder_channels=(64, 32, 16, 16, 8))).load_checkpoint(
        latest_checkpoint(tmp_path / "ddp") / "model.safetensors")
    assert report.ok, str(report)


def test_bf16_accumulation_clipping_and_a_frozen_encoder(tmp_path):
    require_data("kitti_raw")
    cfg = config(tmp_path / "run", steps=2, precision="bf16", accumulate=2, clip_grad_norm=0.5, checkpoint_every=None,
                 optimizer={"name": "adamw", "lr_encoder": 1e-3, "lr_decoder": 1e-3, "freeze_encoder": True})
    weights = train(cfg)
    log = _csv(tmp_path / "run" / "train_log.csv")
    assert [int(r["step"]) for r in log] == [1, 2]
    assert all(np.isfinite(float(r["loss"])) and float(r["grad_norm"]) > 0 for r in log)
    assert "lr_encoder" not in log[0] and float(log[0]["lr_decoder"]) > 0
    torch.manual_seed(0)
    start = BaselineDepthNet("resnet18", decoder_channels=(64, 32, 16, 16, 8)).state_dict()
    trained = load_file(str(weights))
    assert all(torch.equal(trained[k], start[k]) for k in start if k.startswith("encoder."))
    assert any(not torch.equal(trained[k], start[k]) for k in start if k.startswith("decoder."))
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert json.loads((tmp_path / "run" / "config.json").read_text())["global_batch"] == 4 and summary["steps"] == 2


# ----------------------------------------------------------------------------------------- config


@pytest.mark.parametrize("change, message", [
    (lambda c: c.update(optimiser={"name": "adam"}), "optimiser: unknown key"),
    (lambda c: c["optimizer"].update(lr_encoder=-1), "optimizer.lr_encoder: Input should be greater than 0"),
    (lambda c: c["optimizer"].update(name="lamb"), "optimizer.name: Input should be 'adam', 'adamw' or 'sgd'"),
    (lambda c: c.pop("out_dir"), "out_dir: required key is missing"),
    (lambda c: c.update(steps=None), "give epochs, steps"),
    (lambda c: c["data"]["train"].update(kind="coco"), "data.train: Input tag 'coco'"),
    (lambda c: c["model"].update(factory="no_colon"), "model.factory"),
    (lambda c: c.update(precision="fp8"), "precision"),
    (lambda c: c.update(precision="fp16", device="cpu"), "fp16"),
    (lambda c: c["patches"].update(padding=1.5), "patches.padding"),
])
def test_config_errors_name_the_key(tmp_path, change, message):
    cfg = config(tmp_path / "x")
    change(cfg)
    with pytest.raises(ConfigError) as err:
        load_config(cfg)
    assert message in str(err.value), str(err.value)


def test_config_files_yaml_json_and_their_errors(tmp_path):
    import yaml

    cfg = config(tmp_path / "x")
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    (tmp_path / "c.json").write_text(json.dumps(cfg))
    assert load_config(tmp_path / "c.yaml") == load_config(tmp_path / "c.json")
    (tmp_path / "bad.yaml").write_text("model: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(tmp_path / "bad.yaml")
    with pytest.raises(ConfigError, match="no config file"):
        load_config(tmp_path / "missing.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(tmp_path / "list.yaml")


def test_run_time_config_errors(tmp_path):
    require_data("kitti_raw")
    too_few = config(tmp_path / "a", batch_size=16)
    with pytest.raises(ConfigError, match="fewer than batch_size"):
        train(too_few)
    wrong_focal = config(tmp_path / "b")
    wrong_focal["model"]["options"] = {"focal": 700.0}
    wrong_focal["patches"] = {"size": [64, 96], "focal": 500.0}
    with pytest.raises(ConfigError, match="focal"):
        train(wrong_focal)
    bad_index = config(tmp_path / "c")
    bad_index["data"]["train"]["indices"] = [0, 7]
    with pytest.raises(ConfigError, match="out of range"):
        train(bad_index)
    bad_option = config(tmp_path / "d")
    bad_option["model"]["options"] = {"colour": "red"}
    with pytest.raises(ConfigError, match="model.options"):
        train(bad_option)


def test_cli_reports_config_errors(tmp_path):
    from patchwrap.cli import main

    cfg = config(tmp_path / "x")
    cfg["optimizer"]["betas"] = "fast"
    path = _write(tmp_path / "c.json", cfg)
    assert main(["finetune", str(path)]) == 2


# ----------------------------------------------------------------------------------------- schedules


def test_schedules():
    step = lr_factor(ScheduleConfig(name="step", every_epochs=8, gamma=0.9), total_steps=400, steps_per_epoch=10)
    assert [step(t) for t in (0, 79, 80, 159, 160)] == pytest.approx([1, 1, 0.9, 0.9, 0.81])
    poly = lr_factor(ScheduleConfig(name="poly", power=0.9, end_factor=0.1), total_steps=100, steps_per_epoch=10)
    assert poly(0) == pytest.approx(1.0) and poly(100) == pytest.approx(0.1)
    assert poly(50) == pytest.approx(0.1 + 0.9 * 0.5 ** 0.9)
    cos = lr_factor(ScheduleConfig(name="cosine", warmup_steps=10), total_steps=100, steps_per_epoch=10)
    assert cos(0) == pytest.approx(1 / 11) and cos(9) == pytest.approx(10 / 11 * (1 + np.cos(np.pi * 0.09)) / 2)
    assert cos(50) == pytest.approx(0.5) and cos(100) == pytest.approx(0.0, abs=1e-12)
    assert lr_factor(ScheduleConfig(name="constant"), 10, 1)(7) == 1.0
