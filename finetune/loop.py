"""The training loop of a ``Run``: epochs of optimiser steps, each over ``accumulate`` micro-batches.

``train_epoch`` takes the steps left in the current epoch (with a checkpoint every ``checkpoint_every``
steps), ``end_epoch`` writes its metrics.csv row, validates when due and checkpoints, ``finish`` writes
the final weights and summary.json. The loss stays on the device: it is read (one host sync) only at the
steps train_log.csv logs (the first, every ``log_every``-th, the last) and at the end of an epoch or a
checkpoint. Rank 0 alone validates and writes; every process waits for it.
"""

from __future__ import annotations

import csv
import io
import math
import time
from collections.abc import Iterator, Sequence
from contextlib import nullcontext
from itertools import islice
from pathlib import Path
from typing import Any, Optional

import torch
from torch import nn

from patchwrap.data.io import atomic_write, write_json

from .checkpoints import rng_state, save_checkpoint, save_weights
from .data import PatchDataset
from .distributed import SkipSampler, parameter_checksums
from .forward import TrainForward
from .losses import NoValidPixelsError
from .run import Run
from .validation import validate

__all__ = ["train_epoch", "end_epoch", "finish"]

_LOWER_IS_BETTER = {"abs_rel", "sq_rel", "rmse", "rmse_log", "silog", "log10"}
_AMP = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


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


def _set_train_mode(module: TrainForward, freeze_norm: bool, freeze_encoder: bool) -> None:
    """Train mode, except batch norms under ``freeze_norm`` and the whole encoder under ``freeze_encoder``
    (a frozen encoder keeps its running statistics too)."""
    module.train()
    adapter = module.adapter
    for name, m in adapter.model.named_modules():
        in_encoder = bool(name) and (name + ".").startswith(tuple(adapter.encoder_prefixes))
        if (freeze_encoder and in_encoder) or (freeze_norm and isinstance(m, nn.modules.batchnorm._BatchNorm)):
            m.eval()


