"""``patchwrap.finetune.train(config)``: fine-tune a depth model on warped patches through its adapter.

One loop for one process and for ``torchrun --nproc_per_node N`` (DDP: NCCL on GPUs, gloo on CPU; a
``DistributedSampler`` splits each epoch; rank 0 alone validates and writes). The adapter's
``forward_train`` is wrapped in ``TrainForward``, a module whose ``forward`` runs it, so DDP reduces
its gradients. The network sees exactly what it sees at inference: the patch of ``patchwrap.finetune.PatchDataset``
through ``patchwrap.model.model_input`` (padding to the stride; never a resize that would change the focal a
camera-less model must see).

Written under ``out_dir``: ``checkpoints/step_XXXXXXXX/`` (``model.safetensors`` + ``training_state.pt``:
optimiser, schedule, loss scaler, step, data position, RNG states; a folder appears only when complete,
so a kill at any moment leaves the last good checkpoint), ``best.safetensors`` and ``best.json`` (the
best validation epoch), ``model.safetensors`` (final weights), ``metrics.csv`` (one row per epoch),
``train_log.csv`` (every ``log_every`` steps), ``config.json`` (the config and the resolved patch
size and focal), ``summary.json``; TensorBoard events when ``tensorboard`` is installed. Weights files
hold the family model's own state dict: ``adapter.load_checkpoint(path)`` reads them.

The loss stays on the device: it is read (one host sync) only at the steps ``train_log.csv`` logs (the
first, every ``log_every``-th, the last) and at the end of an epoch or a checkpoint; under DDP each step
also brings the processes' count of micro-batches with a valid pixel to the host, since it decides whether
the step is taken. A step's loss is the mean of its micro-batch losses over the micro-batches with a
valid pixel, of all processes. A ``train_log.csv`` row holds its step's loss, ``grad_norm`` (only with
``clip_grad_norm``: the norm before clipping) and ``seconds`` (the mean time of the steps since the
previous row); ``metrics.csv``'s ``train_loss`` is the mean step loss of the epoch, and
``val_dropped_pixels`` counts the patch pixels validation masked because the model returned non-finite or
non-positive depth there.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import random
import re
import shutil
import time
import warnings
from collections.abc import Iterator, Sequence
from contextlib import nullcontext
from itertools import islice
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from patchwrap.cameras.intrinsics import Intrinsics
from patchwrap.data.io import atomic_write, write_json
from patchwrap.model.adapter import DepthAdapter
from patchwrap.model.model_input import plan_model_input
from patchwrap.model.registry import get_adapter, import_object
from patchwrap.planning.layout import plan_layout

from .config import ConfigError, DatasetConfig, OptimizerConfig, TrainConfig, load_config
from .data import PatchDataset
from .forward import TrainForward, TrainingLoss, build_loss
from .losses import NoValidPixelsError
from .schedules import lr_factor

__all__ = ["train", "TrainForward", "build_adapter", "build_dataset", "build_loss", "latest_checkpoint", "TrainingLoss"]

_LOWER_IS_BETTER = {"abs_rel", "sq_rel", "rmse", "rmse_log", "silog", "log10"}
_AMP = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


# ---------------------------------------------------------------------------------------------
# Building the pieces from the config.


def _require(path: Path, what: str, folder: bool = False) -> None:
    """A ``ConfigError`` naming the config key and the absolute path tried when ``path`` is not there."""
    ok = path.is_dir() if folder else path.is_file()
    if not ok:
        raise ConfigError(f"{what}: no {'folder' if folder else 'file'} {Path(path).absolute()} (relative paths in a "
                          "config file are relative to its folder; in a dict, to the working directory)")


def build_dataset(cfg: DatasetConfig, where: str = "data") -> Sequence[dict[str, Any]]:
    """The data set a config section names (an ``patchwrap.evals.datasets`` reader or a factory's), subset by
    ``indices``; a missing file or folder is a ``ConfigError`` that names ``where`` (the key) and the absolute path."""
    from patchwrap.evals import datasets as d

    if cfg.kind == "manifest":
        _require(cfg.path / "manifest.json", f"{where}.path")
    elif cfg.kind == "kitti_eigen":
        _require(cfg.raw_root, f"{where}.raw_root", folder=True)
        _require(cfg.depth_root, f"{where}.depth_root", folder=True)
        _require(cfg.split_file, f"{where}.split_file")
    elif cfg.kind in ("nyu", "cityscapes"):
        _require(cfg.root, f"{where}.root", folder=True)
        if cfg.kind == "nyu" and cfg.split_file is not None:
            _require(cfg.split_file, f"{where}.split_file")
    if cfg.kind == "manifest":
        ds = d.ManifestDataset(cfg.path)
    elif cfg.kind == "kitti_eigen":
        ds = d.KITTIEigen(cfg.raw_root, cfg.depth_root, cfg.split_file)
    elif cfg.kind == "nyu":
        ds = d.NYUv2(cfg.root, cfg.split_file)
    elif cfg.kind == "cityscapes":
        ds = d.Cityscapes(cfg.root, cfg.split)
    else:
        factory = import_object(cfg.factory, "data factory")
        ds = factory(**cfg.kwargs)
    if cfg.indices is not None:
        bad = [i for i in cfg.indices if i >= len(ds)]
        if bad:
            raise ConfigError(f"{where}.indices {bad} out of range for a data set of {len(ds)} items")
        ds = _Subset(ds, cfg.indices)
    return ds


class _Subset:
    def __init__(self, base: Sequence[dict[str, Any]], indices: Sequence[int]) -> None:
        self.base, self.indices = base, list(indices)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.base[self.indices[i]]


def build_adapter(cfg: TrainConfig) -> DepthAdapter:
    """The family model built by ``model.factory`` inside its registered adapter, checkpoint loaded."""
    m = cfg.model
    factory = import_object(m.factory, "model.factory")
    if not callable(factory):
        raise ConfigError(f"model.factory {m.factory!r} is not callable")
    model = factory(**m.kwargs)
    adapter_cls = get_adapter(m.adapter)
    options = dict(m.options)
    if m.constraints is not None:
        options["constraints"] = m.constraints
    try:
        adapter = adapter_cls(model, **options)
    except TypeError as exc:
        raise ConfigError(f"model.options do not fit adapter {m.adapter!r}: {exc}") from None
    if not isinstance(adapter, DepthAdapter):
        raise ConfigError(f"adapter {m.adapter!r} is not a DepthAdapter (it has no forward_train to train with)")
    if m.encoder_prefixes is not None:
        adapter.encoder_prefixes = tuple(m.encoder_prefixes)
    if m.checkpoint is not None:
        _require(Path(m.checkpoint), "model.checkpoint")
        report = adapter.load_checkpoint(m.checkpoint, strict=m.strict_checkpoint)
        if not report.ok:
            warnings.warn(str(report), RuntimeWarning, stacklevel=2)
    return adapter


# ---------------------------------------------------------------------------------------------
# Distributed helpers.


@dataclasses.dataclass(frozen=True)
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()

    def all_sum(self, t: torch.Tensor) -> torch.Tensor:
        """``t`` summed over the processes, in place, on its device."""
        if self.world > 1:
            dist.all_reduce(t)
        return t


def _init_distributed(device_option: Optional[str]) -> tuple[_Dist, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:
        local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        use_cuda = torch.cuda.is_available() and (device_option is None or device_option.startswith("cuda"))
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if use_cuda else "gloo")
        d = _Dist(dist.get_rank(), dist.get_world_size(), local_rank)
        if use_cuda:
            torch.cuda.set_device(local_rank)
            return d, torch.device("cuda", local_rank)
        return d, torch.device("cpu")
    if device_option is not None:
        return _Dist(), torch.device(device_option)
    return _Dist(), torch.device("cuda" if torch.cuda.is_available() else "cpu")


class _SkipSampler(torch.utils.data.Sampler):
    """The first ``skip`` indices of ``sampler`` left out (a run resumed in the middle of an epoch)."""

    def __init__(self, sampler: torch.utils.data.Sampler, skip: int) -> None:
        self.sampler, self.skip = sampler, skip

    def __iter__(self) -> Iterator[int]:
        return islice(iter(self.sampler), self.skip, None)

    def __len__(self) -> int:
        return max(0, len(self.sampler) - self.skip)


# ---------------------------------------------------------------------------------------------
# Checkpoints.


def latest_checkpoint(out_dir: Union[str, Path]) -> Optional[Path]:
    """The newest complete checkpoint folder of a run, or None."""
    root = Path(out_dir) / "checkpoints"
    if not root.is_dir():
        return None
    done = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("step_")
                  and (p / "model.safetensors").is_file() and (p / "training_state.pt").is_file())
    return done[-1] if done else None


def _save_weights(path: Path, model: nn.Module, metadata: dict[str, str]) -> None:
    from safetensors.torch import save_model

    atomic_write(path, lambda tmp: save_model(model, tmp, metadata=metadata))


def _rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    return {"torch": torch.get_rng_state(), "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)),
                                                        int(np_state[2]), int(np_state[3]), float(np_state[4])],
            "python": random.getstate(), "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _save_checkpoint(out_dir: Path, step: int, model: nn.Module, state: dict[str, Any], metadata: dict[str, str],
                     keep: int) -> Path:
    root = out_dir / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step_{step:08d}"
    tmp = root / f".tmp-{final.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    from safetensors.torch import save_model

    save_model(model, str(tmp / "model.safetensors"), metadata=metadata)
    torch.save(state, tmp / "training_state.pt")
    for f in tmp.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    done = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("step_"))
    for old in done[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    for stale in root.glob(".tmp-*"):
        if stale != tmp:
            shutil.rmtree(stale, ignore_errors=True)
    return final


def _write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    if not rows:
        return
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(rows)
    text = buf.getvalue()
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


# ---------------------------------------------------------------------------------------------
# The run.


def _resolve_patches(cfg: TrainConfig, adapter: DepthAdapter, dataset) -> tuple[Optional[tuple[int, int]], Optional[float]]:
    p = cfg.patches
    c = adapter.constraints
    if p.method == "full":
        if p.size is not None or p.focal is not None:
            raise ConfigError("patches.size and patches.focal do not apply to method 'full' (the whole image is fed)")
        return None, None
    focal = p.focal
    if p.method == "warp" and c.render_focal is not None:
        if focal is not None and abs(focal / c.render_focal - 1) > 1e-6:
            raise ConfigError(f"patches.focal {focal} differs from the focal the adapter's model must see "
                              f"({c.render_focal}): its metric depth belongs to that focal")
        focal = c.render_focal
    if p.method == "crop" and p.focal is not None:
        raise ConfigError("patches.focal needs method 'warp' (a crop keeps the image focal)")
    size = p.size
    if size is None:
        item = dataset[0]
        image = np.asarray(item["image"])
        layout = plan_layout(image.shape[:2], _item_camera(item), constraints=c, method=p.method, focal=focal,
                             padding=p.padding, rotation=p.rotation, down=p.down)
        size = layout.patch_size
        focal = layout.focal if p.method == "warp" else None
    tf = plan_model_input(tuple(size), c)
    if tf.resized != tuple(size) and c.render_focal is not None:
        raise ConfigError(f"patches.size {tuple(size)} would be resized to {tf.resized} before the network, changing "
                          f"the focal it sees (render_focal {c.render_focal}); pick a size the constraints accept: "
                          f"{'; '.join(c.size_violations(tuple(size)))}")
    return (int(size[0]), int(size[1])), focal


def _set_train_mode(module: TrainForward, freeze_norm: bool, freeze_encoder: bool) -> None:
    """Train mode, except batch norms under ``freeze_norm`` and the whole encoder under ``freeze_encoder``
    (a frozen encoder keeps its running statistics too)."""
    module.train()
    adapter = module.adapter
    for name, m in adapter.model.named_modules():
        in_encoder = bool(name) and (name + ".").startswith(tuple(adapter.encoder_prefixes))
        if (freeze_encoder and in_encoder) or (freeze_norm and isinstance(m, nn.modules.batchnorm._BatchNorm)):
            m.eval()


def _validate(adapter: DepthAdapter, dataset, cfg: TrainConfig, size, focal, device: torch.device) -> dict[str, float]:
    """``PatchWrapper``'s metrics over the validation set (``patchwrap.evals.metrics.aggregate``) plus
    ``dropped_pixels``: the patch pixels it masked because the model returned non-finite or non-positive depth
    there (``PatchWrapper.masked_pixels``), summed over the images and reported in one RuntimeWarning; every other
    warning passes as it is."""
    from patchwrap.evals.metrics import aggregate, depth_metrics
    from patchwrap.wrapper import PatchWrapper

    v = cfg.validation
    method = v.method or cfg.patches.method
    opts: dict[str, Any] = dict(method=method, batch_size=v.batch_size, device=device,
                                padding=cfg.patches.padding, rotation=cfg.patches.rotation, down=cfg.patches.down)
    if method != "full" and size is not None:
        opts["patch_size"] = size
    if method == "warp" and focal is not None and adapter.constraints.render_focal is None:
        opts["focal"] = focal
    dtype = {"bf16": "bfloat16", "fp16": "float16"}.get(cfg.precision)
    with warnings.catch_warnings():
        # counted below and reported once per validation (the wrapper would warn once per wrapper)
        warnings.filterwarnings("ignore", message="masking .* patch pixels", category=RuntimeWarning)
        wrapper = PatchWrapper(adapter, dtype=dtype, invalid_depth="mask", **opts)
        rows = []
        n = len(dataset) if v.max_images is None else min(v.max_images, len(dataset))
        for i in range(n):
            item = dataset[i]
            pred = wrapper.predict(item["image"], _item_camera(item), depth_kind=item.get("depth_kind"))
            rows.append(depth_metrics(pred.depth, item["depth"], pred.valid, min_depth=v.min_depth,
                                      max_depth=v.max_depth, crop=v.crop))
    dropped = wrapper.masked_pixels
    if dropped:
        warnings.warn(f"validation dropped {dropped} patch pixels with non-finite or non-positive depth",
                      RuntimeWarning, stacklevel=2)
    return {**aggregate(rows), "dropped_pixels": dropped}


def _item_camera(item: dict[str, Any]) -> Any:
    """What an item is seen by: its pinhole ``"K"`` when it has one and no other camera, else its ``"camera"`` (any
    ``patchwrap.cameras`` camera, or its dict)."""
    from patchwrap.cameras import as_camera

    camera = item.get("camera")
    if camera is not None:
        camera = as_camera(camera, np.asarray(item["image"]).shape[:2], "camera")
    if camera is None or (camera.is_pinhole and "K" in item):
        return item["K"]
    return camera


def _item_focal(item: dict[str, Any]) -> float:
    """The focal warp patches of an item default to (``PatchDataset``): fy of a K, else the camera's
    ``focal_per_radian`` (fy of a pinhole)."""
    camera = _item_camera(item)
    if hasattr(camera, "focal_per_radian"):
        return float(camera.focal_per_radian)
    return Intrinsics.from_matrix(camera).fy


def _mark_training_focal(model: Any, focal: Optional[float]) -> None:
    """A camera-less net that keeps its training focal as a ``focal`` buffer (``patchwrap.adapters.baseline``) gets it."""
    buf = getattr(model, "focal", None)
    if focal is not None and isinstance(buf, torch.Tensor) and buf.numel() == 1 and buf.dtype.is_floating_point:
        with torch.no_grad():
            buf.fill_(float(focal))


def _trainable_adapter(cfg: TrainConfig, device: torch.device) -> DepthAdapter:
    """``build_adapter``'s adapter, its model (a ``torch.nn.Module``) on ``device``."""
    adapter = build_adapter(cfg)
    if not isinstance(adapter.model, nn.Module):
        raise ConfigError(f"model.factory {cfg.model.factory!r} built a {type(adapter.model).__name__}, not a "
                          "torch.nn.Module: there are no parameters to train")
    adapter.model.to(device)
    return adapter


def _training_patches(cfg: TrainConfig, adapter: DepthAdapter, train_set: Sequence[dict[str, Any]]
                      ) -> tuple[PatchDataset, tuple[int, int], Optional[float]]:
    """The training patches as ``cfg.patches`` says, their size (the image's for method ``full``) and focal."""
    size, focal = _resolve_patches(cfg, adapter, train_set)
    p = cfg.patches
    patches = PatchDataset(train_set, method=p.method, patch_size=size, focal=focal, patches_per_image=p.patches_per_image,
                           padding=p.padding, rotation=p.rotation, down=p.down, augment=p.augment,
                           flip_probability=p.flip_probability,
                           max_roll_deg=p.max_roll_deg, jitter=p.jitter, fill=adapter.constraints.pad_value, seed=cfg.seed)
    if size is None:
        h, w = np.asarray(train_set[0]["image"]).shape[:2]
        size = (int(h), int(w))
    return patches, size, focal


def _build_optimizer(adapter: DepthAdapter, o: OptimizerConfig) -> torch.optim.Optimizer:
    """Adam, AdamW or SGD over an encoder group (``lr_encoder``; none when frozen) and a decoder group."""
    enc, dec = adapter.encoder_parameters(), adapter.decoder_parameters()
    if o.freeze_encoder:
        for q in enc:
            q.requires_grad_(False)
    groups = [{"params": [q for q in dec if q.requires_grad], "lr": o.lr_decoder, "name": "decoder"}]
    if enc and not o.freeze_encoder:
        groups.insert(0, {"params": enc, "lr": o.lr_encoder, "name": "encoder"})
    if not any(g["params"] for g in groups):
        raise ConfigError("the model has no trainable parameter (check model.encoder_prefixes and "
                          "optimizer.freeze_encoder)")
    if o.name == "sgd":
        return torch.optim.SGD(groups, momentum=o.momentum, weight_decay=o.weight_decay)
    opt_cls = torch.optim.AdamW if o.name == "adamw" else torch.optim.Adam
    return opt_cls(groups, betas=o.betas, eps=o.eps, weight_decay=o.weight_decay)


def _count_steps(cfg: TrainConfig, per_process: int, n_patches: int, n_images: int, world: int) -> tuple[int, int]:
    """(optimiser steps per epoch, optimiser steps of the run) when each process sees ``per_process`` patches an epoch."""
    steps_per_epoch = per_process // cfg.batch_size // cfg.accumulate
    if steps_per_epoch < 1:
        raise ConfigError(f"an epoch has {n_patches} patches ({n_images} images x {cfg.patches.patches_per_image}) for "
                          f"{world} process(es): fewer than batch_size x accumulate = "
                          f"{cfg.batch_size * cfg.accumulate}; raise patches.patches_per_image or lower batch_size")
    total_steps = min(v for v in (cfg.steps, None if cfg.epochs is None else cfg.epochs * steps_per_epoch) if v is not None)
    return steps_per_epoch, total_steps


def _build_schedule(cfg: TrainConfig, optimizer: torch.optim.Optimizer, total_steps: int, steps_per_epoch: int,
                    device: torch.device) -> tuple[torch.optim.lr_scheduler.LambdaLR, torch.amp.GradScaler]:
    """The learning-rate schedule (a factor per optimiser step) and the loss scaler (active under fp16 only)."""
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_factor(cfg.schedule, total_steps, steps_per_epoch))
    if cfg.precision == "fp16" and device.type != "cuda":
        raise ConfigError("precision 'fp16' needs a CUDA device; use 'bf16' on CPU")
    return scheduler, torch.amp.GradScaler(device.type, enabled=cfg.precision == "fp16")


