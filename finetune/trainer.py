"""``patchwrap.finetune.train(config)``: fine-tune a depth model on warped patches through its adapter.

One loop for one process and for ``torchrun --nproc_per_node N`` (DDP: NCCL on GPUs, gloo on CPU; a
``DistributedSampler`` splits each epoch; rank 0 alone validates and writes). The adapter's
``forward_train`` is wrapped in ``TrainForward``, a module whose ``forward`` runs it, so DDP reduces
its gradients. The network sees exactly what it sees at inference: the patch of ``patchwrap.finetune.PatchDataset``
through ``patchwrap.model_input`` (padding to the stride; never a resize that would change the focal a
camera-less model must see).

Written under ``out_dir``: ``checkpoints/step_XXXXXXXX/`` (``model.safetensors`` + ``training_state.pt``:
optimiser, schedule, loss scaler, step, data position, RNG states; a folder appears only when complete,
so a kill at any moment leaves the last good checkpoint), ``best.safetensors`` and ``best.json`` (the
best validation epoch), ``model.safetensors`` (final weights), ``metrics.csv`` (one row per epoch),
``train_log.csv`` (every ``log_every`` steps), ``config.json`` (the config and the resolved patch
size and focal), ``summary.json``; TensorBoard events when ``tensorboard`` is installed. Weights files
hold the family model's own state dict: ``adapter.load_checkpoint(path)`` reads them.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import random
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

from patchwrap.adapter import DepthAdapter
from patchwrap.camera import Intrinsics
from patchwrap.io import atomic_write, write_json
from patchwrap.layout import plan_layout
from patchwrap.model_input import plan_model_input
from patchwrap.registry import get_adapter, import_object

from .config import ConfigError, DatasetConfig, TrainConfig, load_config
from .data import PatchDataset
from .forward import TrainForward, TrainingLoss, build_loss
from .losses import NoValidPixelsError
from .schedules import lr_factor

__all__ = ["train", "TrainForward", "build_adapter", "build_dataset", "build_loss", "latest_checkpoint", "TrainingLoss"]

_LOWER_IS_BETTER = {"abs_rel", "sq_rel", "rmse", "rmse_log", "silog", "log10"}
_AMP = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


# ---------------------------------------------------------------------------------------------
# Building the pieces from the config.


def build_dataset(cfg: DatasetConfig) -> Sequence[dict[str, Any]]:
    """The data set a config section names (an ``patchwrap.evals.datasets`` reader or a factory's), subset by ``indices``."""
    from patchwrap.evals import datasets as d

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
            raise ConfigError(f"data indices {bad} out of range for a data set of {len(ds)} items")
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

    def all_sum(self, values: Sequence[float], device: torch.device) -> list[float]:
        t = torch.tensor(list(values), dtype=torch.float64, device=device)
        if self.world > 1:
            dist.all_reduce(t)
        return t.tolist()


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
        layout = plan_layout(image.shape[:2], item["K"], constraints=c, method=p.method, focal=focal, padding=p.padding,
                             rotation=p.rotation)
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
    from patchwrap.evals.metrics import aggregate, depth_metrics
    from patchwrap.wrapper import PatchWrapper

    v = cfg.validation
    method = v.method or cfg.patches.method
    opts: dict[str, Any] = dict(method=method, batch_size=v.batch_size, device=device,
                                padding=cfg.patches.padding, rotation=cfg.patches.rotation)
    if method != "full" and size is not None:
        opts["patch_size"] = size
    if method == "warp" and focal is not None and adapter.constraints.render_focal is None:
        opts["focal"] = focal
    dtype = {"bf16": "bfloat16", "fp16": "float16"}.get(cfg.precision)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a crop wrapper's focal warning, once per image
        wrapper = PatchWrapper(adapter, dtype=dtype, invalid_depth="mask", **opts)
        rows = []
        n = len(dataset) if v.max_images is None else min(v.max_images, len(dataset))
        for i in range(n):
            item = dataset[i]
            pred = wrapper.predict(item["image"], item["K"])
            rows.append(depth_metrics(pred.depth, item["depth"], pred.valid, min_depth=v.min_depth,
                                      max_depth=v.max_depth, crop=v.crop))
    return aggregate(rows)


def _mark_training_focal(model: Any, focal: Optional[float]) -> None:
    """A camera-less net that keeps its training focal as a ``focal`` buffer (``patchwrap.adapters.baseline``) gets it."""
    buf = getattr(model, "focal", None)
    if focal is not None and isinstance(buf, torch.Tensor) and buf.numel() == 1 and buf.dtype.is_floating_point:
        with torch.no_grad():
            buf.fill_(float(focal))


def train(config: Union[str, Path, dict[str, Any], TrainConfig], *, resume: bool = False) -> Path:
    """Fine-tune as ``config`` says; returns the best weights (``best.safetensors``), or the final ones
    (``model.safetensors``) when there is no validation set.

    ``resume=True`` continues from the newest complete checkpoint in ``out_dir`` exactly where it
    stopped (same weights, optimiser, schedule, data position and RNG: on a CPU the result equals an
    uninterrupted run bit for bit); without a checkpoint it starts from the beginning. Without
    ``resume`` an ``out_dir`` that already holds checkpoints is refused.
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
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    random.seed(cfg.seed)

    adapter = build_adapter(cfg)
    if not isinstance(adapter.model, nn.Module):
        raise ConfigError(f"model.factory {cfg.model.factory!r} built a {type(adapter.model).__name__}, not a "
                          "torch.nn.Module: there are no parameters to train")
    adapter.model.to(device)
    train_set = build_dataset(cfg.data.train)
    val_set = build_dataset(cfg.data.val) if cfg.data.val is not None else None
    size, focal = _resolve_patches(cfg, adapter, train_set)
    p = cfg.patches
    patches = PatchDataset(train_set, method=p.method, patch_size=size, focal=focal, patches_per_image=p.patches_per_image,
                           padding=p.padding, rotation=p.rotation, augment=p.augment, flip_probability=p.flip_probability,
                           max_roll_deg=p.max_roll_deg, jitter=p.jitter, fill=adapter.constraints.pad_value, seed=cfg.seed)
    if size is None:
        size = tuple(np.asarray(train_set[0]["image"]).shape[:2])
    transform = plan_model_input(tuple(size), adapter.constraints)
    loss_fn = build_loss(cfg.loss, adapter)
    # the focal the patches are seen at (crop and full: the image's; warp without focal: each image's fy)
    _mark_training_focal(adapter.model, focal if focal is not None else Intrinsics.from_matrix(train_set[0]["K"]).fy)

    o = cfg.optimizer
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
        optimizer: torch.optim.Optimizer = torch.optim.SGD(groups, momentum=o.momentum, weight_decay=o.weight_decay)
    else:
        opt_cls = torch.optim.AdamW if o.name == "adamw" else torch.optim.Adam
        optimizer = opt_cls(groups, betas=o.betas, eps=o.eps, weight_decay=o.weight_decay)

    sampler = torch.utils.data.DistributedSampler(patches, num_replicas=d.world, rank=d.rank, shuffle=True,
                                                  seed=cfg.seed, drop_last=True)
    micro_per_epoch = len(sampler) // cfg.batch_size
    steps_per_epoch = micro_per_epoch // cfg.accumulate
    if steps_per_epoch < 1:
        raise ConfigError(f"an epoch has {len(patches)} patches ({len(train_set)} images x {p.patches_per_image}) for "
                          f"{d.world} process(es): fewer than batch_size x accumulate = "
                          f"{cfg.batch_size * cfg.accumulate}; raise patches.patches_per_image or lower batch_size")
    total_steps = min(v for v in (cfg.steps, None if cfg.epochs is None else cfg.epochs * steps_per_epoch) if v is not None)
    n_epochs = math.ceil(total_steps / steps_per_epoch)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_factor(cfg.schedule, total_steps, steps_per_epoch))
    amp_dtype = _AMP[cfg.precision]
    if cfg.precision == "fp16" and device.type != "cuda":
        raise ConfigError("precision 'fp16' needs a CUDA device; use 'bf16' on CPU")
    scaler = torch.amp.GradScaler(device.type, enabled=cfg.precision == "fp16")

    module = TrainForward(adapter, transform).to(device)
    net: nn.Module = module
    if d.world > 1:
        net = nn.parallel.DistributedDataParallel(module, device_ids=[d.local_rank] if device.type == "cuda" else None)

    state: dict[str, Any] = {"step": 0, "epoch": 0, "micro_in_epoch": 0, "epoch_loss": [0.0, 0], "skipped": 0,
                             "log": [], "metrics": [], "best": None, "step_seconds": [0.0, 0]}
    if resume and previous is not None:
        from safetensors.torch import load_model

        load_model(adapter.model, str(previous / "model.safetensors"), device=str(device))
        saved = torch.load(previous / "training_state.pt", map_location="cpu", weights_only=True)
        optimizer.load_state_dict(saved["optimizer"])
        scheduler.load_state_dict(saved["scheduler"])
        scaler.load_state_dict(saved["scaler"])
        _set_rng_state(saved["rng"])
        state = saved["progress"]
        if d.main:
            print(f"resuming from {previous} (step {state['step']} of {total_steps})", flush=True)
    elif resume and d.main:
        print(f"no checkpoint in {out}: starting from the beginning", flush=True)

    metadata = {"patchwrap.adapter": cfg.model.adapter, "patchwrap.factory": cfg.model.factory,
                "patchwrap.kwargs": json.dumps(cfg.model.kwargs, default=repr), "patchwrap.method": p.method,
                "patchwrap.patch_size": json.dumps(list(size)), "patchwrap.focal": json.dumps(focal)}
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "config.json", {"config": cfg.model_dump(mode="json", fallback=repr), "patch_size": list(size),
                                         "focal": focal,
                                         "loss": repr(loss_fn), "total_steps": total_steps,
                                         "steps_per_epoch": steps_per_epoch, "processes": d.world,
                                         "global_batch": cfg.batch_size * d.world * cfg.accumulate})
    writer = _tensorboard(out) if d.main else None

    def checkpoint() -> None:
        if d.main:
            full = {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "scaler": scaler.state_dict(),
                    "rng": _rng_state(), "progress": state}
            _save_checkpoint(out, state["step"], adapter.model, full, metadata, cfg.keep_checkpoints)
            _write_csv(out / "train_log.csv", state["log"])
        d.barrier()

    from tqdm import tqdm

    bar = tqdm(total=total_steps, initial=state["step"], desc="finetune", unit="step", dynamic_ncols=True,
               disable=not (cfg.progress and d.main))
    ddp_checks: list[list[float]] = []
    while state["step"] < total_steps and state["epoch"] < n_epochs:
        epoch = state["epoch"]
        sampler.set_epoch(epoch)
        patches.set_epoch(epoch)
        loader = torch.utils.data.DataLoader(
            patches, batch_size=cfg.batch_size, sampler=_SkipSampler(sampler, state["micro_in_epoch"] * cfg.batch_size),
            num_workers=cfg.num_workers, drop_last=True, generator=torch.Generator().manual_seed(cfg.seed + epoch),
            pin_memory=device.type == "cuda")
        _set_train_mode(module, o.freeze_norm, o.freeze_encoder)
        optimizer.zero_grad(set_to_none=True)
        pending: list[float] = []  # losses of this step's micro-batches (nan = skipped)
        t_step = time.perf_counter()
        for batch in loader:
            if state["micro_in_epoch"] >= steps_per_epoch * cfg.accumulate:
                break
            state["micro_in_epoch"] += 1
            last_micro = len(pending) + 1 == cfg.accumulate
            sync = net.no_sync() if d.world > 1 and not last_micro else nullcontext()
            images, K = batch["image"].to(device, non_blocking=True), batch["K"].to(device, non_blocking=True)
            target = batch["depth"].to(device, non_blocking=True)
            mask = batch["valid"].to(device, non_blocking=True)
            with sync:
                with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
                    outputs = net(images, K)
                outputs = {k: (v.float() if isinstance(v, torch.Tensor) and v.is_floating_point() else v)
                           for k, v in outputs.items()}
                try:
                    loss = loss_fn(outputs, target, mask)
                    pending.append(float(loss.detach()))
                except NoValidPixelsError:
                    loss = outputs["depth"].sum() * 0.0  # keeps every rank's backward (and DDP) in step
                    pending.append(float("nan"))
                    state["skipped"] += 1
                scaler.scale(loss / cfg.accumulate).backward()
            if not last_micro:
                continue
            good = [v for v in pending if not math.isnan(v)]
            n_good, loss_sum = d.all_sum([len(good), sum(good)], device)
            pending = []
            if n_good == 0:
                optimizer.zero_grad(set_to_none=True)
                continue
            grad_norm = float("nan")
            if cfg.clip_grad_norm is not None:
                scaler.unscale_(optimizer)
                grad_norm = float(torch.nn.utils.clip_grad_norm_(module.parameters(), cfg.clip_grad_norm))
            scaler.step(optimizer)
            scaler.update()
            scheduler.step()
            optimizer.zero_grad(set_to_none=True)
            state["step"] += 1
            step_loss = loss_sum / n_good
            state["epoch_loss"][0] += step_loss
            state["epoch_loss"][1] += 1
            seconds = time.perf_counter() - t_step
            state["step_seconds"][0] += seconds
            state["step_seconds"][1] += 1
            t_step = time.perf_counter()
            lrs = {f"lr_{g.get('name', i)}": g["lr"] for i, g in enumerate(optimizer.param_groups)}
            if state["step"] % cfg.log_every == 0 or state["step"] == 1 or state["step"] == total_steps:
                row = {"step": state["step"], "epoch": epoch, "loss": step_loss, **lrs, "grad_norm": grad_norm,
                       "seconds": seconds}
                state["log"].append(row)
                if writer is not None:
                    writer.add_scalar("train/loss", step_loss, state["step"])
            bar.set_postfix(loss=f"{step_loss:.4f}", lr=f"{optimizer.param_groups[-1]['lr']:.2e}")
            bar.update(1)
            end_of_epoch = state["micro_in_epoch"] >= steps_per_epoch * cfg.accumulate
            if state["step"] >= total_steps or end_of_epoch:
                break
            if cfg.checkpoint_every and state["step"] % cfg.checkpoint_every == 0:
                if d.world > 1:
                    ddp_checks.append(_parameter_checksums(module, d, device))
                checkpoint()
        # end of an epoch (or of the run)
        row: dict[str, Any] = {"epoch": epoch, "step": state["step"],
                               "train_loss": state["epoch_loss"][0] / max(1, state["epoch_loss"][1]),
                               "skipped_batches": state["skipped"],
                               **{f"lr_{g.get('name', i)}": g["lr"] for i, g in enumerate(optimizer.param_groups)}}
        last = state["step"] >= total_steps
        if val_set is not None and (last or (epoch + 1) % cfg.validation.every_epochs == 0):
            if d.main:
                metrics = _validate(adapter, val_set, cfg, size, focal, device)
                row.update({f"val_{k}": v for k, v in metrics.items()})
                value = metrics[cfg.validation.metric]
                best = state["best"]
                better = best is None or (not math.isnan(value) and (
                    value < best["value"] if cfg.validation.metric in _LOWER_IS_BETTER else value > best["value"]))
                if better:
                    state["best"] = {"epoch": epoch, "step": state["step"], "metric": cfg.validation.metric,
                                     "value": value, "metrics": metrics}
                    _save_weights(out / "best.safetensors", adapter.model, metadata)
                    write_json(out / "best.json", state["best"])
                if writer is not None:
                    for k, v in metrics.items():
                        writer.add_scalar(f"val/{k}", v, state["step"])
                bar.write(f"epoch {epoch}: train loss {row['train_loss']:.4f}, val {cfg.validation.metric} {value:.4f}")
            _set_train_mode(module, o.freeze_norm, o.freeze_encoder)
            d.barrier()
        state["metrics"].append(row)
        if d.main:
            _write_csv(out / "metrics.csv", state["metrics"])
        state["epoch"] += 1
        state["micro_in_epoch"] = 0
        state["epoch_loss"] = [0.0, 0]
        if d.world > 1:
            ddp_checks.append(_parameter_checksums(module, d, device))
        checkpoint()
    bar.close()
    if writer is not None:
        writer.close()
    final = out / "model.safetensors"
    if d.main:
        _save_weights(final, adapter.model, metadata)
        _write_csv(out / "train_log.csv", state["log"])
        log = state["log"]
        write_json(out / "summary.json", {
            "steps": state["step"], "epochs": state["epoch"], "processes": d.world,
            "seconds_per_step": state["step_seconds"][0] / max(1, state["step_seconds"][1]),
            "first_loss": log[0]["loss"] if log else None, "last_loss": log[-1]["loss"] if log else None,
            "skipped_batches": state["skipped"], "best": state["best"],
            "rank_parameter_checksums": ddp_checks})
    d.barrier()
    best = out / "best.safetensors"
    return best if best.is_file() else final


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
