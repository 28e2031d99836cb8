"""Process-group setup for ``torchrun`` (plain torch.distributed: gloo on CPU, nccl on GPU)."""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = ["DistInfo", "resolve_device", "setup_distributed"]


@dataclass(frozen=True)
class DistInfo:
    rank: int
    local_rank: int
    world_size: int
    device: torch.device
    initialized_here: bool

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def resolve_device(device: str, local_rank: int = 0) -> torch.device:
    """``"auto"`` → ``cuda:<local_rank>`` when CUDA is available, else ``cpu``."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        device = f"cuda:{local_rank}"
    return torch.device(device)


def setup_distributed(device: str) -> DistInfo:
    """Join the process group that ``torchrun`` describes (``WORLD_SIZE``/``RANK`` env vars).

    Without ``torchrun`` (or with one process) this is a single-process run. An existing process
    group is reused and left alone.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local_rank)
    initialized_here = False
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if dev.type == "cuda" else "gloo"
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        # DDP imports torch.distributed.nn.functional, whose functions take `group=group.WORLD`
        # as a default argument: imported after the group exists, ten defaults keep it alive past
        # destroy_process_group, and gloo's threads then die in interpreter teardown (rank exits
        # with SIGABRT, "terminate called without an active exception", now and then). Imported
        # first, the defaults are None.
        importlib.import_module("torch.distributed.nn.functional")

        dist.init_process_group(backend=backend)
        initialized_here = True
    if dist.is_initialized():
        world, rank = dist.get_world_size(), dist.get_rank()
    return DistInfo(rank, local_rank, world, dev, initialized_here)
