"""The one trainer: it knows a policy only through ``compute_loss(batch) -> (loss, metrics)``.

:func:`train` runs named steps: the set-up (:mod:`._setup`: checks, checkpoint, seed,
optimizer, restore, sampler, then the run folder, the loss module and the batches), the loop
(:mod:`._step`: one step, calibration, logging, checkpointing, evaluation, callbacks) and the
finish (last checkpoint, export)."""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch.distributed as dist
from torch import nn
from torch.utils.data import Dataset

from equimanip.policies import Policy, save_policy

from ._config import TrainConfig, parse_override
from ._distributed import DistInfo, setup_distributed
from ._resume import check_run_files
from ._setup import CosineWithWarmup, _Run, policy_identity
from ._start import Start
from ._step import EvalFn, StepCallback, _Loop

__all__ = ["CosineWithWarmup", "TrainResult", "policy_identity", "train"]


@dataclass
class TrainResult:
    run_dir: Path
    steps: int
    final_loss: float | None
    elapsed_s: float
    policy: (
        nn.Module
    )  # the EMA copy when EMA is on (what is evaluated and exported), else the policy
    checkpoint: Path | None


def train(
    policy: nn.Module,
    dataset: Dataset,
    cfg: TrainConfig,
    out_dir: str | Path,
    resume: bool = False,
    *,
    override: Iterable[str] = (),
    eval_fn: EvalFn | None = None,
    callbacks: Iterable[StepCallback] = (),
    export: bool = True,
    run_files: Mapping[str, Any] | None = None,
) -> TrainResult:
    """Train ``policy`` on ``dataset`` into the run directory ``out_dir``.

    ``policy``: an ``nn.Module`` with ``compute_loss(batch) -> (loss, metrics)`` (its normalizer
    already fitted); ``dataset[i]``: a dict of tensors (collated with the default collate).
    ``resume``: continue from the newest intact checkpoint of ``out_dir`` exactly (same batches,
    same RNG stream, same schedule; a damaged newer one is moved aside as ``.damaged-step_…``,
    with a warning naming both); without it, a run directory holding checkpoints is refused.
    ``override``: hyperparameters (``TrainConfig``'s docstring lists them) that may differ from
    the checkpoint's, as names or comma-separated names; a change not named is refused.
    ``eval_fn(policy, step) -> metrics``: called on rank 0 every ``cfg.eval_every`` steps with
    the EMA policy; its metrics go to the log. ``callbacks``: ``fn(step, record)`` after every
    step on every rank (a callback may raise to stop the run). ``export``: at the end, rank 0 saves
    the EMA policy with ``equimanip.policies.save_policy`` to ``<out_dir>/policy``.
    ``run_files``: ``{file name: JSON document}`` written into ``out_dir`` with the run's own
    records (the command's ``data.json``).

    Every check (configuration, checkpoint, policy, data, hyperparameters) runs before the
    first write into ``out_dir``: a refused call leaves the folder as it was. Rank 0 then holds
    an exclusive lock on ``out_dir`` (``RunLock``) until ``train`` returns; a second writer is
    refused with ``RunLockedError`` naming the holder.

    Under ``torchrun`` every process calls ``train``; gradients are averaged by
    ``DistributedDataParallel`` and only rank 0 logs and writes files.
    """
    if not hasattr(policy, "compute_loss"):
        raise ValueError(f"policy {type(policy).__name__} has no compute_loss(batch)")
    start = Start(resume, parse_override(override), check_run_files(run_files))
    if start.override and not resume:
        raise ValueError(f"override={start.override} needs resume=True (it changes a resumed run)")
    info = setup_distributed(cfg.device)
    run_dir = Path(out_dir)
    try:
        with contextlib.ExitStack() as run_stack:  # holds the run folder's lock
            return _train(
                policy,
                dataset,
                cfg,
                run_dir,
                start,
                eval_fn,
                list(callbacks),
                export,
                info,
                run_stack,
            )
    finally:
        if info.initialized_here and dist.is_initialized():
            dist.destroy_process_group()


def _train(
    policy: nn.Module,
    dataset: Dataset,
    cfg: TrainConfig,
    run_dir: Path,
    start: Start,
    eval_fn: EvalFn | None,
    callbacks: list[StepCallback],
    export: bool,
    info: DistInfo,
    run_stack: contextlib.ExitStack,
) -> TrainResult:
    # -- set-up: checks only, nothing below writes into run_dir until open_run ---------------
    run = _Run(policy, dataset, cfg, run_dir, start, info)
    run.find_checkpoint()
    run.seed()
    run.check_checkpoint()
    run.build_optimizer()
    run.restore()
    run.build_sampler()
    # -- every check passed: from here on rank 0 owns and writes run_dir ----------------------
    run.open_run(run_stack)
    model = run.loss_module()
    batch_iter = run.batch_iterator()
    # -- the loop ------------------------------------------------------------------------------
    loop = _Loop(run, model, eval_fn, callbacks)
    try:
        while not loop.should_stop():
            metrics, grad_norm = loop.train_step(next(batch_iter))
            loop.calibrate()
            record = loop.log(metrics, grad_norm)
            loop.checkpoint_due()
            loop.evaluate()
            loop.call_back(record)
        loop.checkpoint_last()
    finally:
        loop.close()
        del batch_iter
    return _finish(run, loop, export)


def _finish(run: _Run, loop: _Loop, export: bool) -> TrainResult:
    """Rank 0 exports the EMA policy (else the policy); every rank waits for it."""
    final = run.ema.model if run.ema is not None else run.policy
    if export and run.info.is_main:
        _export(final, run.run_dir / "policy")
    if run.info.distributed:
        dist.barrier()
    return TrainResult(run.run_dir, run.step, loop.last_loss, loop.elapsed(), final, loop.last_ckpt)


def _export(policy: nn.Module, path: Path) -> None:
    if not isinstance(policy, Policy):
        warnings.warn(
            f"{type(policy).__name__} is not an equimanip Policy: no export to {str(path)!r}",
            stacklevel=4,
        )
        return
    save_policy(policy, path)