def _micro_batch_loss(run: Run, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """One micro-batch's loss (forward under autocast, loss in float32), added to the step's sum; a batch
    without a valid pixel is counted as skipped and gives a zero loss that keeps every process's backward
    (and DDP) in step."""
    device = run.plan.device
    images, K = batch["image"].to(device, non_blocking=True), batch["K"].to(device, non_blocking=True)
    target = batch["depth"].to(device, non_blocking=True)
    mask = batch["valid"].to(device, non_blocking=True)
    amp_dtype = _AMP[run.plan.cfg.precision]
    with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
        outputs = run.trainee.net(images, K)
    outputs = {k: (v.float() if isinstance(v, torch.Tensor) and v.is_floating_point() else v) for k, v in outputs.items()}
    try:
        loss = run.trainee.loss_fn(outputs, target, mask)
    except NoValidPixelsError:
        run.progress.skipped += 1
        return outputs["depth"].sum() * 0.0
    run.losses.add(loss)
    return loss


def _train_step(run: Run, micro_batches: Iterator[dict[str, torch.Tensor]]
                ) -> Optional[tuple[torch.Tensor, Optional[torch.Tensor]]]:
    """One optimiser step over ``accumulate`` micro-batches: forward, loss and scaled backward of each (DDP
    reduces the gradients at the last), then clipping, the optimiser and the schedule. Returns the step's
    loss and gradient norm (None without clipping) on the device, or None, with no step taken, when no
    micro-batch of any process had a valid pixel."""
    cfg, d, opt = run.plan.cfg, run.plan.dist, run.optimisation
    for i, batch in enumerate(micro_batches):
        run.progress.micro_in_epoch += 1
        last_micro = i + 1 == cfg.accumulate
        with run.trainee.net.no_sync() if d.world > 1 and not last_micro else nullcontext():
            loss = _micro_batch_loss(run, batch)
            opt.scaler.scale(loss / cfg.accumulate).backward()
    step_loss = run.losses.close_step()
    if step_loss is None:
        opt.optimizer.zero_grad(set_to_none=True)
        return None
    grad_norm = None
    if cfg.clip_grad_norm is not None:
        opt.scaler.unscale_(opt.optimizer)
        grad_norm = torch.nn.utils.clip_grad_norm_(run.trainee.module.parameters(), cfg.clip_grad_norm)
    opt.step()
    run.progress.step += 1
    return step_loss, grad_norm


def _read_step(step_loss: torch.Tensor, grad_norm: Optional[torch.Tensor]) -> tuple[float, Optional[float]]:
    """The step's loss and gradient norm on the host: one sync with the device."""
    if grad_norm is None:
        return step_loss.item(), None
    loss, norm = torch.stack([step_loss, grad_norm.to(step_loss.dtype)]).tolist()
    return loss, norm


def _record_step(run: Run, epoch: int, step_loss: torch.Tensor, grad_norm: Optional[torch.Tensor],
                 started: float) -> None:
    """Times the step just taken; the first, every ``log_every``-th and the last step also read its loss (and
    gradient norm) from the device for a train_log.csv row, TensorBoard and the progress bar.

    A row's ``loss`` is that step's loss (see ``LossAccumulator``), ``grad_norm`` (with clipping only) its
    gradient norm before clipping, ``seconds`` the mean time of the steps since the previous row.
    """
    progress, report = run.progress, run.report
    step = progress.step
    logged = step % run.plan.cfg.log_every == 0 or step == 1 or step == run.plan.total_steps
    values = _read_step(step_loss, grad_norm) if logged else None
    seconds = time.perf_counter() - started
    progress.step_seconds[0] += seconds
    progress.step_seconds[1] += 1
    report.timed(seconds)
    if values is not None:
        loss, norm = values
        row = {"step": step, "epoch": epoch, "loss": loss, **run.optimisation.learning_rates(),
               **({} if norm is None else {"grad_norm": norm}), "seconds": report.row_seconds()}
        progress.log.append(row)
        report.logged(step, loss, run.optimisation.optimizer.param_groups[-1]["lr"])
    report.bar.update(1)


def _write_checkpoint(run: Run) -> None:
    """Rank 0 writes ``checkpoints/step_XXXXXXXX`` (weights; optimiser, schedule, loss scaler, RNG states and
    progress) and train_log.csv; every process waits for it. Under DDP the ranks' checksums are taken first."""
    plan = run.plan
    if plan.dist.world > 1:
        run.report.rank_checksums.append(parameter_checksums(run.trainee.module, plan.dist, plan.device))
    if plan.dist.main:
        progress = {**run.progress.as_dict(), "epoch_loss": run.losses.epoch_totals()}
        full = {**run.optimisation.state_dict(), "rng": rng_state(), "progress": progress}
        save_checkpoint(plan.out, run.progress.step, run.trainee.adapter.model, full, plan.metadata,
                        plan.cfg.keep_checkpoints)
        _write_csv(plan.out / "train_log.csv", run.progress.log)
    plan.dist.barrier()


def train_epoch(run: Run, patches: PatchDataset, sampler: torch.utils.data.DistributedSampler) -> None:
    """The optimiser steps left in the current epoch (after a resumed checkpoint, those after it), up to the
    run's last step, with a checkpoint every ``checkpoint_every`` steps within the epoch."""
    cfg, progress = run.plan.cfg, run.progress
    epoch = progress.epoch
    sampler.set_epoch(epoch)
    patches.set_epoch(epoch)
    loader = torch.utils.data.DataLoader(
        patches, batch_size=cfg.batch_size, sampler=SkipSampler(sampler, progress.micro_in_epoch * cfg.batch_size),
        num_workers=cfg.num_workers, drop_last=True, generator=torch.Generator().manual_seed(cfg.seed + epoch),
        pin_memory=run.plan.device.type == "cuda")
    _set_train_mode(run.trainee.module, cfg.optimizer.freeze_norm, cfg.optimizer.freeze_encoder)
    run.optimisation.optimizer.zero_grad(set_to_none=True)
    micro_per_epoch = run.plan.steps_per_epoch * cfg.accumulate
    batches = iter(loader)
    started = time.perf_counter()
    for _ in range((micro_per_epoch - progress.micro_in_epoch) // cfg.accumulate):
        taken = _train_step(run, islice(batches, cfg.accumulate))
        if taken is None:
            continue
        _record_step(run, epoch, *taken, started)
        started = time.perf_counter()
        if progress.step >= run.plan.total_steps or progress.micro_in_epoch >= micro_per_epoch:
            break
        if cfg.checkpoint_every and progress.step % cfg.checkpoint_every == 0:
            _write_checkpoint(run)


def _keep_best(run: Run, epoch: int, metrics: dict[str, float]) -> None:
    """Records the validation as the best so far, with ``best.safetensors`` and ``best.json``, when its metric is."""
    name = run.plan.cfg.validation.metric
    value, best = metrics[name], run.progress.best
    better = best is None or (not math.isnan(value) and (
        value < best["value"] if name in _LOWER_IS_BETTER else value > best["value"]))
    if better:
        run.progress.best = {"epoch": epoch, "step": run.progress.step, "metric": name, "value": value,
                             "metrics": metrics}
        save_weights(run.plan.out / "best.safetensors", run.trainee.adapter.model, run.plan.metadata)
        write_json(run.plan.out / "best.json", run.progress.best)


def end_epoch(run: Run, val_set: Optional[Sequence[dict[str, Any]]]) -> None:
    """The epoch's metrics.csv row (mean step loss; validation when due, rank 0), then the epoch's checkpoint."""
    plan, progress = run.plan, run.progress
    cfg, d = plan.cfg, plan.dist
    epoch = progress.epoch
    row: dict[str, Any] = {"epoch": epoch, "step": progress.step, "train_loss": run.losses.epoch_mean(),
                           "skipped_batches": progress.skipped, **run.optimisation.learning_rates()}
    last = progress.step >= plan.total_steps
    if val_set is not None and (last or (epoch + 1) % cfg.validation.every_epochs == 0):
        if d.main:
            metrics = validate(run.trainee.adapter, val_set, cfg, plan.size, plan.focal, plan.device)
            row.update({f"val_{k}": v for k, v in metrics.items()})
            _keep_best(run, epoch, metrics)
            run.report.validated(progress.step, epoch, row["train_loss"], cfg.validation.metric, metrics)
        _set_train_mode(run.trainee.module, cfg.optimizer.freeze_norm, cfg.optimizer.freeze_encoder)
        d.barrier()
    progress.metrics.append(row)
    if d.main:
        _write_csv(plan.out / "metrics.csv", progress.metrics)
    progress.epoch += 1
    progress.micro_in_epoch = 0
    run.losses.start_epoch()
    _write_checkpoint(run)


def finish(run: Run) -> Path:
    """Writes the final weights, train_log.csv and summary.json (rank 0); returns the best weights, else the final."""
    plan, progress = run.plan, run.progress
    final = plan.out / "model.safetensors"
    if plan.dist.main:
        save_weights(final, run.trainee.adapter.model, plan.metadata)
        _write_csv(plan.out / "train_log.csv", progress.log)
        log = progress.log
        write_json(plan.out / "summary.json", {
            "steps": progress.step, "epochs": progress.epoch, "total_steps": plan.total_steps,
            "processes": plan.dist.world,
            "seconds_per_step": progress.step_seconds[0] / max(1, progress.step_seconds[1]),
            "first_loss": log[0]["loss"] if log else None, "last_loss": log[-1]["loss"] if log else None,
            "skipped_batches": progress.skipped, "best": progress.best,
            "rank_parameter_checksums": run.report.rank_checksums})
    plan.dist.barrier()
    best = plan.out / "best.safetensors"
    return best if best.is_file() else final