def _new_progress() -> dict[str, Any]:
    """The progress of a run that has not taken a step (saved in every checkpoint, with ``epoch_loss``)."""
    return {"step": 0, "epoch": 0, "micro_in_epoch": 0, "skipped": 0, "log": [], "metrics": [], "best": None,
            "step_seconds": [0.0, 0]}


def _load_checkpoint(folder: Path, adapter: DepthAdapter, optimizer: torch.optim.Optimizer,
                     scheduler: torch.optim.lr_scheduler.LambdaLR, scaler: torch.amp.GradScaler,
                     device: torch.device) -> dict[str, Any]:
    """Loads a checkpoint's weights and its optimiser, schedule, loss scaler and RNG states; returns its progress."""
    from safetensors.torch import load_model

    load_model(adapter.model, str(folder / "model.safetensors"), device=str(device))
    saved = torch.load(folder / "training_state.pt", map_location="cpu", weights_only=True)
    optimizer.load_state_dict(saved["optimizer"])
    scheduler.load_state_dict(saved["scheduler"])
    scaler.load_state_dict(saved["scaler"])
    _set_rng_state(saved["rng"])
    return saved["progress"]


class _LossAccumulator:
    """The training loss summed on the device, so that no step waits for the device to read it.

    ``add`` takes a micro-batch's loss. ``close_step`` sums the step's over the processes and returns the
    step's loss on the device: the mean of its micro-batch losses (the batches with a valid pixel, all
    processes), or None when there was none; it adds that loss to the epoch. ``epoch_mean`` reads the mean
    step loss of the epoch. The sums are float64, as the host's Python floats were (float32 on MPS).
    """

    def __init__(self, d: _Dist, device: torch.device, epoch_sum: float = 0.0, epoch_steps: int = 0) -> None:
        self.d, self.device = d, device
        self.dtype = torch.float32 if device.type == "mps" else torch.float64
        self.epoch_sum = torch.tensor(float(epoch_sum), dtype=self.dtype, device=device)
        self.epoch_steps = int(epoch_steps)
        self._start_step()

    def _start_step(self) -> None:
        self.step_sum = torch.zeros((), dtype=self.dtype, device=self.device)
        self.step_count = 0

    def add(self, loss: torch.Tensor) -> None:
        """Adds a micro-batch's loss to the step, on the device."""
        self.step_sum = self.step_sum + loss.detach().to(self.dtype)
        self.step_count += 1

    def close_step(self) -> Optional[torch.Tensor]:
        """The step's loss on the device (None when no micro-batch counted), added to the epoch."""
        total, count = self.step_sum, self.step_count
        if self.d.world > 1:  # whether any process had a valid batch decides the step: the count comes to the host
            both = self.d.all_sum(torch.stack([total, torch.tensor(float(count), dtype=self.dtype, device=self.device)]))
            total, count = both[0], int(both[1].item())
        self._start_step()
        if count == 0:
            return None
        step_loss = total / count
        self.epoch_sum = self.epoch_sum + step_loss
        self.epoch_steps += 1
        return step_loss

    def epoch_totals(self) -> list[Any]:
        """[sum of the epoch's step losses, its steps] on the host (a checkpoint's ``epoch_loss``)."""
        return [float(self.epoch_sum), self.epoch_steps]

    def epoch_mean(self) -> float:
        """The mean step loss of the epoch so far, on the host."""
        return float(self.epoch_sum) / max(1, self.epoch_steps)

    def start_epoch(self) -> None:
        """Starts a new epoch's sums."""
        self.epoch_sum = torch.zeros((), dtype=self.dtype, device=self.device)
        self.epoch_steps = 0


