"""`equimanip bench ops`: time the equivariant ops side by side, in one run (the rows, their
FLOPs and ratios: ``equimanip.bench.ops``)."""

from __future__ import annotations

import json
from dataclasses import dataclass

from equimanip.bench.ops import format_table, run

from ._common import at_least

__all__ = ["Args", "main"]


@dataclass(kw_only=True)
class Args:
    """Time the SO(2) convolution against e3nn's tensor products, and SH, Wigner-D, kNN, FPS.

    Example: equimanip bench ops --threads 1
    """

    quick: bool = False
    """small sizes (a smoke run of a few seconds)"""
    json: bool = False
    """print the results as one JSON object instead of a table"""
    repeats: int = 5
    """timed repetitions per row (the median is reported)"""
    threads: int = 0
    """torch intra-op threads (0: leave torch's default)"""
    lmax: int = 3
    mmax: int = 2
    channels: int = 32
    points: int = 1024
    """destination points of the convolution (each with k edges)"""
    k: int = 16
    cloud: int = 2048
    """point-cloud size for kNN and FPS (FPS samples cloud // 4)"""
    seed: int = 0

    def __post_init__(self) -> None:
        at_least(self, 1, "repeats", "channels", "points", "k", "cloud")
        at_least(self, 0, "threads", "seed", "lmax")
        if not 0 <= self.mmax <= self.lmax:
            raise ValueError(f"mmax must be in [0, lmax={self.lmax}], got mmax={self.mmax!r}")
        if self.k > self.cloud:
            raise ValueError(f"k must be <= cloud, got k={self.k}, cloud={self.cloud}")
        if self.quick:
            self.channels, self.points, self.k, self.cloud = 8, 64, 8, 256
            self.repeats = min(self.repeats, 3)


def main(args: Args) -> int:
    res = run(args)
    print(json.dumps(res, indent=2) if args.json else format_table(res))
    return 0
