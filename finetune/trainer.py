"""``patchwrap.finetune.train(config)``: fine-tune a depth model on warped patches through its adapter.

One loop for one process and for ``torchrun --nproc_per_node N`` (DDP: NCCL on GPUs, gloo on CPU; a
``DistributedSampler`` splits each epoch; rank 0 alone validates and writes). The adapter's
``forward_train`` is wrapped in ``TrainForward``, a module whose ``forward`` runs it, so DDP reduces
its gradients. The network sees exactly what it sees at inference: the patch of ``patchwrap.finetune.PatchDataset``
through ``patchwrap.model.model_input`` (padding to the stride; never a resize that would change the focal a
camera-less model must see).

This module builds a run's parts (``patchwrap.finetune.run``) from the config, or from the checkpoint it
resumes, and runs the loop (``patchwrap.finetune.loop``) over them.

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

import json
import math
import random
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from patchwrap.data.io import write_json
from patchwrap.model.model_input import plan_model_input

from .build import (
    build_dataset,
    build_optimizer,
    build_schedule,
    count_steps,
    item_focal,
    mark_training_focal,
    trainable_adapter,
    training_patches,
)
from .checkpoints import latest_checkpoint, load_checkpoint
from .config import ConfigError, TrainConfig, load_config
from .distributed import Dist, init_distributed
from .forward import TrainForward, TrainingLoss, build_loss
from .loop import end_epoch, finish, train_epoch
from .resume import check_length, describe, reschedule, saved_run
from .run import LossAccumulator, Optimisation, Progress, Reporter, Run, RunPlan, Trainee

__all__ = ["train"]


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
    d, device = init_distributed(cfg.device)
    try:
        return _train(cfg, d, device, resume)
    finally:
        if d.world > 1 and dist.is_initialized():
            dist.destroy_process_group()


def _train(cfg: TrainConfig, d: Dist, device: torch.device, resume: bool) -> Path:
    """Builds the run's parts (seeded, in a fixed order: the weights and the draws depend on it) and runs it."""
    out = Path(cfg.out_dir)
    previous = latest_checkpoint(out)
    if previous is not None and not resume:
        raise ConfigError(f"{out} already holds checkpoints ({previous.name}): pass --resume to continue that run, "
                          "or choose another out_dir")
    saved = saved_run(cfg, out, d.world) if resume and previous is not None else None
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    random.seed(cfg.seed)

    adapter = trainable_adapter(cfg, device)
    train_set = build_dataset(cfg.data.train, "data.train")
    val_set = build_dataset(cfg.data.val, "data.val") if cfg.data.val is not None else None
    patches, size, focal = training_patches(cfg, adapter, train_set)
    transform = plan_model_input(size, adapter.constraints)
    loss_fn = build_loss(cfg.loss, adapter)
    # the focal the patches are seen at (crop and full: the image's; warp without focal: each image's fy)
    mark_training_focal(adapter.model, focal if focal is not None else item_focal(train_set[0]))

    optimizer = build_optimizer(adapter, cfg.optimizer)
    sampler = torch.utils.data.DistributedSampler(patches, num_replicas=d.world, rank=d.rank, shuffle=True,
                                                  seed=cfg.seed, drop_last=True)
    steps_per_epoch, total_steps = count_steps(cfg, len(sampler), len(patches), len(train_set), d.world)
    grown_from = check_length(saved, out, total_steps, steps_per_epoch)
    optimisation = Optimisation(optimizer, *build_schedule(cfg, optimizer, total_steps, steps_per_epoch, device))
    module = TrainForward(adapter, transform).to(device)
    net: nn.Module = module
    if d.world > 1:
        net = nn.parallel.DistributedDataParallel(module, device_ids=[d.local_rank] if device.type == "cuda" else None)
    trainee = Trainee(adapter, module, net, loss_fn)
    plan = RunPlan(cfg, d, device, out, size, focal, total_steps, steps_per_epoch, _metadata(cfg, size, focal))

    progress, epoch_loss = Progress(), (0.0, 0)
    if resume and previous is not None:
        progress, epoch_loss = _resumed(plan, previous, trainee, optimisation, saved, grown_from)
    elif resume and d.main:
        print(f"no checkpoint in {out}: starting from the beginning", flush=True)
    losses = LossAccumulator(d, device, *epoch_loss)
    d.barrier()  # every process has read the old config.json
    if d.main:
        _write_config(plan, loss_fn, _length_history(saved, grown_from, progress.step, total_steps))
    run = Run(plan, trainee, optimisation, progress, losses, Reporter(plan, progress.step))
    n_epochs = math.ceil(total_steps / steps_per_epoch)
    while progress.step < total_steps and progress.epoch < n_epochs:
        train_epoch(run, patches, sampler)
        end_epoch(run, val_set)
    run.report.close()
    return finish(run)


def _resumed(plan: RunPlan, folder: Path, trainee: Trainee, optimisation: Optimisation, saved: Optional[dict[str, Any]],
             grown_from: Optional[int]) -> tuple[Progress, Sequence[float]]:
    """The progress and the epoch's loss sums of the checkpoint in ``folder``, loaded with its weights,
    optimisation and RNG states; a grown run takes its new schedule from here."""
    state = load_checkpoint(folder, trainee.adapter.model, optimisation, plan.device)
    if grown_from is not None:
        reschedule(optimisation.scheduler, optimisation.optimizer)
    if plan.dist.main:
        longer = "" if grown_from is None else (f"; {describe(saved['length_changes'])}: the run grows from "
                                                f"{grown_from} to {plan.total_steps} steps")
        print(f"resuming from {folder} (step {state['step']} of {plan.total_steps}{longer})", flush=True)
    epoch_loss = state.pop("epoch_loss", (0.0, 0))
    return Progress.from_dict(state), epoch_loss


def _metadata(cfg: TrainConfig, size: tuple[int, int], focal: Optional[float]) -> dict[str, str]:
    """What every weights file of the run records: the adapter, the model's factory and options, the patches."""
    return {"patchwrap.adapter": cfg.model.adapter, "patchwrap.factory": cfg.model.factory,
            "patchwrap.kwargs": json.dumps(cfg.model.kwargs, default=repr), "patchwrap.method": cfg.patches.method,
            "patchwrap.patch_size": json.dumps(list(size)), "patchwrap.focal": json.dumps(focal)}


def _length_history(saved: Optional[dict[str, Any]], grown_from: Optional[int], step: int,
                    total_steps: int) -> list[dict[str, Any]]:
    """config.json's ``length_history``: the saved run's, plus this resume's growth when it grows."""
    history = [] if saved is None else list(saved.get("length_history", []))
    if grown_from is not None:
        history.append({"at_step": step, "from_total_steps": grown_from, "to_total_steps": total_steps,
                        **{k: {"old": a, "new": b} for k, (a, b) in saved["length_changes"].items()}})
    return history


def _write_config(plan: RunPlan, loss_fn: TrainingLoss, history: list[dict[str, Any]]) -> None:
    """config.json: the config, the resolved patch size and focal, the loss and the run's length."""
    cfg, d = plan.cfg, plan.dist
    plan.out.mkdir(parents=True, exist_ok=True)
    write_json(plan.out / "config.json", {"config": cfg.model_dump(mode="json", fallback=repr), "patch_size": list(plan.size),
                                          "focal": plan.focal, "loss": repr(loss_fn), "total_steps": plan.total_steps,
                                          "steps_per_epoch": plan.steps_per_epoch, "processes": d.world,
                                          "global_batch": cfg.batch_size * d.world * cfg.accumulate,
                                          "length_history": history})