@dataclasses.dataclass
class _Run:
    """What the steps of one run share: the config and process, the model and its optimisation, the progress."""

    cfg: TrainConfig
    d: _Dist
    device: torch.device
    out: Path
    adapter: DepthAdapter
    module: TrainForward
    net: nn.Module
    loss_fn: TrainingLoss
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler
    losses: _LossAccumulator
    state: dict[str, Any]
    metadata: dict[str, str]
    size: tuple[int, int]
    focal: Optional[float]
    total_steps: int
    steps_per_epoch: int
    writer: Any
    bar: Any
    ddp_checks: list[list[float]] = dataclasses.field(default_factory=list)
    window: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0])


def _learning_rates(optimizer: torch.optim.Optimizer) -> dict[str, float]:
    """``lr_<group name>`` of each parameter group, as logged."""
    return {f"lr_{g.get('name', i)}": g["lr"] for i, g in enumerate(optimizer.param_groups)}


def _micro_batch_loss(run: _Run, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """One micro-batch's loss (forward under autocast, loss in float32), added to the step's sum; a batch
    without a valid pixel is counted as skipped and gives a zero loss that keeps every process's backward
    (and DDP) in step."""
    device = run.device
    images, K = batch["image"].to(device, non_blocking=True), batch["K"].to(device, non_blocking=True)
    target = batch["depth"].to(device, non_blocking=True)
    mask = batch["valid"].to(device, non_blocking=True)
    amp_dtype = _AMP[run.cfg.precision]
    with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
        outputs = run.net(images, K)
    outputs = {k: (v.float() if isinstance(v, torch.Tensor) and v.is_floating_point() else v) for k, v in outputs.items()}
    try:
        loss = run.loss_fn(outputs, target, mask)
    except NoValidPixelsError:
        run.state["skipped"] += 1
        return outputs["depth"].sum() * 0.0
    run.losses.add(loss)
    return loss


def _train_step(run: _Run, micro_batches: Iterator[dict[str, torch.Tensor]]
                ) -> Optional[tuple[torch.Tensor, Optional[torch.Tensor]]]:
    """One optimiser step over ``accumulate`` micro-batches: forward, loss and scaled backward of each (DDP
    reduces the gradients at the last), then clipping, the optimiser and the schedule. Returns the step's
    loss and gradient norm (None without clipping) on the device, or None, with no step taken, when no
    micro-batch of any process had a valid pixel."""
    cfg, d = run.cfg, run.d
    for i, batch in enumerate(micro_batches):
        run.state["micro_in_epoch"] += 1
        last_micro = i + 1 == cfg.accumulate
        with run.net.no_sync() if d.world > 1 and not last_micro else nullcontext():
            loss = _micro_batch_loss(run, batch)
            run.scaler.scale(loss / cfg.accumulate).backward()
    step_loss = run.losses.close_step()
    if step_loss is None:
        run.optimizer.zero_grad(set_to_none=True)
        return None
    grad_norm = None
    if cfg.clip_grad_norm is not None:
        run.scaler.unscale_(run.optimizer)
        grad_norm = torch.nn.utils.clip_grad_norm_(run.module.parameters(), cfg.clip_grad_norm)
    run.scaler.step(run.optimizer)
    run.scaler.update()
    run.scheduler.step()
    run.optimizer.zero_grad(set_to_none=True)
    run.state["step"] += 1
    return step_loss, grad_norm


def _read_step(step_loss: torch.Tensor, grad_norm: Optional[torch.Tensor]) -> tuple[float, Optional[float]]:
    """The step's loss and gradient norm on the host: one sync with the device."""
    if grad_norm is None:
        return step_loss.item(), None
    loss, norm = torch.stack([step_loss, grad_norm.to(step_loss.dtype)]).tolist()
    return loss, norm


def _record_step(run: _Run, epoch: int, step_loss: torch.Tensor, grad_norm: Optional[torch.Tensor],
                 started: float) -> None:
    """Times the step just taken; the first, every ``log_every``-th and the last step also read its loss (and
    gradient norm) from the device for a train_log.csv row, TensorBoard and the progress bar.

    A row's ``loss`` is that step's loss (see ``_LossAccumulator``), ``grad_norm`` (with clipping only) its
    gradient norm before clipping, ``seconds`` the mean time of the steps since the previous row.
    """
    state = run.state
    step = state["step"]
    logged = step % run.cfg.log_every == 0 or step == 1 or step == run.total_steps
    values = _read_step(step_loss, grad_norm) if logged else None
    seconds = time.perf_counter() - started
    state["step_seconds"][0] += seconds
    state["step_seconds"][1] += 1
    run.window[0] += seconds
    run.window[1] += 1
    if values is not None:
        loss, norm = values
        row = {"step": step, "epoch": epoch, "loss": loss, **_learning_rates(run.optimizer),
               **({} if norm is None else {"grad_norm": norm}), "seconds": run.window[0] / run.window[1]}
        state["log"].append(row)
        run.window = [0.0, 0]
        if run.writer is not None:
            run.writer.add_scalar("train/loss", loss, step)
        run.bar.set_postfix(loss=f"{loss:.4f}", lr=f"{run.optimizer.param_groups[-1]['lr']:.2e}")
    run.bar.update(1)


def _write_checkpoint(run: _Run) -> None:
    """Rank 0 writes ``checkpoints/step_XXXXXXXX`` (weights; optimiser, schedule, loss scaler, RNG states and
    progress) and train_log.csv; every process waits for it."""
    if run.d.main:
        progress = {**run.state, "epoch_loss": run.losses.epoch_totals()}
        full = {"optimizer": run.optimizer.state_dict(), "scheduler": run.scheduler.state_dict(),
                "scaler": run.scaler.state_dict(), "rng": _rng_state(), "progress": progress}
        _save_checkpoint(run.out, run.state["step"], run.adapter.model, full, run.metadata, run.cfg.keep_checkpoints)
        _write_csv(run.out / "train_log.csv", run.state["log"])
    run.d.barrier()


def _train_epoch(run: _Run, patches: PatchDataset, sampler: torch.utils.data.DistributedSampler) -> None:
    """The optimiser steps left in the current epoch (after a resumed checkpoint, those after it), up to the
    run's last step, with a checkpoint every ``checkpoint_every`` steps within the epoch."""
    cfg, state = run.cfg, run.state
    epoch = state["epoch"]
    sampler.set_epoch(epoch)
    patches.set_epoch(epoch)
    loader = torch.utils.data.DataLoader(
        patches, batch_size=cfg.batch_size, sampler=_SkipSampler(sampler, state["micro_in_epoch"] * cfg.batch_size),
        num_workers=cfg.num_workers, drop_last=True, generator=torch.Generator().manual_seed(cfg.seed + epoch),
        pin_memory=run.device.type == "cuda")
    _set_train_mode(run.module, cfg.optimizer.freeze_norm, cfg.optimizer.freeze_encoder)
    run.optimizer.zero_grad(set_to_none=True)
    micro_per_epoch = run.steps_per_epoch * cfg.accumulate
    batches = iter(loader)
    started = time.perf_counter()
    for _ in range((micro_per_epoch - state["micro_in_epoch"]) // cfg.accumulate):
        taken = _train_step(run, islice(batches, cfg.accumulate))
        if taken is None:
            continue
        _record_step(run, epoch, *taken, started)
        started = time.perf_counter()
        if state["step"] >= run.total_steps or state["micro_in_epoch"] >= micro_per_epoch:
            break
        if cfg.checkpoint_every and state["step"] % cfg.checkpoint_every == 0:
            if run.d.world > 1:
                run.ddp_checks.append(_parameter_checksums(run.module, run.d, run.device))
            _write_checkpoint(run)


def _keep_best(run: _Run, epoch: int, metrics: dict[str, float]) -> None:
    """Records the validation as the best so far, with ``best.safetensors`` and ``best.json``, when its metric is."""
    name = run.cfg.validation.metric
    value, best = metrics[name], run.state["best"]
    better = best is None or (not math.isnan(value) and (
        value < best["value"] if name in _LOWER_IS_BETTER else value > best["value"]))
    if better:
        run.state["best"] = {"epoch": epoch, "step": run.state["step"], "metric": name, "value": value,
                             "metrics": metrics}
        _save_weights(run.out / "best.safetensors", run.adapter.model, run.metadata)
        write_json(run.out / "best.json", run.state["best"])


def _end_epoch(run: _Run, val_set: Optional[Sequence[dict[str, Any]]]) -> None:
    """The epoch's metrics.csv row (mean step loss; validation when due, rank 0), then the epoch's checkpoint."""
    cfg, state, d = run.cfg, run.state, run.d
    epoch = state["epoch"]
    row: dict[str, Any] = {"epoch": epoch, "step": state["step"], "train_loss": run.losses.epoch_mean(),
                           "skipped_batches": state["skipped"], **_learning_rates(run.optimizer)}
    last = state["step"] >= run.total_steps
    if val_set is not None and (last or (epoch + 1) % cfg.validation.every_epochs == 0):
        if d.main:
            metrics = _validate(run.adapter, val_set, cfg, run.size, run.focal, run.device)
            row.update({f"val_{k}": v for k, v in metrics.items()})
            _keep_best(run, epoch, metrics)
            if run.writer is not None:
                for k, v in metrics.items():
                    run.writer.add_scalar(f"val/{k}", v, state["step"])
            run.bar.write(f"epoch {epoch}: train loss {row['train_loss']:.4f}, val {cfg.validation.metric} "
                          f"{metrics[cfg.validation.metric]:.4f}")
        _set_train_mode(run.module, cfg.optimizer.freeze_norm, cfg.optimizer.freeze_encoder)
        d.barrier()
    state["metrics"].append(row)
    if d.main:
        _write_csv(run.out / "metrics.csv", state["metrics"])
    state["epoch"] += 1
    state["micro_in_epoch"] = 0
    run.losses.start_epoch()
    if d.world > 1:
        run.ddp_checks.append(_parameter_checksums(run.module, d, run.device))
    _write_checkpoint(run)


def _finish(run: _Run) -> Path:
    """Writes the final weights, train_log.csv and summary.json (rank 0); returns the best weights, else the final."""
    state, out = run.state, run.out
    final = out / "model.safetensors"
    if run.d.main:
        _save_weights(final, run.adapter.model, run.metadata)
        _write_csv(out / "train_log.csv", state["log"])
        log = state["log"]
        write_json(out / "summary.json", {
            "steps": state["step"], "epochs": state["epoch"], "total_steps": run.total_steps,
            "processes": run.d.world,
            "seconds_per_step": state["step_seconds"][0] / max(1, state["step_seconds"][1]),
            "first_loss": log[0]["loss"] if log else None, "last_loss": log[-1]["loss"] if log else None,
            "skipped_batches": state["skipped"], "best": state["best"],
            "rank_parameter_checksums": run.ddp_checks})
    run.d.barrier()
    best = out / "best.safetensors"
    return best if best.is_file() else final


# ---------------------------------------------------------------------------------------------
# Resuming with a changed config.

#: Keys that may differ on ``--resume``: where the run lives and how it reports, none of which changes the weights.
RESUME_FREE_KEYS = ("out_dir", "progress", "log_every", "num_workers", "keep_checkpoints", "checkpoint_every")
#: The run's length: on ``--resume`` these may change when the run grows longer (never shorter).
RESUME_LENGTH_KEYS = ("steps", "epochs")
_PATH_LEAF = re.compile(r"^(path|root|dir|file|checkpoint|out_dir|raw_root|depth_root|split_file)$|_(path|root|dir|file)$")


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict) and value:
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: value}


