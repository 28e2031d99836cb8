"""equimanip.train: one trainer for every policy (EMA, atomic checkpoints, exact resume, DDP).

A policy is trained through ``compute_loss(batch) -> (loss, metrics)`` only::

    from equimanip.train import TrainConfig, train
    result = train(policy, dataset, TrainConfig(steps=2000, batch_size=64), "runs/dp3")
    result.policy  # the EMA copy, also exported to runs/dp3/policy

Under ``torchrun --nproc_per_node W`` the same call runs data-parallel (gloo on CPU, nccl on GPU).

One process writes a run folder at a time (``RunLock``); every refusal happens before the first
write; a resume steps back over damaged checkpoints and refuses changed hyperparameters unless
they are named in ``override`` (``TrainConfig`` says which fields are hyperparameters).
"""

from ._checkpoint import (
    CheckpointError,
    find_latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    load_resume_checkpoint,
    save_checkpoint,
)
from ._config import HYPERPARAMETERS, RUN_SETTINGS, TrainConfig, parse_override
from ._distributed import DistInfo, resolve_device, setup_distributed
from ._ema import EMA, ema_decay
from ._lock import RunLock, RunLockedError, ensure_unlocked
from ._logging import RunLogger, read_log
from ._loop import CosineWithWarmup, TrainResult, policy_identity, train
from ._sampler import ResumableSampler

__all__ = [
    "EMA",
    "HYPERPARAMETERS",
    "RUN_SETTINGS",
    "CheckpointError",
    "CosineWithWarmup",
    "DistInfo",
    "ResumableSampler",
    "RunLock",
    "RunLockedError",
    "RunLogger",
    "TrainConfig",
    "TrainResult",
    "ema_decay",
    "ensure_unlocked",
    "find_latest_checkpoint",
    "list_checkpoints",
    "load_checkpoint",
    "load_resume_checkpoint",
    "parse_override",
    "policy_identity",
    "read_log",
    "resolve_device",
    "save_checkpoint",
    "setup_distributed",
    "train",
]
