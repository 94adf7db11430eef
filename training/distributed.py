"""Several training processes (``torchrun``): the process group, this process's rank and device, means over ranks."""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import torch
import torch.distributed as dist

from m3vsnet.runtime.errors import InputError


@dataclass
class Distributed:
    """Where this process stands: rank, world size, its device, whether it set up the process group."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    initialised: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world_size > 1


def setup_distributed(device: str = "auto") -> Distributed:
    """Join the process group when started by ``torchrun`` (``WORLD_SIZE`` > 1), pick the device."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device == "auto" else device.startswith("cuda")
    if use_cuda and not torch.cuda.is_available():
        raise InputError("--device cuda was asked for but no CUDA device is available")
    if use_cuda:
        torch.cuda.set_device(local_rank % torch.cuda.device_count())
        chosen = torch.device("cuda", local_rank % torch.cuda.device_count())
    else:
        chosen = torch.device("cpu")
    initialised = False
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo", init_method="env://")
        initialised = True
    return Distributed(rank, world_size, local_rank, chosen, initialised)


def all_mean(values: torch.Tensor, info: Distributed) -> torch.Tensor:
    if info.active:
        values = values.clone()
        dist.all_reduce(values)
        values /= info.world_size
    return values