def _same_leaf(key: str, old: Any, new: Any) -> bool:
    if old == new:
        return True
    # a path written relative in one config and absolute in the other (relative: to the working directory)
    return (isinstance(old, str) and isinstance(new, str) and bool(_PATH_LEAF.search(key.rsplit(".", 1)[-1]))
            and os.path.abspath(old) == os.path.abspath(new))


_ABSENT = "(not set)"


def config_changes(saved: dict[str, Any], cfg: TrainConfig) -> dict[str, tuple[Any, Any]]:
    """The dotted keys whose value differs between a saved config (``config.json``'s ``config``) and ``cfg``:
    ``{key: (old, new)}``; a key only one side has is ``(not set)`` on the other."""
    old = _flatten(saved)
    new = _flatten(json.loads(json.dumps(cfg.model_dump(mode="json", fallback=repr), default=repr)))
    return {k: (old.get(k, _ABSENT), new.get(k, _ABSENT)) for k in sorted(set(old) | set(new))
            if not _same_leaf(k, old.get(k, _ABSENT), new.get(k, _ABSENT))}


def _describe(changes: dict[str, tuple[Any, Any]]) -> str:
    return "; ".join(f"{k}: {json.dumps(a, default=repr)} -> {json.dumps(b, default=repr)}" for k, (a, b) in changes.items())


