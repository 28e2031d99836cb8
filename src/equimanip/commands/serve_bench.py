"""``python -m equimanip.commands.serve_bench``: latency and throughput of the policy server
against local inference, in one run (see ``equimanip.serve.bench``).

    python -m equimanip.commands.serve_bench           # dp3 "cpu" preset, 1024 points, 8 clients
    python -m equimanip.commands.serve_bench --run runs/dp3 --clients 8 --seconds 20
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from equimanip.serve.bench import bench, markdown

from ._common import at_least, in_range, pick

__all__ = ["Args", "main"]


@dataclass(kw_only=True)
class Args:
    """Time the policy server against local inference (one run, same machine).

    Example: python -m equimanip.commands.serve_bench --clients 8 --seconds 10

    run: a run to serve (default: an untrained --policy at --preset, saved to a temporary
    run); clients: concurrent connections of the last row; seconds: per row; threads: torch
    threads, locally and in the server (default: the server's, half the cores, at most 4);
    n_points: cloud size of the observations; max_batch, batch_window_ms: the batching
    server's settings (its row; max_batch 1 skips it); in_process: serve from a thread of this
    process instead of a subprocess; json: print the rows as JSON.
    """

    run: Path | None = None
    policy: str = "dp3"
    preset: str = "cpu"
    clients: int = 8
    seconds: float = 10.0
    threads: int | None = None
    n_points: int = 1024
    max_batch: int = 8
    batch_window_ms: float = 5.0
    in_process: bool = False
    json: bool = False

    def __post_init__(self) -> None:
        at_least(self, 1, "clients", "n_points")
        at_least(self, 0, "seconds", strict=True)
        at_least(self, 1, "threads", note="or unset: the cores")
        at_least(self, 1, "max_batch", note="1: no batched row")
        in_range(self, "batch_window_ms", 0, 1000)
        if self.preset not in ("tiny", "cpu", "paper"):
            raise ValueError(f"preset={self.preset!r} must be tiny, cpu or paper")


def main(args: Args) -> int:
    names = ("policy", "preset", "clients", "seconds", "threads", "n_points", "max_batch",
             "batch_window_ms", "in_process")  # fmt: skip
    res = bench(args.run, **pick(args, *names))
    print(json.dumps(res, indent=1) if args.json else markdown(res))
    return 0


if __name__ == "__main__":
    import tyro

    raise SystemExit(main(tyro.cli(Args, prog="python -m equimanip.commands.serve_bench")))
