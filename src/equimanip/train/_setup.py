"""The trainer's set-up steps, in the order :func:`equimanip.train.train` runs them.

Every step up to :meth:`_Run.open_run` only checks and builds: nothing is written into the
run folder until each check has passed, so a refused call leaves the folder as it was.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import random
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset

from ._config import TrainConfig, hyperparameter_changes
from ._distributed import DistInfo
from ._ema import EMA
from ._helpers import _gather, _gather_batches, _restore_rng
from ._logging import RunLogger
from ._resume import refuse_changes, resume_point, run_signature
from ._sampler import ResumableSampler
from ._start import Start, record_start, set_hyperparameters, take_run

__all__ = ["CosineWithWarmup", "policy_identity"]


class CosineWithWarmup:
    """LR multiplier: linear warm-up over ``warmup`` steps, then a half cosine to 0 at ``total``.

    ``total=None`` (a ``minutes`` run before its step count is calibrated) holds 1 after warm-up.
    A callable object, so ``LambdaLR.state_dict`` stores ``warmup`` and ``total``.
    """

    def __init__(self, warmup: int, total: int | None) -> None:
        self.warmup, self.total = warmup, total

    def __call__(self, step: int) -> float:
        if step < self.warmup:
            return (step + 1) / (self.warmup + 1)
        if self.total is None:
            return 1.0
        progress = (step - self.warmup) / max(1, self.total - self.warmup)
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress))))


class _LossModule(nn.Module):
    """DDP synchronises gradients through ``forward``, so the loss call goes through one."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: Any) -> tuple[torch.Tensor, Mapping[str, Any]]:
        return self.policy.compute_loss(batch)


def policy_identity(policy: nn.Module) -> dict[str, Any]:
    """What a checkpoint records about the policy, to refuse loading it into another one."""
    config = getattr(policy, "config", None)
    cfg_json = None
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        cfg_json = json.loads(json.dumps(dataclasses.asdict(config), default=str))
    return {
        "class": f"{type(policy).__module__}.{type(policy).__qualname__}",
        "name": getattr(config, "name", getattr(policy, "name", None)),
        "config": cfg_json,
    }


# warnings point at the caller of train(): warn() <- step <- _train <- train <- caller
_CALLER = 4


