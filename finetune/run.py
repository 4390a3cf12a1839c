"""The parts of a fine-tuning run, each with one role, as the loop (``patchwrap.finetune.loop``) reads them.

- ``RunPlan``: what the run fixes at its start (config, processes, output folder, patches, length).
- ``Trainee``: the model being trained: the adapter, the module whose forward runs it, its loss.
- ``Optimisation``: the optimiser, its learning-rate schedule and the loss scaler, stepped and saved together.
- ``Progress``: where the run stands (step, epoch, position in the epoch, logs, best validation), saved in
  every checkpoint; ``LossAccumulator``: the training loss of the step and the epoch, on the device.
- ``Reporter``: what the run shows as it goes (progress bar, TensorBoard, step times, DDP checksums).

``Run`` holds one of each.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Optional

import torch
from torch import nn

from patchwrap.model.adapter import DepthAdapter

from .config import TrainConfig
from .distributed import Dist
from .forward import TrainForward, TrainingLoss

__all__ = ["RunPlan", "Trainee", "Optimisation", "Progress", "LossAccumulator", "Reporter", "Run"]


@dataclasses.dataclass(frozen=True)
class RunPlan:
    """What a run fixes at its start. ``size`` (h, w) and ``focal`` are the training patches' (``focal`` None
    where each image's own is kept); ``metadata`` goes into every weights file."""

    cfg: TrainConfig
    dist: Dist
    device: torch.device
    out: Path
    size: tuple[int, int]
    focal: Optional[float]
    total_steps: int
    steps_per_epoch: int
    metadata: dict[str, str]


@dataclasses.dataclass(frozen=True)
class Trainee:
    """The model being trained: ``adapter`` (its ``model`` holds the weights), ``module`` (the ``TrainForward``
    whose forward runs the adapter), ``net`` (``module``, or its DDP wrapper, which the steps call) and the loss."""

    adapter: DepthAdapter
    module: TrainForward
    net: nn.Module
    loss_fn: TrainingLoss


@dataclasses.dataclass(frozen=True)
class Optimisation:
    """The optimiser, its learning-rate schedule (a factor per optimiser step) and the loss scaler (fp16 only)."""

    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler

    def step(self) -> None:
        """One optimiser step on the (scaled) gradients, the schedule's next rate, the gradients cleared."""
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)

    def learning_rates(self) -> dict[str, float]:
        """``lr_<group name>`` of each parameter group, as logged."""
        return {f"lr_{g.get('name', i)}": g["lr"] for i, g in enumerate(self.optimizer.param_groups)}

    def state_dict(self) -> dict[str, Any]:
        return {"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "scaler": self.scaler.state_dict()}

    def load_state_dict(self, saved: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(saved["optimizer"])
        self.scheduler.load_state_dict(saved["scheduler"])
        self.scaler.load_state_dict(saved["scaler"])


@dataclasses.dataclass
class Progress:
    """Where the run stands: optimiser ``step``s taken, the ``epoch``, the micro-batches drawn in it, the batches
    ``skipped`` (no valid pixel), the train_log.csv and metrics.csv rows, the ``best`` validation and
    ``step_seconds`` ([seconds, steps] of the steps taken). Saved in every checkpoint as ``as_dict()``."""

    step: int = 0
    epoch: int = 0
    micro_in_epoch: int = 0
    skipped: int = 0
    log: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    metrics: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    best: Optional[dict[str, Any]] = None
    step_seconds: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0])

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, saved: dict[str, Any]) -> Progress:
        return cls(**{f.name: saved[f.name] for f in dataclasses.fields(cls)})


class LossAccumulator:
    """The training loss summed on the device, so that no step waits for the device to read it.

    ``add`` takes a micro-batch's loss. ``close_step`` sums the step's over the processes and returns the
    step's loss on the device: the mean of its micro-batch losses (the batches with a valid pixel, all
    processes), or None when there was none; it adds that loss to the epoch. ``epoch_mean`` reads the mean
    step loss of the epoch. The sums are float64, as the host's Python floats are (float32 on MPS).
    """

    def __init__(self, d: Dist, device: torch.device, epoch_sum: float = 0.0, epoch_steps: int = 0) -> None:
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


class Reporter:
    """What the run shows as it goes: the progress bar and TensorBoard (rank 0; TensorBoard when installed), the
    time of the steps since the last train_log.csv row, and under DDP the ranks' parameter checksums at each
    checkpoint (``rank_checksums``, for summary.json)."""

    def __init__(self, plan: RunPlan, initial_step: int) -> None:
        from tqdm import tqdm

        main = plan.dist.main
        self.bar = tqdm(total=plan.total_steps, initial=initial_step, desc="finetune", unit="step", dynamic_ncols=True,
                        disable=not (plan.cfg.progress and main))
        self.writer = _tensorboard(plan.out) if main else None
        self.rank_checksums: list[list[float]] = []
        self._window = [0.0, 0]

    def timed(self, seconds: float) -> None:
        """Counts a step's time towards the next train_log.csv row."""
        self._window[0] += seconds
        self._window[1] += 1

    def row_seconds(self) -> float:
        """The mean time of the steps since the previous row; the next row counts from here."""
        seconds = self._window[0] / self._window[1]
        self._window = [0.0, 0]
        return seconds

    def logged(self, step: int, loss: float, lr: float) -> None:
        """A train_log.csv row's loss to TensorBoard and the progress bar."""
        if self.writer is not None:
            self.writer.add_scalar("train/loss", loss, step)
        self.bar.set_postfix(loss=f"{loss:.4f}", lr=f"{lr:.2e}")

    def validated(self, step: int, epoch: int, train_loss: float, metric: str, metrics: dict[str, float]) -> None:
        """A validation's metrics to TensorBoard and a line under the progress bar."""
        if self.writer is not None:
            for k, v in metrics.items():
                self.writer.add_scalar(f"val/{k}", v, step)
        self.bar.write(f"epoch {epoch}: train loss {train_loss:.4f}, val {metric} {metrics[metric]:.4f}")

    def close(self) -> None:
        self.bar.close()
        if self.writer is not None:
            self.writer.close()


def _tensorboard(out: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard is optional
        return None
    return SummaryWriter(str(out / "tensorboard"))


@dataclasses.dataclass(frozen=True)
class Run:
    """One fine-tuning run: its plan, the model being trained, its optimisation, its progress and loss sums,
    and its reporter."""

    plan: RunPlan
    trainee: Trainee
    optimisation: Optimisation
    progress: Progress
    losses: LossAccumulator
    report: Reporter
