"""`equimanip bench policies`: inference latency per action chunk, every policy in one run.

Policies are built at their CPU and paper presets, fitted on a synthetic store, and timed on
one observation (b = 1) with the median over `--repeats` calls of `predict_action`. All rows
run in the same process on the same machine, so their ratios are comparable; absolute times
belong to the machine they were measured on.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import time
from dataclasses import dataclass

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
    cls = config_class(name)
    if preset == "cpu":
        cfg = cls.cpu()
    elif name == "equibot":
        from ..policies.equibot import equibot_preset

        cfg = equibot_preset(preset)
    else:  # dp3's, e3flow's and sdp's defaults are the paper's sizes
        cfg = cls()
    if scheduler:
        cfg = dataclasses.replace(cfg, scheduler=dataclasses.replace(cfg.scheduler, **scheduler))
    return make_policy(cfg).eval()


@dataclass(kw_only=True)
class Args:
    """Time predict_action per chunk for each policy preset (one run, same machine).

    Example: equimanip bench policies --only e3flow --threads 1
    """

    repeats: int = 5
    n_points: int = 1024
    """points per cloud (at least what a policy samples: EquAct paper 2048)"""
    threads: int = 1
    only: str | None = None
    """run only rows whose label contains this string"""
    json: bool = False

    def __post_init__(self) -> None:
        for name in ("repeats", "n_points", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {name}={getattr(self, name)}")


def main(args: Args) -> int:
    torch.set_num_threads(args.threads)
    stores: dict[int, ReplayStore] = {}
    rows = []
    for label, name, preset, sched in ROWS:
        if args.only and args.only not in label:
            continue
        torch.manual_seed(0)
        policy = build(name, preset, sched)
        # a policy that samples a fixed number of points (EquAct's paper size: 2048) gets them
        n = max(args.n_points, getattr(policy.config, "n_points", 0))
        if n not in stores:
            stores[n] = _store(n)
        store = stores[n]
        policy.fit_normalizer(store)
        batch = policy.make_dataset(store).get_batch([0])
        obs = {k: v for k, v in batch.items() if k.startswith("obs/")}
        gen = torch.Generator().manual_seed(0)
        times = []
        with torch.inference_mode():
            policy.predict_action(obs, generator=gen)  # warm-up
            for _ in range(args.repeats):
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
    base = next((r["ms_per_chunk"] for r in rows if r["policy"].startswith("dp3 cpu")), None)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"threads={args.threads}, median of {args.repeats}, b=1")
    print(f"{'policy':<28} {'points':>6} {'params (M)':>10} {'ms / chunk':>11} {'vs dp3 cpu':>10}")
    for r in rows:
        ratio = f"{r['ms_per_chunk'] / base:.2f}x" if base else "-"
        print(
            f"{r['policy']:<28} {r['points']:>6} {r['params_M']:>10.2f} "
            f"{r['ms_per_chunk']:>11.1f} {ratio:>10}"
        )
    return 0