def _saved_run(cfg: TrainConfig, out: Path, world: int) -> Optional[dict[str, Any]]:
    """The ``config.json`` of the run in ``out`` after checking that ``cfg`` may resume it (see ``train``); None
    when there is none (a run from before config.json, or checkpoints copied without it)."""
    path = out / "config.json"
    if not path.is_file():
        return None
    saved = json.loads(path.read_text())
    changes = {k: v for k, v in config_changes(saved.get("config", {}), cfg).items()
               if k.split(".", 1)[0] not in RESUME_FREE_KEYS}
    refused = {k: v for k, v in changes.items() if k not in RESUME_LENGTH_KEYS}
    if saved.get("processes", world) != world:
        refused["processes"] = (saved["processes"], world)
    if refused:
        raise ConfigError(f"cannot resume {out}: the config differs from the run's ({path}) in {len(refused)} key(s): "
                          f"{_describe(refused)}. --resume goes on with the same config, or with a larger "
                          f"{' / '.join(RESUME_LENGTH_KEYS)}; choose another out_dir for a new run")
    saved["length_changes"] = {k: v for k, v in changes.items() if k in RESUME_LENGTH_KEYS}
    return saved


def _check_length(saved: Optional[dict[str, Any]], out: Path, total_steps: int, steps_per_epoch: int) -> Optional[int]:
    """The saved run's length when ``cfg`` makes it longer; None when it is unchanged. A shorter run is refused."""
    if saved is None or "total_steps" not in saved:
        return None
    old_total, old_per_epoch = int(saved["total_steps"]), int(saved.get("steps_per_epoch", steps_per_epoch))
    if old_per_epoch != steps_per_epoch:
        raise ConfigError(f"cannot resume {out}: an epoch now has {steps_per_epoch} optimiser steps, the run had "
                          f"{old_per_epoch}")
    if total_steps < old_total:
        raise ConfigError(f"cannot resume {out}: it would shrink from {old_total} to {total_steps} optimiser steps "
                          f"({_describe(saved['length_changes'])}); a resumed run can only be made longer")
    return old_total if total_steps > old_total else None


