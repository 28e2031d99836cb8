"""`equimanip bench device`: every family's paper-size network trained and run on one device
(steps/s, peak memory, predict_action latency; ``equimanip.bench.device``)."""

from __future__ import annotations

import json
from dataclasses import dataclass

from equimanip.bench.device import device_rows

from ._common import at_least

__all__ = ["Args", "main"]


@dataclass(kw_only=True)
class Args:
    """Train each family a few hundred steps on a device and time its inference.

    Example: equimanip bench device --device cuda --steps 300 (make gpu-check)
    """

    device: str = "cuda"
    preset: str = "paper"
    steps: int = 200
    batch_size: int = 8
    repeats: int = 10
    only: str | None = None
    """run only families whose name contains this string"""
    json: bool = False

    def __post_init__(self) -> None:
        at_least(self, 2, "steps", note="the first is not timed")
        at_least(self, 1, "batch_size", "repeats")


def main(args: Args) -> int:
    rows = device_rows(
        args.device, args.preset, args.steps, args.batch_size, args.repeats, args.only
    )
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(
        f"device={args.device}, preset={args.preset}, batch {args.batch_size}, {args.steps} steps"
    )
    print(f"{'policy':<9} {'params (M)':>10} {'steps/s':>8} {'peak GB':>8} {'ms / predict':>12}")
    for r in rows:
        peak = "-" if r["peak_mem_GB"] is None else f"{r['peak_mem_GB']:.2f}"
        print(
            f"{r['policy']:<9} {r['params_M']:>10.2f} {r['steps_per_s']:>8.2f} {peak:>8} "
            f"{r['ms_per_predict']:>12.1f}"
        )
    return 0
