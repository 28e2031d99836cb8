"""Small pieces the training steps share: batches to the device, non-finite keys, the RNG
snapshot a checkpoint holds, the eager policy check, and the cross-rank reductions."""

from __future__ import annotations

import json
import random
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from ._distributed import DistInfo
from ._sampler import ResumableSampler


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