def _reschedule(scheduler: torch.optim.lr_scheduler.LambdaLR, optimizer: torch.optim.Optimizer) -> None:
    """Sets the learning rates of the next step from the (new) schedule at the resumed step."""
    t = scheduler.last_epoch
    lrs = [base * f(t) for base, f in zip(scheduler.base_lrs, scheduler.lr_lambdas)]
    for g, lr in zip(optimizer.param_groups, lrs):
        g["lr"] = lr
    scheduler._last_lr = lrs


def train(config: Union[str, Path, dict[str, Any], TrainConfig], *, resume: bool = False) -> Path:
    """Fine-tune as ``config`` says; returns the best weights (``best.safetensors``), or the final ones
    (``model.safetensors``) when there is no validation set.

    ``resume=True`` continues from the newest complete checkpoint in ``out_dir`` exactly where it
    stopped (same weights, optimiser, schedule, data position and RNG: on a CPU the result equals an
    uninterrupted run bit for bit); without a checkpoint it starts from the beginning. Without
    ``resume`` an ``out_dir`` that already holds checkpoints is refused.

    On resume the config is compared with the run's (``out_dir/config.json``), key by key:

    - ``steps`` and ``epochs`` may change when the run grows longer: it goes on to the new length, and
      ``config.json`` (``total_steps``, ``length_history``) and ``summary.json`` record it. A shorter run is refused.
    - The keys of ``RESUME_FREE_KEYS`` (``out_dir``, ``progress``, ``log_every``, ``num_workers``,
      ``keep_checkpoints``, ``checkpoint_every``) may change: they do not change the weights.
    - Any other change (learning rate, data, model, patches, ...), or another number of processes, is a
      ``ConfigError`` listing each changed key as ``key: old -> new``.

    The schedule of a grown run is the new length's, from the resumed step on: step t (t >= the resumed
    step) gets the factor a run started with the new length gets at step t, and the steps before keep the
    old length's. For ``step`` and ``constant`` (which do not depend on the length) the grown run thus
    equals a run started with the new length, when the old one ended at an epoch's end; for ``poly`` and
    ``cosine`` the rate jumps up at the resumed step (near 0 at the old end, the new schedule's value
    there). Keeping the old schedule instead would train the added steps at ``end_factor`` (0 by default),
    that is not at all. A run that ended inside an epoch (``steps`` not a multiple of an epoch) closed that
    epoch (its metrics row, validation and checkpoint): the grown run goes on with the next epoch.
    """
    cfg = load_config(config)
    d, device = _init_distributed(cfg.device)
    try:
        return _train(cfg, d, device, resume)
    finally:
        if d.world > 1 and dist.is_initialized():
            dist.destroy_process_group()


