"""The one trainer: it knows a policy only through ``compute_loss(batch) -> (loss, metrics)``."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import random
import time
import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from equimanip.policies import Policy, save_policy

from ._checkpoint import save_checkpoint
from ._config import TrainConfig, hyperparameter_changes, parse_override
from ._distributed import DistInfo, setup_distributed
from ._ema import EMA
from ._resume import check_run_files, refuse_changes, resume_point, run_signature
from ._sampler import ResumableSampler
from ._start import Start, record_start, set_hyperparameters, take_run

__all__ = ["CosineWithWarmup", "TrainResult", "policy_identity", "train"]

EvalFn = Callable[[nn.Module, int], Mapping[str, float]]
StepCallback = Callable[[int, dict[str, Any]], None]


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


def _to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: _to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(_to_device(v, device) for v in batch)
    return batch


def _nonfinite_keys(batch: Any, prefix: str = "") -> list[str]:
    if isinstance(batch, torch.Tensor):
        if batch.dtype.is_floating_point and not bool(torch.isfinite(batch).all()):
            return [prefix or "<batch>"]
        return []
    if isinstance(batch, Mapping):
        return [k for key, v in batch.items() for k in _nonfinite_keys(v, f"{prefix}{key}")]
    return []


def _gather_batches(dataset: Any, sampler: ResumableSampler, size: int):
    it = iter(sampler)
    while True:
        yield dataset.get_batch([next(it) for _ in range(size)])


def _rng_snapshot(device: torch.device) -> dict[str, Any]:
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None,
        "python": json.loads(json.dumps(random.getstate())),
        "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]],
    }


def _restore_rng(snap: dict[str, Any], device: torch.device) -> None:
    torch.set_rng_state(snap["torch"])
    if snap.get("cuda") is not None and device.type == "cuda":
        torch.cuda.set_rng_state(snap["cuda"], device)
    version, internal, gauss = snap["python"]
    random.setstate((version, tuple(internal), gauss))
    name, keys, pos, has_gauss, cached = snap["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))


def _run_policy_checks(policy: nn.Module, batch: Any, device: torch.device) -> None:
    """Run ``policy.compute_loss(batch)`` eagerly for its data checks, which the compiled graph
    skips (they would split it); the RNG is put back after, so training draws the same noise."""
    snap = _rng_snapshot(device)
    with torch.no_grad():
        policy.compute_loss(batch)
    _restore_rng(snap, device)


def _gather(obj: Any, info: DistInfo) -> list[Any]:
    if not info.distributed:
        return [obj]
    out: list[Any] = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def _broadcast_float(value: float, info: DistInfo) -> float:
    if not info.distributed:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=info.device)
    dist.broadcast(t, src=0)
    return float(t.item())


def _mean_across(value: float, info: DistInfo) -> float:
    if not info.distributed:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=info.device)
    dist.all_reduce(t)
    return float(t.item()) / info.world_size


def _scalar(v: Any) -> Any:
    if isinstance(v, torch.Tensor) and v.numel() == 1:
        return float(v.detach())
    return v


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
    device = info.device
    if cfg.batch_size % info.world_size:
        raise ValueError(
            f"batch_size={cfg.batch_size} must be divisible by the {info.world_size} processes"
        )
    per_rank = cfg.batch_size // info.world_size
    n = len(dataset)  # type: ignore[arg-type]
    if n < 1:
        raise ValueError("dataset is empty")

    # -- checks: nothing below writes into run_dir until take_run ----------------------------
    signature = run_signature(run_dir)
    ckpt, skipped = resume_point(run_dir, start.resume)
    if info.distributed:  # every rank must agree on the checkpoint
        flags = _gather(None if ckpt is None else ckpt["step"], info)
        if len(set(flags)) != 1:
            raise RuntimeError(f"ranks disagree on the checkpoint to resume from: {flags}")
    if start.resume and ckpt is None and info.is_main:
        warnings.warn(f"resume: no checkpoint in {str(run_dir)!r}, starting fresh", stacklevel=3)

    torch.manual_seed(cfg.seed + info.rank)
    random.seed(cfg.seed + info.rank)
    np.random.seed((cfg.seed + info.rank) % 2**32)

    identity = policy_identity(policy)
    changes: list[tuple[str, Any, Any]] = []
    if ckpt is not None:
        saved = ckpt["state"].get("policy", {})
        if (saved.get("class"), saved.get("name")) != (identity["class"], identity["name"]):
            raise ValueError(
                f"checkpoint {str(ckpt['path'])!r} is from policy {saved.get('name')!r} "
                f"({saved.get('class')}), not {identity['name']!r} ({identity['class']})"
            )
        saved_n = ckpt["state"].get("dataset_len")  # None in checkpoints older than the field
        if saved_n is not None and int(saved_n) != n:
            raise ValueError(
                f"resume: checkpoint {str(ckpt['path'])!r} was trained on a dataset of {saved_n} "
                f"samples, this one has {n}: resume with the run's own data, or train into a new "
                "out_dir"
            )
        changes = hyperparameter_changes(ckpt["state"].get("train_config"), cfg)
        refuse_changes(changes, start.override, ckpt)
        try:
            policy.load_state_dict(ckpt["model"])
        except RuntimeError as e:
            raise ValueError(
                f"checkpoint {str(ckpt['path'])!r} does not fit the policy: {e}"
            ) from e

    policy.to(device).train()
    params = [p for p in policy.parameters() if p.requires_grad]
    if not params:
        raise ValueError(f"policy {type(policy).__name__} has no trainable parameters")
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    schedule = CosineWithWarmup(cfg.warmup, cfg.steps)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
    ema = (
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

    step, batches, prior_elapsed = 0, 0, 0.0
    # a minutes-only run measures its speed and keeps re-estimating the schedule's length
    timed_schedule = cfg.steps is None
    if ckpt is not None:
        st = ckpt["state"]
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(st["scheduler"])
        # the schedule follows this run's config (same as the saved one for an exact resume;
        # a longer ``steps`` extends the run); a minutes-only run starts from its saved length
        schedule.warmup = cfg.warmup
        if cfg.steps is not None:
            schedule.total = cfg.steps
        set_hyperparameters(optimizer, scheduler, cfg)
        if ema is not None:
            if ckpt["ema"] is not None:
                ema.model.load_state_dict(ckpt["ema"])
                ema.load_state(st["ema"])
            elif "ema" not in {name for name, _, _ in changes}:  # an override starts it afresh
                raise ValueError(f"checkpoint {str(ckpt['path'])!r} has no EMA weights")
        step, batches, prior_elapsed = int(st["step"]), int(st["batches"]), float(st["elapsed_s"])
        saved_world = int(st.get("world_size", 1))
        if saved_world == info.world_size:
            rng = ckpt["rng"]
            snap = st["rng"][info.rank]
            snap["torch"] = rng[f"torch/{info.rank}"]
            snap["cuda"] = rng.get(f"cuda/{info.rank}")
            _restore_rng(snap, device)
        elif info.is_main:
            warnings.warn(
                f"resuming a {saved_world}-process run with {info.world_size} processes: the "
                "batch order and RNG stream differ from the uninterrupted run",
                stacklevel=3,
            )

    # the sampler's size check is a refusal too: built before anything is written
    sampler = ResumableSampler(
        n,
        batch_size=per_rank,
        seed=cfg.seed,
        rank=info.rank,
        world_size=info.world_size,
        start_batch=batches,
    )

    # -- every check passed: from here on rank 0 owns and writes run_dir ----------------------
    lock = take_run(run_dir, signature, info)
    if lock is not None:
        run_stack.callback(lock.release)  # released when train returns or raises
    logger = (
        record_start(run_dir, cfg, identity, start, ckpt, skipped, changes, step)
        if info.is_main
        else None
    )
    model: nn.Module = _LossModule(policy)
    if info.distributed:
        model = DistributedDataParallel(
            model,
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=cfg.find_unused_parameters,
        )
    if cfg.compile:
        # the loss module (DDP-wrapped or not) as one compiled callable; the policy itself stays
        # uncompiled, so its state dict, the EMA copy and the exported weights are unchanged;
        # static shapes (every step's batch has the same size): dynamo's automatic dynamic
        # shapes turn the action chunk's length symbolic and torch.randn(shape) then fails
        model = torch.compile(model, dynamic=False)
    if hasattr(dataset, "get_batch") and cfg.num_workers == 0:
        # one fancy-indexing gather per key (SequenceDataset.get_batch) instead of collating
        batch_iter = _gather_batches(dataset, sampler, per_rank)
    else:
        loader = DataLoader(
            dataset,
            batch_size=per_rank,
            sampler=sampler,
            num_workers=cfg.num_workers,
            pin_memory=device.type == "cuda",
            persistent_workers=cfg.num_workers > 0,
            generator=torch.Generator().manual_seed(cfg.seed * 1_000_003 + batches),
        )
        batch_iter = iter(loader)

    budget_s = cfg.minutes * 60.0 if cfg.minutes is not None else math.inf
    max_steps = cfg.steps if cfg.steps is not None else None
    pbar = tqdm(
        total=max_steps,
        initial=step,
        disable=not (info.is_main and cfg.progress),
        dynamic_ncols=True,
        desc="train",
    )
    t0 = time.monotonic()
    t_log, step_log = t0, step
    last_loss: float | None = None
    calib_start: tuple[int, float] | None = None
    last_ckpt: Path | None = None
    last_ckpt_step = -1  # known on every rank (only rank 0 gets the path)

    def elapsed() -> float:
        return prior_elapsed + time.monotonic() - t0

    def checkpoint() -> Path | None:
        snaps = _gather(_rng_snapshot(device), info)
        if not info.is_main:
            return None
        rng_tensors = {f"torch/{r}": s["torch"] for r, s in enumerate(snaps)}
        rng_tensors.update(
            {f"cuda/{r}": s["cuda"] for r, s in enumerate(snaps) if s["cuda"] is not None}
        )
        rng_json = [{k: v for k, v in s.items() if k not in ("torch", "cuda")} for s in snaps]
        state = {
            "batches": batches,
            "dataset_len": n,  # an exact resume needs the same samples: checked on resume
            "elapsed_s": elapsed(),
            "world_size": info.world_size,
            "scheduler": json.loads(json.dumps(scheduler.state_dict())),
            "ema": ema.state() if ema is not None else None,
            "rng": rng_json,
            "policy": identity,
            "train_config": dataclasses.asdict(cfg),
        }
        return save_checkpoint(
            run_dir,
            step,
            model=policy.state_dict(),
            ema=ema.model.state_dict() if ema is not None else None,
            optimizer=optimizer.state_dict(),
            rng=rng_tensors,
            state=state,
            keep=cfg.keep_checkpoints,
        )

    checked_eagerly = False
    try:
        while True:
            if max_steps is not None and step >= max_steps:
                break
            if cfg.minutes is not None:
                stop = _broadcast_float(float(elapsed() >= budget_s), info)
                if stop:
                    break
            batch = _to_device(next(batch_iter), device)
            if cfg.compile and not checked_eagerly:
                # an unfitted normalizer gives a finite loss: only an eager run catches it
                _run_policy_checks(policy, batch, device)
                checked_eagerly = True
            loss, metrics = model(batch)
            if not bool(torch.isfinite(loss)):
                if cfg.compile:  # the policy's own error names the cause better than this one
                    _run_policy_checks(policy, batch, device)
                keys = _nonfinite_keys(batch)
                where = f"; non-finite values in batch keys {keys}" if keys else ""
                raise ValueError(f"loss is {float(loss.detach())} at step {step + 1}{where}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = (
                float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip))
                if cfg.grad_clip is not None
                else None
            )
            optimizer.step()
            scheduler.step()
            if ema is not None:
                ema.update(policy)
            step += 1
            batches += 1
            pbar.update(1)
            last_loss = float(loss.detach())

            if timed_schedule:
                # steps/s since the first calibration_steps (which pay start-up costs) sets the
                # schedule's length for the time left, re-estimated every calibration_steps: a
                # shared machine's speed drifts, and a length fixed from one early sample ends
                # the cosine too early (lr 0 for the rest of the budget) or too late
                if calib_start is None:
                    if step >= cfg.calibration_steps:
                        calib_start = (step, time.monotonic())
                elif (step - calib_start[0]) % cfg.calibration_steps == 0:
                    rate = (step - calib_start[0]) / max(1e-9, time.monotonic() - calib_start[1])
                    total = max(step + 1, int(step + rate * max(0.0, budget_s - elapsed())))
                    schedule.total = int(_broadcast_float(float(total), info))
                    pbar.total = schedule.total
                    pbar.refresh()

            record: dict[str, Any] = {}
            if cfg.log_every and step % cfg.log_every == 0:
                now = time.monotonic()
                record = {
                    "step": step,
                    "loss": _mean_across(last_loss, info),
                    "lr": scheduler.get_last_lr()[0],
                    "steps_per_s": (step - step_log) / max(1e-9, now - t_log),
                    "elapsed_s": elapsed(),
                }
                if grad_norm is not None:
                    record["grad_norm"] = grad_norm
                if ema is not None:
                    record["ema_decay"] = ema.decay
                record.update({f"train/{k}": _scalar(v) for k, v in dict(metrics).items()})
                t_log, step_log = now, step
                if logger is not None:
                    logger.log(record)
                    pbar.set_postfix(loss=f"{last_loss:.4f}", lr=f"{record['lr']:.2e}")
            if cfg.ckpt_every and step % cfg.ckpt_every == 0:
                last_ckpt, last_ckpt_step = checkpoint() or last_ckpt, step
            if eval_fn is not None and cfg.eval_every and step % cfg.eval_every == 0:
                if info.is_main:
                    target = ema.model if ema is not None else policy
                    was_training = target.training
                    target.eval()
                    ev = {f"eval/{k}": _scalar(v) for k, v in eval_fn(target, step).items()}
                    target.train(was_training)
                    if logger is not None:
                        logger.log({"step": step, **ev})
                if info.distributed:
                    dist.barrier()
            for cb in callbacks:
                cb(step, {"step": step, "loss": last_loss, **record})

        if step > 0 and last_ckpt_step != step:
            last_ckpt, last_ckpt_step = checkpoint() or last_ckpt, step
    finally:
        pbar.close()
        if logger is not None:
            logger.close()
        del batch_iter

    final = ema.model if ema is not None else policy
    if export and info.is_main:
        _export(final, run_dir / "policy")
    if info.distributed:
        dist.barrier()
    return TrainResult(run_dir, step, last_loss, elapsed(), final, last_ckpt)


def _export(policy: nn.Module, path: Path) -> None:
    if not isinstance(policy, Policy):
        warnings.warn(
            f"{type(policy).__name__} is not an equimanip Policy: no export to {str(path)!r}",
            stacklevel=3,
        )
        return
    save_policy(policy, path)
