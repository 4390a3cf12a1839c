"""The processes of a run: one, or ``torchrun --nproc_per_node N`` (DDP: NCCL on GPUs, gloo on CPU).

``Dist`` says which process this is and sums or waits across them (a no-op alone); ``SkipSampler``
resumes an epoch in its middle; ``parameter_checksums`` checks that DDP kept the ranks' weights equal.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections.abc import Iterator
from itertools import islice
from typing import Optional

import torch
import torch.distributed as dist
from torch import nn

__all__ = ["Dist", "init_distributed", "SkipSampler", "parameter_checksums"]


@dataclasses.dataclass(frozen=True)
class Dist:
    """This process's rank among ``world`` processes (rank 0, the main one, alone validates and writes)."""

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


def init_distributed(device_option: Optional[str]) -> tuple[Dist, torch.device]:
    """The process group ``torchrun`` set up (``WORLD_SIZE`` > 1), else one process; and this process's device."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:
        local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        use_cuda = torch.cuda.is_available() and (device_option is None or device_option.startswith("cuda"))
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if use_cuda else "gloo")
        d = Dist(dist.get_rank(), dist.get_world_size(), local_rank)
        if use_cuda:
            torch.cuda.set_device(local_rank)
            return d, torch.device("cuda", local_rank)
        return d, torch.device("cpu")
    if device_option is not None:
        return Dist(), torch.device(device_option)
    return Dist(), torch.device("cuda" if torch.cuda.is_available() else "cpu")


class SkipSampler(torch.utils.data.Sampler):
    """The first ``skip`` indices of ``sampler`` left out (a run resumed in the middle of an epoch)."""

    def __init__(self, sampler: torch.utils.data.Sampler, skip: int) -> None:
        self.sampler, self.skip = sampler, skip

    def __iter__(self) -> Iterator[int]:
        return islice(iter(self.sampler), self.skip, None)

    def __len__(self) -> int:
        return max(0, len(self.sampler) - self.skip)


def parameter_checksums(module: nn.Module, d: Dist, device: torch.device) -> list[float]:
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
