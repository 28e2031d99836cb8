"""Training and inference of every family's paper-size network on one device (a GPU check).

For each family: a synthetic store with every key a family may observe (clouds of at least
the network's ``n_points``), the policy fitted on it on the CPU and moved to the device, then
``steps`` AdamW steps at ``batch_size`` (steps/s over the steps after the first, which pays for
kernel selection and allocation), the peak memory the device allocated, and ``predict_action``
at b = 1 (the median of ``repeats`` calls after a warm-up). Nothing assumes a CPU: batches are
moved to the device and results read back once per measurement.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Mapping

import torch
from torch import Tensor

from .policies import fitted

__all__ = ["FAMILIES", "device_rows"]

# (label, policy name): every registered family, at the preset the caller names
FAMILIES = (
    ("dp", "dp"),
    ("dp3", "dp3"),
    ("equibot", "equibot"),
    ("e3flow", "e3flow"),
    ("sdp", "sdp"),
    ("equact", "equact"),
    ("dda3d", "dda3d"),
)


def _to(batch: Mapping[str, Tensor], device: torch.device) -> dict[str, Tensor]:
    return {k: v.to(device) if isinstance(v, Tensor) else v for k, v in batch.items()}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def device_rows(
    device: str = "cuda",
    preset: str = "paper",
    steps: int = 200,
    batch_size: int = 8,
    repeats: int = 10,
    only: str | None = None,
) -> list[dict]:
    """One row ``{policy, preset, params_M, steps_per_s, peak_mem_GB, ms_per_predict}`` per
    family whose label contains ``only`` (``peak_mem_GB`` is None off CUDA)."""
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={device!r}: torch sees no CUDA device here")
    if steps < 2 or batch_size < 1 or repeats < 1:
        raise ValueError(f"{steps=} must be >= 2, {batch_size=} and {repeats=} >= 1")
    rows, stores = [], {}
    for label, name in FAMILIES:
        if only and only not in label:
            continue
        policy, store = fitted(name, preset, {}, 1024, stores)
        dataset = policy.make_dataset(store)
        policy = policy.to(dev).train()
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
        gen = torch.Generator().manual_seed(0)
        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)
        for step in range(steps):
            items = torch.randint(len(dataset), (batch_size,), generator=gen).tolist()
            batch = _to(dataset.get_batch(items), dev)
            if step == 1:
                _sync(dev)
                t0 = time.perf_counter()
            loss, _ = policy.compute_loss(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        _sync(dev)
        steps_per_s = (steps - 1) / (time.perf_counter() - t0)
        peak = torch.cuda.max_memory_allocated(dev) / 2**30 if dev.type == "cuda" else None
        policy.eval()
        obs = {k: v for k, v in _to(dataset.get_batch([0]), dev).items() if k.startswith("obs/")}
        times = []
        with torch.inference_mode():
            policy.predict_action(obs, generator=torch.Generator(dev).manual_seed(0))
            for _ in range(repeats):
                _sync(dev)
                t = time.perf_counter()
                policy.predict_action(obs, generator=torch.Generator(dev).manual_seed(0))
                _sync(dev)
                times.append(time.perf_counter() - t)
        rows.append(
            {
                "policy": label,
                "preset": preset,
                "params_M": sum(p.numel() for p in policy.parameters()) / 1e6,
                "steps_per_s": steps_per_s,
                "peak_mem_GB": peak,
                "ms_per_predict": 1e3 * statistics.median(times),
                "final_loss": float(loss.detach()),
            }
        )
    return rows