def _train(cfg: TrainConfig, d: _Dist, device: torch.device, resume: bool) -> Path:
    out = Path(cfg.out_dir)
    previous = latest_checkpoint(out)
    if previous is not None and not resume:
        raise ConfigError(f"{out} already holds checkpoints ({previous.name}): pass --resume to continue that run, "
                          "or choose another out_dir")
    saved = _saved_run(cfg, out, d.world) if resume and previous is not None else None
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    random.seed(cfg.seed)

    adapter = _trainable_adapter(cfg, device)
    train_set = build_dataset(cfg.data.train, "data.train")
    val_set = build_dataset(cfg.data.val, "data.val") if cfg.data.val is not None else None
    patches, size, focal = _training_patches(cfg, adapter, train_set)
    transform = plan_model_input(size, adapter.constraints)
    loss_fn = build_loss(cfg.loss, adapter)
    # the focal the patches are seen at (crop and full: the image's; warp without focal: each image's fy)
    _mark_training_focal(adapter.model, focal if focal is not None else _item_focal(train_set[0]))

    optimizer = _build_optimizer(adapter, cfg.optimizer)
    sampler = torch.utils.data.DistributedSampler(patches, num_replicas=d.world, rank=d.rank, shuffle=True,
                                                  seed=cfg.seed, drop_last=True)
    steps_per_epoch, total_steps = _count_steps(cfg, len(sampler), len(patches), len(train_set), d.world)
    grown_from = _check_length(saved, out, total_steps, steps_per_epoch)
    scheduler, scaler = _build_schedule(cfg, optimizer, total_steps, steps_per_epoch, device)
    module = TrainForward(adapter, transform).to(device)
    net: nn.Module = module
    if d.world > 1:
        net = nn.parallel.DistributedDataParallel(module, device_ids=[d.local_rank] if device.type == "cuda" else None)

    state = _new_progress()
    if resume and previous is not None:
        state = _load_checkpoint(previous, adapter, optimizer, scheduler, scaler, device)
        if grown_from is not None:
            _reschedule(scheduler, optimizer)
        if d.main:
            longer = "" if grown_from is None else (f"; {_describe(saved['length_changes'])}: the run grows from "
                                                    f"{grown_from} to {total_steps} steps")
            print(f"resuming from {previous} (step {state['step']} of {total_steps}{longer})", flush=True)
    elif resume and d.main:
        print(f"no checkpoint in {out}: starting from the beginning", flush=True)
    losses = _LossAccumulator(d, device, *state.pop("epoch_loss", (0.0, 0)))

    metadata = {"patchwrap.adapter": cfg.model.adapter, "patchwrap.factory": cfg.model.factory,
                "patchwrap.kwargs": json.dumps(cfg.model.kwargs, default=repr), "patchwrap.method": cfg.patches.method,
                "patchwrap.patch_size": json.dumps(list(size)), "patchwrap.focal": json.dumps(focal)}
    history = [] if saved is None else list(saved.get("length_history", []))
    if grown_from is not None:
        history.append({"at_step": state["step"], "from_total_steps": grown_from, "to_total_steps": total_steps,
                        **{k: {"old": a, "new": b} for k, (a, b) in saved["length_changes"].items()}})
    d.barrier()  # every process has read the old config.json
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "config.json", {"config": cfg.model_dump(mode="json", fallback=repr), "patch_size": list(size),
                                         "focal": focal, "loss": repr(loss_fn), "total_steps": total_steps,
                                         "steps_per_epoch": steps_per_epoch, "processes": d.world,
                                         "global_batch": cfg.batch_size * d.world * cfg.accumulate,
                                         "length_history": history})
    from tqdm import tqdm

    bar = tqdm(total=total_steps, initial=state["step"], desc="finetune", unit="step", dynamic_ncols=True,
               disable=not (cfg.progress and d.main))
    run = _Run(cfg=cfg, d=d, device=device, out=out, adapter=adapter, module=module, net=net, loss_fn=loss_fn,
               optimizer=optimizer, scheduler=scheduler, scaler=scaler, losses=losses, state=state, metadata=metadata,
               size=size, focal=focal, total_steps=total_steps, steps_per_epoch=steps_per_epoch,
               writer=_tensorboard(out) if d.main else None, bar=bar)
    n_epochs = math.ceil(total_steps / steps_per_epoch)
    while state["step"] < total_steps and state["epoch"] < n_epochs:
        _train_epoch(run, patches, sampler)
        _end_epoch(run, val_set)
    bar.close()
    if run.writer is not None:
        run.writer.close()
    return _finish(run)


def _parameter_checksums(module: nn.Module, d: _Dist, device: torch.device) -> list[float]:
    """Each rank's sum of its parameters (float64): DDP keeps them identical; gathered to check it."""
    with torch.no_grad():
        mine = torch.stack([q.detach().double().sum() for q in module.parameters()]).sum().reshape(1).to(device)
    gathered = [torch.zeros_like(mine) for _ in range(d.world)]
    dist.all_gather(gathered, mine)
    values = [float(g) for g in gathered]
    if len(set(values)) != 1:
        warnings.warn(f"parameters differ across ranks (checksums {values}): DDP did not keep them in step",
                      RuntimeWarning, stacklevel=2)
    return values


def _tensorboard(out: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard is optional
        return None
    return SummaryWriter(str(out / "tensorboard"))
