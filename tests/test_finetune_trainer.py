"""patchwrap.finetune.train: a small fine-tuning run learns, kill + resume is exact, torchrun DDP equals one process,
config errors are readable."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import warnings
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
    from patchwrap.finetune.build import Subset as _Subset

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


# ----------------------------------------------------------------------------------------- in-process runs on synthetic frames

TINY_MODELS = '''
import warnings

import numpy as np
import torch


def frames(n=4, h=24, w=32, seed=0, empty_every=0):
    """Random images with depth in [2, 12] m, 30 % of it missing; every ``empty_every``-th frame has none."""
    rng = np.random.default_rng(seed)
    items = []
    for i in range(n):
        depth = (2.0 + 10.0 * rng.random((h, w))).astype(np.float32)
        depth[rng.random((h, w)) < 0.3] = 0.0
        if empty_every and i % empty_every == 0:
            depth[:] = 0.0
        K = np.array([[30.0, 0.0, (w - 1) / 2], [0.0, 30.0, (h - 1) / 2], [0.0, 0.0, 1.0]])
        items.append({"image": rng.integers(0, 256, (h, w, 3), dtype=np.uint8), "depth": depth, "K": K, "name": str(i)})
    return items


class HoleyDepth(torch.nn.Module):
    """A two-layer conv net; in eval mode its depth is NaN at pixel (0, 0) and -1 at (0, 1) of every input,
    and it warns once per call."""

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 4, 3, padding=1)
        self.head = torch.nn.Conv2d(4, 1, 1)

    def forward(self, images):
        depth = torch.exp(self.head(torch.relu(self.conv(images)))[:, 0] + 1.5)
        if self.training:
            return depth
        warnings.warn("holey model in eval mode", RuntimeWarning)
        depth = depth.clone()
        depth[:, 0, 0] = float("nan")
        depth[:, 0, 1] = -1.0
        return depth
'''


@pytest.fixture
def tiny_models(tmp_path, monkeypatch):
    """The module ``tiny_trainer_models`` (synthetic frames, a small net with holes in its eval depth) on sys.path."""
    folder = tmp_path / "modules"
    folder.mkdir()
    (folder / "tiny_trainer_models.py").write_text(TINY_MODELS)
    monkeypatch.syspath_prepend(str(folder))
    return "tiny_trainer_models"


def tiny_config(out: Path, module: str, **over) -> dict:
    """A run of HoleyDepth on synthetic frames: 4 images x 3 crops, batch 1 x accumulate 2 = 6 steps an epoch."""
    frames = f"{module}:frames"
    cfg = {
        "model": {"factory": f"{module}:HoleyDepth", "adapter": "callable"},
        "data": {"train": {"kind": "factory", "factory": frames, "kwargs": {"n": 4, "empty_every": 3}},
                 "val": {"kind": "factory", "factory": frames, "kwargs": {"n": 2, "seed": 1}}},
        "patches": {"method": "crop", "size": [12, 16], "patches_per_image": 3},
        "optimizer": {"name": "adamw", "lr_encoder": 1e-2, "lr_decoder": 1e-2},
        "schedule": {"name": "poly"},
        "validation": {"method": "full"},
        "epochs": 2,
        "batch_size": 1,
        "accumulate": 2,
        "device": "cpu",
        "out_dir": str(out),
        "progress": False,
    }
    cfg.update(over)
    return cfg


def test_validation_counts_the_pixels_the_model_made_the_wrapper_drop(tmp_path, tiny_models, capsys):
    out = tmp_path / "run"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        train(tiny_config(out, tiny_models))
    capsys.readouterr()
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    # 2 pixels in each of the 2 validation frames (method full: one patch per frame), 2 validations
    metrics = _csv(out / "metrics.csv")
    assert [r["val_dropped_pixels"] for r in metrics] == ["4", "4"]
    assert json.loads((out / "best.json").read_text())["metrics"]["dropped_pixels"] == 4
    assert messages.count("validation dropped 4 patch pixels with non-finite or non-positive depth") == 2
    assert not [m for m in messages if m.startswith("masking")]
    assert messages.count("holey model in eval mode") == 4  # every other warning is passed on, none hidden


def test_train_log_rows_every_log_every_steps_hold_those_steps_losses(tmp_path, tiny_models, capsys):
    every = tiny_config(tmp_path / "every", tiny_models, steps=8, log_every=1)
    sparse = tiny_config(tmp_path / "sparse", tiny_models, steps=8, log_every=3)
    clipped = tiny_config(tmp_path / "clipped", tiny_models, steps=8, log_every=3, clip_grad_norm=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the holey model's validation warnings
        for cfg in (every, sparse, clipped):
            train(cfg)
    capsys.readouterr()
    by_step = {int(r["step"]): r for r in _csv(tmp_path / "every" / "train_log.csv")}
    assert sorted(by_step) == list(range(1, 9))
    log = _csv(tmp_path / "sparse" / "train_log.csv")
    assert [int(r["step"]) for r in log] == [1, 3, 6, 8]  # the first, every third, the last
    assert [r["loss"] for r in log] == [by_step[int(r["step"])]["loss"] for r in log]
    assert "grad_norm" not in log[0]  # nothing computes it without clipping
    clipped_log = _csv(tmp_path / "clipped" / "train_log.csv")
    assert all(float(r["grad_norm"]) > 0 for r in clipped_log) and len(clipped_log) == 4
    # metrics.csv's train_loss: the mean loss of each epoch's steps
    metrics = _csv(tmp_path / "sparse" / "metrics.csv")
    assert len(metrics) == 2
    for epoch, row in enumerate(metrics):
        steps = [float(r["loss"]) for r in by_step.values() if int(r["epoch"]) == epoch]
        assert float(row["train_loss"]) == pytest.approx(sum(steps) / len(steps), rel=1e-12)
    summary = json.loads((tmp_path / "sparse" / "summary.json").read_text())
    assert summary["first_loss"] == float(by_step[1]["loss"]) and summary["last_loss"] == float(by_step[8]["loss"])
    assert summary["skipped_batches"] > 0  # the frames without depth were met


def test_the_loss_accumulator_keeps_the_step_and_epoch_means_on_the_device():
    from patchwrap.finetune.distributed import Dist as _Dist
    from patchwrap.finetune.run import LossAccumulator as _LossAccumulator

    losses = torch.rand(7, dtype=torch.float32) * 10
    acc = _LossAccumulator(_Dist(), torch.device("cpu"))
    for x in losses[:3]:
        acc.add(x)
    first = acc.close_step()
    assert isinstance(first, torch.Tensor) and first.dtype == torch.float64
    assert float(first) == sum(float(x) for x in losses[:3]) / 3  # the host's float sums, bit for bit
    assert acc.close_step() is None  # a step without a valid micro-batch takes no step
    for x in losses[3:]:
        acc.add(x)
    second = float(acc.close_step())
    assert second == sum(float(x) for x in losses[3:]) / 4
    assert acc.epoch_totals() == [float(first) + second, 2] and acc.epoch_mean() == (float(first) + second) / 2
    acc.start_epoch()
    assert acc.epoch_totals() == [0.0, 0] and acc.epoch_mean() == 0.0
    resumed = _LossAccumulator(_Dist(), torch.device("cpu"), float(first), 1)
    resumed.add(losses[0])
    resumed.close_step()
    assert resumed.epoch_totals() == [float(first) + float(losses[0]), 2]

    class TwoEqualRanks(_Dist):
        def all_sum(self, t: torch.Tensor) -> torch.Tensor:
            return t * 2

    ddp = _LossAccumulator(TwoEqualRanks(rank=0, world=2), torch.device("cpu"))
    ddp.add(losses[0])
    ddp.add(losses[1])
    assert float(ddp.close_step()) == (float(losses[0]) + float(losses[1])) / 2  # sum over 4 batches / 4


def test_a_run_resumed_from_a_mid_epoch_checkpoint_equals_the_uninterrupted_one(tmp_path, tiny_models, capsys):
    import shutil

    whole = tiny_config(tmp_path / "whole", tiny_models, log_every=2, checkpoint_every=1, keep_checkpoints=20)
    resumed = dict(whole, out_dir=str(tmp_path / "resumed"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        train(whole)
        shutil.copytree(tmp_path / "whole" / "checkpoints" / "step_00000004",
                        tmp_path / "resumed" / "checkpoints" / "step_00000004")
        train(resumed, resume=True)
    assert "resuming from" in capsys.readouterr().out
    a, b = _weights(tmp_path / "whole" / "model.safetensors"), _weights(tmp_path / "resumed" / "model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    for name in ("train_log.csv", "metrics.csv"):
        la, lb = _csv(tmp_path / "whole" / name), _csv(tmp_path / "resumed" / name)
        assert [{k: v for k, v in r.items() if k != "seconds"} for r in la] == \
               [{k: v for k, v in r.items() if k != "seconds"} for r in lb], name


# ----------------------------------------------------------------------------------------- resuming with a changed config


def _steady(cfg: dict) -> dict:
    """No empty frames, so every step is taken (6 an epoch)."""
    return dict(cfg, data=dict(cfg["data"], train=dict(cfg["data"]["train"], kwargs={"n": 4})))


def _quiet_train(cfg, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return train(cfg, **kw)


def test_resume_with_more_steps_goes_on_to_the_new_length_and_records_it(tmp_path, tiny_models, capsys):
    # constant schedule: the grown run equals one started with the new length, bit for bit
    short = _steady(tiny_config(tmp_path / "grown", tiny_models, steps=6, epochs=None, schedule={"name": "constant"},
                                log_every=1))
    longer = dict(short, steps=12)
    whole = dict(longer, out_dir=str(tmp_path / "whole"))
    _quiet_train(short)
    assert json.loads((tmp_path / "grown" / "summary.json").read_text())["steps"] == 6
    _quiet_train(longer, resume=True)
    assert "step 6 of 12; steps: 6 -> 12: the run grows from 6 to 12 steps" in capsys.readouterr().out
    _quiet_train(whole)
    a, b = _weights(tmp_path / "whole" / "model.safetensors"), _weights(tmp_path / "grown" / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)
    summary = json.loads((tmp_path / "grown" / "summary.json").read_text())
    assert summary["steps"] == 12 and summary["total_steps"] == 12
    saved = json.loads((tmp_path / "grown" / "config.json").read_text())
    assert saved["config"]["steps"] == 12 and saved["total_steps"] == 12
    assert saved["length_history"] == [{"at_step": 6, "from_total_steps": 6, "to_total_steps": 12,
                                        "steps": {"old": 6, "new": 12}}]


def test_a_grown_run_takes_the_new_lengths_schedule_from_the_resumed_step(tmp_path, tiny_models):
    cfg = _steady(tiny_config(tmp_path / "run", tiny_models, steps=6, epochs=None, log_every=1))  # poly
    _quiet_train(cfg)
    _quiet_train(dict(cfg, steps=12), resume=True)
    rows = _csv(tmp_path / "run" / "train_log.csv")
    old, new = (lr_factor(ScheduleConfig(name="poly"), n, 6) for n in (6, 12))
    # a row's lr is the rate after its step: step s logs factor(s)
    assert [float(r["lr_decoder"]) for r in rows] == pytest.approx(
        [1e-2 * old(s) for s in range(1, 7)] + [1e-2 * new(s) for s in range(7, 13)])
    assert float(rows[5]["lr_decoder"]) == 0.0 and float(rows[6]["lr_decoder"]) > 0.0


def test_resume_refuses_a_changed_config_and_names_the_keys(tmp_path, tiny_models, capsys):
    cfg = _steady(tiny_config(tmp_path / "run", tiny_models, steps=6, epochs=None))
    _quiet_train(cfg)
    changed = dict(cfg, steps=12, optimizer=dict(cfg["optimizer"], lr_decoder=2e-2),
                   patches=dict(cfg["patches"], patches_per_image=4))
    with pytest.raises(ConfigError) as err:
        _quiet_train(changed, resume=True)
    msg = str(err.value)
    assert "2 key(s)" in msg and "optimizer.lr_decoder: 0.01 -> 0.02" in msg and "patches.patches_per_image: 3 -> 4" in msg
    assert "steps" not in msg.split("key(s):")[1].split(".")[0]
    with pytest.raises(ConfigError, match=r"shrink from 6 to 3 optimiser steps \(steps: 6 -> 3\)"):
        _quiet_train(dict(cfg, steps=3), resume=True)
    # where the run lives and how it reports may change; the run is finished, so nothing more happens
    _quiet_train(dict(cfg, progress=True, log_every=3, keep_checkpoints=5), resume=True)
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["steps"] == 6
    capsys.readouterr()


# ----------------------------------------------------------------------------------------- paths in config files


def test_relative_paths_in_a_config_file_resolve_against_its_folder(tmp_path, tiny_models, monkeypatch):
    import yaml

    folder = tmp_path / "configs"
    folder.mkdir()
    cfg = tiny_config(Path("../runs/a"), tiny_models)
    cfg["out_dir"] = "../runs/a"
    cfg["model"]["checkpoint"] = "w/start.safetensors"
    cfg["data"]["train"]["kwargs"]["cache_dir"] = "cache"
    cfg["data"]["val"] = {"kind": "manifest", "path": "data/val"}
    (folder / "c.yaml").write_text(yaml.safe_dump(cfg))
    monkeypatch.chdir(tmp_path / "..")  # anywhere else
    loaded = load_config(folder / "c.yaml")
    assert loaded.out_dir == tmp_path / "runs" / "a"
    assert loaded.model.checkpoint == folder / "w" / "start.safetensors"
    assert loaded.data.train.kwargs == {"n": 4, "empty_every": 3, "cache_dir": str(folder / "cache")}
    assert loaded.data.val.path == folder / "data" / "val"
    in_python = load_config(cfg)  # a dict keeps its paths as given (relative to the working directory)
    assert in_python.out_dir == Path("../runs/a") and in_python.data.val.path == Path("data/val")
    with pytest.raises(ConfigError, match=f"model.checkpoint: no file {folder / 'w' / 'start.safetensors'}"):
        _quiet_train(loaded)
    del cfg["model"]["checkpoint"]
    del cfg["data"]["train"]["kwargs"]["cache_dir"]  # the test frames take none
    (folder / "c.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(ConfigError, match=f"data.val.path: no file {folder / 'data' / 'val' / 'manifest.json'}"):
        _quiet_train(folder / "c.yaml")
    with pytest.raises(ConfigError, match=f"tried {tmp_path / 'nothing.yaml'}"):
        load_config(tmp_path / "nothing.yaml")


def test_the_street_world_example_config_needs_nothing_outside_the_clone():
    cfg = load_config(REPO / "finetune" / "configs" / "street_world_warp.yaml")
    assert cfg.out_dir == REPO / "outputs" / "finetune" / "street_world_warp"
    assert cfg.data.train.kind == "factory" and cfg.data.train.factory == "patchwrap.evals.reproduce:world_split"
    assert cfg.data.train.kwargs["cache_dir"] == str(REPO / "outputs" / "world" / "cache")
    assert cfg.data.val.kwargs["split"] == "val" and cfg.model.checkpoint is None
