"""equimanip.train: one trainer for every policy (EMA, atomic checkpoints, exact resume, DDP).

A policy is trained through ``compute_loss(batch) -> (loss, metrics)`` only::

    from equimanip.train import TrainConfig, train
    result = train(policy, dataset, TrainConfig(steps=2000, batch_size=64), "runs/dp3")
    result.policy  # the EMA copy, also exported to runs/dp3/policy

Under ``torchrun --nproc_per_node W`` the same call runs data-parallel (gloo on CPU, nccl on GPU).
"""

from ._checkpoint import (
    find_latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    save_checkpoint,
)
from ._config import TrainConfig
from ._distributed import DistInfo, resolve_device, setup_distributed
from ._ema import EMA, ema_decay
from ._logging import RunLogger, read_log
from ._loop import CosineWithWarmup, TrainResult, policy_identity, train
from ._sampler import ResumableSampler

__all__ = [
    "EMA",
    "CosineWithWarmup",
    "DistInfo",
    "ResumableSampler",
    "RunLogger",
    "TrainConfig",
    "TrainResult",
    "ema_decay",
    "find_latest_checkpoint",
    "list_checkpoints",
    "load_checkpoint",
    "policy_identity",
    "read_log",
    "resolve_device",
    "save_checkpoint",
    "setup_distributed",
    "train",
]