class _Run:
    """What the steps share: the inputs, the training objects and the counters (``step``
    optimizer steps, ``batches`` drawn, ``prior_elapsed`` seconds of earlier sessions).

    Built by the methods below, each one named step of the set-up."""

    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    schedule: CosineWithWarmup
    ema: EMA | None
    params: list[nn.Parameter]
    sampler: ResumableSampler
    logger: RunLogger | None

    def __init__(
        self,
        policy: nn.Module,
        dataset: Dataset,
        cfg: TrainConfig,
        run_dir: Path,
        start: Start,
        info: DistInfo,
    ) -> None:
        """Check that the batch splits over the processes and that the dataset has samples."""
        self.policy, self.dataset, self.cfg = policy, dataset, cfg
        self.run_dir, self.start, self.info = run_dir, start, info
        self.device = info.device
        if cfg.batch_size % info.world_size:
            raise ValueError(
                f"batch_size={cfg.batch_size} must be divisible by the {info.world_size} processes"
            )
        self.per_rank = cfg.batch_size // info.world_size
        self.n = len(dataset)  # type: ignore[arg-type]
        if self.n < 1:
            raise ValueError("dataset is empty")
        self.step, self.batches, self.prior_elapsed = 0, 0, 0.0
        self.changes: list[tuple[str, Any, Any]] = []

    def find_checkpoint(self) -> None:
        """The run folder's signature and the checkpoint to resume from (``ckpt`` None: a fresh
        start, with a warning when ``resume`` found none); every rank must agree on it."""
        info = self.info
        self.signature = run_signature(self.run_dir)
        self.ckpt, self.skipped = resume_point(self.run_dir, self.start.resume)
        if info.distributed:  # every rank must agree on the checkpoint
            flags = _gather(None if self.ckpt is None else self.ckpt["step"], info)
            if len(set(flags)) != 1:
                raise RuntimeError(f"ranks disagree on the checkpoint to resume from: {flags}")
        if self.start.resume and self.ckpt is None and info.is_main:
            warnings.warn(
                f"resume: no checkpoint in {str(self.run_dir)!r}, starting fresh",
                stacklevel=_CALLER,
            )

    def seed(self) -> None:
        """Seed torch, random and numpy with ``cfg.seed + rank``."""
        seed, rank = self.cfg.seed, self.info.rank
        torch.manual_seed(seed + rank)
        random.seed(seed + rank)
        np.random.seed((seed + rank) % 2**32)

    def check_checkpoint(self) -> None:
        """The policy's identity; against a checkpoint: the same policy, the same dataset size,
        hyperparameter changes only where overridden, then its weights loaded."""
        policy, ckpt = self.policy, self.ckpt
        self.identity = identity = policy_identity(policy)
        if ckpt is None:
            return
        saved = ckpt["state"].get("policy", {})
        if (saved.get("class"), saved.get("name")) != (identity["class"], identity["name"]):
            raise ValueError(
                f"checkpoint {str(ckpt['path'])!r} is from policy {saved.get('name')!r} "
                f"({saved.get('class')}), not {identity['name']!r} ({identity['class']})"
            )
        saved_n = ckpt["state"].get("dataset_len")  # None in checkpoints older than the field
        if saved_n is not None and int(saved_n) != self.n:
            raise ValueError(
                f"resume: checkpoint {str(ckpt['path'])!r} was trained on a dataset of {saved_n} "
                f"samples, this one has {self.n}: resume with the run's own data, or train into "
                "a new out_dir"
            )
        self.changes = hyperparameter_changes(ckpt["state"].get("train_config"), self.cfg)
        refuse_changes(self.changes, self.start.override, ckpt)
        try:
            policy.load_state_dict(ckpt["model"])
        except RuntimeError as e:
            raise ValueError(
                f"checkpoint {str(ckpt['path'])!r} does not fit the policy: {e}"
            ) from e

    def build_optimizer(self) -> None:
        """The policy on its device in train mode; AdamW over its trainable parameters, the
        warm-up + cosine schedule, and the EMA copy when ``cfg.ema``."""
        cfg, policy = self.cfg, self.policy
        policy.to(self.device).train()
        self.params = [p for p in policy.parameters() if p.requires_grad]
        if not self.params:
            raise ValueError(f"policy {type(policy).__name__} has no trainable parameters")
        self.optimizer = torch.optim.AdamW(
            self.params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay
        )
        self.schedule = CosineWithWarmup(cfg.warmup, cfg.steps)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, self.schedule)
        self.ema = (
            EMA(
                policy,
                inv_gamma=cfg.ema_inv_gamma,
                power=cfg.ema_power,
                min_value=cfg.ema_min,
                max_value=cfg.ema_max,
            )
            if cfg.ema
            else None
        )

    def restore(self) -> None:
        """From the checkpoint: optimizer, scheduler (its length following this run's config),
        hyperparameters, EMA, the counters and, with the same number of processes, each rank's
        RNG stream (with another number: a warning that the batches and noise differ)."""
        ckpt, cfg, info, ema = self.ckpt, self.cfg, self.info, self.ema
        if ckpt is None:
            return
        st = ckpt["state"]
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(st["scheduler"])
        # the schedule follows this run's config (same as the saved one for an exact resume;
        # a longer ``steps`` extends the run); a minutes-only run starts from its saved length
        self.schedule.warmup = cfg.warmup
        if cfg.steps is not None:
            self.schedule.total = cfg.steps
        set_hyperparameters(self.optimizer, self.scheduler, cfg)
        if ema is not None:
            if ckpt["ema"] is not None:
                ema.model.load_state_dict(ckpt["ema"])
                ema.load_state(st["ema"])
            elif "ema" not in {name for name, _, _ in self.changes}:  # an override: afresh
                raise ValueError(f"checkpoint {str(ckpt['path'])!r} has no EMA weights")
        self.step, self.batches = int(st["step"]), int(st["batches"])
        self.prior_elapsed = float(st["elapsed_s"])
        saved_world = int(st.get("world_size", 1))
        if saved_world == info.world_size:
            rng = ckpt["rng"]
            snap = st["rng"][info.rank]
            snap["torch"] = rng[f"torch/{info.rank}"]
            snap["cuda"] = rng.get(f"cuda/{info.rank}")
            _restore_rng(snap, self.device)
        elif info.is_main:
            warnings.warn(
                f"resuming a {saved_world}-process run with {info.world_size} processes: the "
                "batch order and RNG stream differ from the uninterrupted run",
                stacklevel=_CALLER,
            )

    def build_sampler(self) -> None:
        """The resumable sampler from the batch reached (its size check is a refusal too)."""
        info = self.info
        self.sampler = ResumableSampler(
            self.n,
            batch_size=self.per_rank,
            seed=self.cfg.seed,
            rank=info.rank,
            world_size=info.world_size,
            start_batch=self.batches,
        )

    def open_run(self, run_stack: contextlib.ExitStack) -> None:
        """Every check passed: rank 0 takes the run folder's lock (released by ``run_stack``)
        and records the start; ``logger`` is rank 0's log (None on the other ranks)."""
        lock = take_run(self.run_dir, self.signature, self.info)
        if lock is not None:
            run_stack.callback(lock.release)  # released when train returns or raises
        self.logger = (
            record_start(
                self.run_dir,
                self.cfg,
                self.identity,
                self.start,
                self.ckpt,
                self.skipped,
                self.changes,
                self.step,
            )
            if self.info.is_main
            else None
        )

    def loss_module(self) -> nn.Module:
        """The loss call as a module: wrapped in DDP under torchrun, compiled with
        ``cfg.compile``."""
        cfg, info, device = self.cfg, self.info, self.device
        model: nn.Module = _LossModule(self.policy)
        if info.distributed:
            model = DistributedDataParallel(
                model,
                device_ids=[device.index] if device.type == "cuda" else None,
                find_unused_parameters=cfg.find_unused_parameters,
            )
        if cfg.compile:
            # the loss module (DDP-wrapped or not) as one compiled callable; the policy itself
            # stays uncompiled, so its state dict, the EMA copy and the exported weights are
            # unchanged; static shapes (every step's batch has the same size): dynamo's
            # automatic dynamic shapes turn the action chunk's length symbolic and
            # torch.randn(shape) then fails
            model = torch.compile(model, dynamic=False)
        return model

    def batch_iterator(self) -> Iterator[Any]:
        """This rank's batches: one gather per key where the dataset has ``get_batch`` (and no
        workers), else a ``DataLoader`` over the sampler."""
        cfg, dataset = self.cfg, self.dataset
        if hasattr(dataset, "get_batch") and cfg.num_workers == 0:
            # one fancy-indexing gather per key (SequenceDataset.get_batch) instead of collating
            return _gather_batches(dataset, self.sampler, self.per_rank)
        loader = DataLoader(
            dataset,
            batch_size=self.per_rank,
            sampler=self.sampler,
            num_workers=cfg.num_workers,
            pin_memory=self.device.type == "cuda",
            persistent_workers=cfg.num_workers > 0,
            generator=torch.Generator().manual_seed(cfg.seed * 1_000_003 + self.batches),
        )
        return iter(loader)
