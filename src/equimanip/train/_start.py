"""The start of a run once every check passed: take the folder, record the start in it."""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

from ._checkpoint import quarantine_checkpoint
from ._config import TrainConfig
from ._distributed import DistInfo
from ._files import write_json_atomic
from ._lock import RunLock, RunLockedError
from ._logging import RunLogger
from ._resume import Change, record_overrides, run_signature

__all__ = ["Start", "record_start", "set_hyperparameters", "take_run"]


@dataclass(frozen=True)
class Start:
    """How ``train`` was asked to start: resume or not, the overridable fields, extra files."""

    resume: bool
    override: tuple[str, ...]
    run_files: dict[str, Any]


def set_hyperparameters(
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LambdaLR,
    cfg: TrainConfig,
) -> None:
    """After loading a checkpoint: ``cfg``'s lr, betas and weight decay in every group, and the
    current lr recomputed as ``LambdaLR`` does (the very same float when nothing changed), so an
    overridden lr or warm-up, or a longer ``steps``, holds from the first resumed step on."""
    scheduler.base_lrs = [cfg.lr] * len(optimizer.param_groups)
    for group, schedule in zip(optimizer.param_groups, scheduler.lr_lambdas, strict=True):
        group["initial_lr"] = cfg.lr
        group["lr"] = cfg.lr * schedule(scheduler.last_epoch)
        group["betas"] = cfg.betas
        group["weight_decay"] = cfg.weight_decay
    scheduler._last_lr = [g["lr"] for g in optimizer.param_groups]


def take_run(run_dir: Path, signature: tuple, info: DistInfo) -> RunLock | None:
    """Rank 0 locks ``run_dir`` and checks that its checkpoints are still those the checks
    read; if that fails every rank raises (a rank left in a collective would hang)."""
    lock, error = None, None
    if info.is_main:
        try:
            lock = RunLock(run_dir).acquire()
            if run_signature(run_dir) != signature:
                raise RunLockedError(
                    f"run {str(run_dir)!r}: its checkpoints changed while this process was "
                    "starting (another writer ended meanwhile): run the command again"
                )
        except (RunLockedError, OSError) as e:
            if lock is not None:
                lock.release()
            lock, error = None, e
    if info.distributed:
        seen: list[Any] = [None] * info.world_size
        dist.all_gather_object(seen, None if error is None else str(error))
        if error is None and seen[0] is not None:
            raise RunLockedError(f"rank 0 could not take the run folder: {seen[0]}")
    if error is not None:
        raise error
    return lock


def record_start(
    run_dir: Path,
    cfg: TrainConfig,
    identity: dict[str, Any],
    start: Start,
    ckpt: dict[str, Any] | None,
    skipped: list[tuple[Path, str]],
    changes: list[Change],
    step: int,
) -> RunLogger:
    """Rank 0, holding the lock, records the start of the run; returns its logger."""
    override_lines = record_overrides(run_dir, step, changes)  # first: it may refuse a bad file
    for path, reason in skipped:
        moved = quarantine_checkpoint(path)
        warnings.warn(
            f"resume: skipped damaged checkpoint {str(path)!r} ({reason}); moved to {str(moved)!r}",
            stacklevel=4,
        )
    if skipped and ckpt is not None:
        warnings.warn(
            f"resume: resuming from {str(ckpt['path'])!r} (step {ckpt['step']})", stacklevel=4
        )
    for line in override_lines:
        warnings.warn(line, stacklevel=4)
    write_json_atomic(run_dir / "train_config.json", dataclasses.asdict(cfg))
    write_json_atomic(run_dir / "policy.json", identity)
    for name, doc in start.run_files.items():
        write_json_atomic(run_dir / name, doc)
    # records after ``step`` belong to an interrupted run (at 0, to one that never saved a
    # checkpoint): dropped, as is a last line cut short by a killed process
    return RunLogger(run_dir, tensorboard=cfg.tensorboard, truncate_after=step)
