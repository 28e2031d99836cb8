"""Inference latency per action chunk, every policy in one run (`equimanip bench policies`:
`equimanip.commands.bench_policies`).

Policies are built at their CPU and paper presets, fitted on a synthetic store, and timed on
one observation (b = 1) with the median over `--repeats` calls of `predict_action`. All rows
run in the same process on the same machine, so their ratios are comparable; absolute times
belong to the machine they were measured on.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import torch

from ..data import ReplayStore, make_synthetic_episodes
from ..policies import config_class, make_policy

# (label, policy name, preset, scheduler overrides); the label states the sampler, so set it.
# "paper" = the paper's network sizes.
ROWS: list[tuple[str, str, str, dict]] = [
    ("dp3 cpu (DDIM 10)", "dp3", "cpu", {}),
    ("dp3 paper (DDIM 10)", "dp3", "paper", {}),
    ("equibot cpu (DDIM 8)", "equibot", "cpu", {"kind": "ddim", "num_inference_steps": 8}),
    ("equibot cpu (DDPM 100)", "equibot", "cpu", {"kind": "ddpm", "num_inference_steps": 100}),
    ("equibot paper (DDIM 8)", "equibot", "paper", {"kind": "ddim", "num_inference_steps": 8}),
    ("equibot paper (DDPM 100)", "equibot", "paper", {"kind": "ddpm", "num_inference_steps": 100}),
    ("e3flow cpu (Euler 10)", "e3flow", "cpu", {}),
    ("sdp cpu (DDPM 100)", "sdp", "cpu", {}),
    ("sdp cpu (DDIM 10)", "sdp", "cpu", {"kind": "ddim", "num_inference_steps": 10}),
    ("e3flow paper (Euler 10)", "e3flow", "paper", {}),
    ("sdp paper (DDPM 100)", "sdp", "paper", {}),
    ("equact cpu (one keyframe)", "equact", "cpu", {}),
    ("equact paper (one keyframe)", "equact", "paper", {}),
    ("dda3d cpu (Euler 10)", "dda3d", "cpu", {}),
    ("dda3d paper (Euler 10)", "dda3d", "paper", {}),
]


def _store(n_points: int) -> ReplayStore:
    """A synthetic store with every key a family may observe: clouds of ``n_points`` with their
    colours as ``point_rgb``, and the wrist camera."""
    eps, meta = make_synthetic_episodes(2, 24, n_points, rgb=True, wrist_rgb=(84, 84), seed=0)
    for ep in eps:
        ep["point_rgb"] = ep["point_cloud"][..., 3:].copy()
        ep["point_cloud"] = ep["point_cloud"][..., :3].copy()
    return ReplayStore.from_episodes(eps, meta=meta)


def build(name: str, preset: str, scheduler: dict):
    """Policy ``name`` at ``preset`` (a family without a "paper" preset: its defaults, the
    paper's sizes) with ``scheduler`` overrides, in eval mode."""
    cls = config_class(name)
    cfg = cls.preset(preset if preset in cls.preset_names() else "default")
    if scheduler:
        cfg = dataclasses.replace(cfg, scheduler=dataclasses.replace(cfg.scheduler, **scheduler))
    return make_policy(cfg).eval()


def fitted(
    name: str, preset: str, scheduler: dict, n_points: int, stores: dict[int, ReplayStore]
) -> tuple[object, ReplayStore]:
    """:func:`build`'s policy (seed 0) fitted on a synthetic store of at least ``n_points``
    per cloud (more if the policy samples more: EquAct's paper size, 2048), built once per size
    in ``stores``."""
    torch.manual_seed(0)
    policy = build(name, preset, scheduler)
    n = max(n_points, getattr(policy.config, "n_points", 0))
    if n not in stores:
        stores[n] = _store(n)
    policy.fit_normalizer(stores[n])
    return policy, stores[n]


def time_policies(repeats: int = 5, n_points: int = 1024, only: str | None = None) -> list[dict]:
    """One row ``{policy, points, params_M, ms_per_chunk}`` per entry of ``ROWS`` whose label
    contains ``only``: the median over ``repeats`` calls of ``predict_action`` (b = 1, after a
    warm-up) at the torch threads set by the caller; clouds of at least ``n_points``."""
    stores: dict[int, ReplayStore] = {}
    rows = []
    for label, name, preset, sched in ROWS:
        if only and only not in label:
            continue
        policy, store = fitted(name, preset, sched, n_points, stores)
        n = store["point_cloud"].shape[1]
        batch = policy.make_dataset(store).get_batch([0])
        obs = {k: v for k, v in batch.items() if k.startswith("obs/")}
        gen = torch.Generator().manual_seed(0)
        times = []
        with torch.inference_mode():
            policy.predict_action(obs, generator=gen)  # warm-up
            for _ in range(repeats):
                t0 = time.perf_counter()
                policy.predict_action(obs, generator=gen)
                times.append(time.perf_counter() - t0)
        params = sum(p.numel() for p in policy.parameters())
        rows.append(
            {
                "policy": label,
                "points": n,
                "params_M": params / 1e6,
                "ms_per_chunk": 1e3 * statistics.median(times),
            }
        )
    return rows
