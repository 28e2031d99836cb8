"""The trainer's loop steps: the stop test, one optimisation step, the schedule's calibration
(a minutes run), logging, checkpointing, evaluation and the callbacks, each a method of
:class:`_Loop`, which :func:`equimanip.train.train` calls in that order every step."""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from tqdm.auto import tqdm

from ._checkpoint import save_checkpoint
from ._helpers import (
    _broadcast_float,
    _gather,
    _mean_across,
    _nonfinite_keys,
    _rng_snapshot,
    _run_policy_checks,
    _scalar,
    _to_device,
)
from ._setup import _Run

EvalFn = Callable[[nn.Module, int], Mapping[str, float]]
StepCallback = Callable[[int, dict[str, Any]], None]


class _Loop:
    """The loop's own state (progress bar, clocks, last loss, last checkpoint) over a
    :class:`_Run`, whose ``step`` / ``batches`` counters the steps advance."""

    def __init__(
        self,
        run: _Run,
        model: nn.Module,
        eval_fn: EvalFn | None,
        callbacks: list[StepCallback],
    ) -> None:
        cfg = run.cfg
        self.run, self.model, self.eval_fn, self.callbacks = run, model, eval_fn, callbacks
        # a minutes-only run measures its speed and keeps re-estimating the schedule's length
        self.timed_schedule = cfg.steps is None
        self.budget_s = cfg.minutes * 60.0 if cfg.minutes is not None else math.inf
        self.max_steps = cfg.steps if cfg.steps is not None else None
        self.pbar = tqdm(
            total=self.max_steps,
            initial=run.step,
            disable=not (run.info.is_main and cfg.progress),
            dynamic_ncols=True,
            desc="train",
        )
        self.t0 = time.monotonic()
        self.t_log, self.step_log = self.t0, run.step
        self.last_loss: float | None = None
        self.calib_start: tuple[int, float] | None = None
        self.last_ckpt: Path | None = None
        self.last_ckpt_step = -1  # known on every rank (only rank 0 gets the path)
        self.checked_eagerly = False

    def elapsed(self) -> float:
        """Seconds of training, earlier sessions of a resumed run included."""
        return self.run.prior_elapsed + time.monotonic() - self.t0

    def should_stop(self) -> bool:
        """The step count reached, or the minutes budget spent (rank 0's clock decides)."""
        run = self.run
        if self.max_steps is not None and run.step >= self.max_steps:
            return True
        if run.cfg.minutes is not None:
            return bool(_broadcast_float(float(self.elapsed() >= self.budget_s), run.info))
        return False

    def train_step(self, batch: Any) -> tuple[Mapping[str, Any], float | None]:
        """One optimisation step on ``batch``: loss (a non-finite one is refused, naming the
        batch keys that hold non-finite values), backward, gradient clipping, optimizer,
        scheduler and EMA; returns the policy's metrics and the gradient norm."""
        run = self.run
        cfg, device = run.cfg, run.device
        batch = _to_device(batch, device)
        if cfg.compile and not self.checked_eagerly:
            # an unfitted normalizer gives a finite loss: only an eager run catches it
            _run_policy_checks(run.policy, batch, device)
            self.checked_eagerly = True
        loss, metrics = self.model(batch)
        if not bool(torch.isfinite(loss)):
            if cfg.compile:  # the policy's own error names the cause better than this one
                _run_policy_checks(run.policy, batch, device)
            keys = _nonfinite_keys(batch)
            where = f"; non-finite values in batch keys {keys}" if keys else ""
            raise ValueError(f"loss is {float(loss.detach())} at step {run.step + 1}{where}")
        run.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = (
            float(torch.nn.utils.clip_grad_norm_(run.params, cfg.grad_clip))
            if cfg.grad_clip is not None
            else None
        )
        run.optimizer.step()
        run.scheduler.step()
        if run.ema is not None:
            run.ema.update(run.policy)
        run.step += 1
        run.batches += 1
        self.pbar.update(1)
        self.last_loss = float(loss.detach())
        return metrics, grad_norm

    def calibrate(self) -> None:
        """A minutes-only run: re-estimate the schedule's length from the measured speed."""
        if not self.timed_schedule:
            return
        # steps/s since the first calibration_steps (which pay start-up costs) sets the
        # schedule's length for the time left, re-estimated every calibration_steps: a
        # shared machine's speed drifts, and a length fixed from one early sample ends
        # the cosine too early (lr 0 for the rest of the budget) or too late
        run = self.run
        step, every = run.step, run.cfg.calibration_steps
        if self.calib_start is None:
            if step >= every:
                self.calib_start = (step, time.monotonic())
        elif (step - self.calib_start[0]) % every == 0:
            rate = (step - self.calib_start[0]) / max(1e-9, time.monotonic() - self.calib_start[1])
            total = max(step + 1, int(step + rate * max(0.0, self.budget_s - self.elapsed())))
            run.schedule.total = int(_broadcast_float(float(total), run.info))
            self.pbar.total = run.schedule.total
            self.pbar.refresh()

    def log(self, metrics: Mapping[str, Any], grad_norm: float | None) -> dict[str, Any]:
        """Every ``cfg.log_every`` steps: the record (loss averaged over ranks, lr, speed,
        elapsed, gradient norm, EMA decay, the policy's metrics as ``train/...``), written by
        rank 0; returns it ({} on other steps)."""
        run = self.run
        cfg, step = run.cfg, run.step
        if not (cfg.log_every and step % cfg.log_every == 0):
            return {}
        now = time.monotonic()
        record: dict[str, Any] = {
            "step": step,
            "loss": _mean_across(self.last_loss, run.info),
            "lr": run.scheduler.get_last_lr()[0],
            "steps_per_s": (step - self.step_log) / max(1e-9, now - self.t_log),
            "elapsed_s": self.elapsed(),
        }
        if grad_norm is not None:
            record["grad_norm"] = grad_norm
        if run.ema is not None:
            record["ema_decay"] = run.ema.decay
        record.update({f"train/{k}": _scalar(v) for k, v in dict(metrics).items()})
        self.t_log, self.step_log = now, step
        if run.logger is not None:
            run.logger.log(record)
            self.pbar.set_postfix(loss=f"{self.last_loss:.4f}", lr=f"{record['lr']:.2e}")
        return record

    def checkpoint(self) -> Path | None:
        """Save a checkpoint now (every rank's RNG gathered; rank 0 writes and gets the path)."""
        run = self.run
        info, ema = run.info, run.ema
        snaps = _gather(_rng_snapshot(run.device), info)
        if not info.is_main:
            return None
        rng_tensors = {f"torch/{r}": s["torch"] for r, s in enumerate(snaps)}
        rng_tensors.update(
            {f"cuda/{r}": s["cuda"] for r, s in enumerate(snaps) if s["cuda"] is not None}
        )
        rng_json = [{k: v for k, v in s.items() if k not in ("torch", "cuda")} for s in snaps]
        state = {
            "batches": run.batches,
            "dataset_len": run.n,  # an exact resume needs the same samples: checked on resume
            "elapsed_s": self.elapsed(),
            "world_size": info.world_size,
            "scheduler": json.loads(json.dumps(run.scheduler.state_dict())),
            "ema": ema.state() if ema is not None else None,
            "rng": rng_json,
            "policy": run.identity,
            "train_config": dataclasses.asdict(run.cfg),
        }
        return save_checkpoint(
            run.run_dir,
            run.step,
            model=run.policy.state_dict(),
            ema=ema.model.state_dict() if ema is not None else None,
            optimizer=run.optimizer.state_dict(),
            rng=rng_tensors,
            state=state,
            keep=run.cfg.keep_checkpoints,
        )

    def checkpoint_due(self) -> None:
        """Every ``cfg.ckpt_every`` steps: a checkpoint."""
        every, step = self.run.cfg.ckpt_every, self.run.step
        if every and step % every == 0:
            self.last_ckpt, self.last_ckpt_step = self.checkpoint() or self.last_ckpt, step

    def checkpoint_last(self) -> None:
        """At the end: a checkpoint of the last step unless it has one already."""
        step = self.run.step
        if step > 0 and self.last_ckpt_step != step:
            self.last_ckpt, self.last_ckpt_step = self.checkpoint() or self.last_ckpt, step

    def evaluate(self) -> None:
        """Every ``cfg.eval_every`` steps: ``eval_fn`` on rank 0 with the EMA policy in eval
        mode, its metrics logged as ``eval/...``; the other ranks wait."""
        run = self.run
        cfg, info, step = run.cfg, run.info, run.step
        if self.eval_fn is None or not cfg.eval_every or step % cfg.eval_every:
            return
        if info.is_main:
            target = run.ema.model if run.ema is not None else run.policy
            was_training = target.training
            target.eval()
            ev = {f"eval/{k}": _scalar(v) for k, v in self.eval_fn(target, step).items()}
            target.train(was_training)
            if run.logger is not None:
                run.logger.log({"step": step, **ev})
        if info.distributed:
            dist.barrier()

    def call_back(self, record: dict[str, Any]) -> None:
        """Every callback with the step and its record (on every rank)."""
        step = self.run.step
        for cb in self.callbacks:
            cb(step, {"step": step, "loss": self.last_loss, **record})

    def close(self) -> None:
        """Close the progress bar and the log."""
        self.pbar.close()
        if self.run.logger is not None:
            self.run.logger.close()
