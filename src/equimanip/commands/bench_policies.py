"""`equimanip bench policies`: inference latency per action chunk, every policy in one run
(the rows and their timing: ``equimanip.bench.policies``)."""

from __future__ import annotations

import json
from dataclasses import dataclass

import torch

from equimanip.bench.policies import time_policies

from ._common import at_least

__all__ = ["Args", "main"]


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
        at_least(self, 1, "repeats", "n_points", "threads")


def main(args: Args) -> int:
    torch.set_num_threads(args.threads)
    rows = time_policies(args.repeats, args.n_points, args.only)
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
