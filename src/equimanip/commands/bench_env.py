"""`equimanip bench env`: control steps per second of every task, full observations, one core
(the timing: ``equimanip.bench.env``)."""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

from equimanip.bench.env import (
    FLOOR_STEPS_PER_S,
    ROBOSUITE_LIFT_STEPS_PER_S,
    bench_task,
    one_core,
)

from ._common import at_least, pick

__all__ = ["Args", "main"]


@dataclass(kw_only=True)
class Args:
    """Control steps per second of the benchmark tasks (full observations, one core).

    Example: equimanip bench env --tasks pick_place open_drawer
    """

    tasks: tuple[str, ...] = ()  # task names (empty: every task in TASKS)
    steps: int = 300  # timed control steps per task and repeat
    warmup: int = 20  # untimed steps first (numba / GL start-up)
    obs_mode: str = "full"  # full | pc | rgb | state
    n_points: int = 1024  # point-cloud size
    one_core: bool = True  # pin to one CPU, one thread (torch, BLAS, llvmpipe)
    repeats: int = 3  # timed runs per task; the best is reported (load only slows a run)
    check: bool = False  # exit 1 when a task is below 200 steps/s
    seed: int = 0  # first episode seed

    def __post_init__(self) -> None:
        at_least(self, 1, "steps", "repeats", "n_points")
        at_least(self, 0, "warmup", "seed")
        if self.obs_mode not in ("full", "pc", "rgb", "state"):
            raise ValueError(f"obs_mode must be full | pc | rgb | state, got {self.obs_mode=}")


def main(args: Args) -> int:
    from equimanip.envs import TASKS

    tasks = list(args.tasks) or sorted(TASKS)
    for t in tasks:
        if t not in TASKS:
            raise ValueError(f"tasks: {t!r} is not one of {sorted(TASKS)}")
    cpu = one_core() if args.one_core else "all"
    print(
        f"equimanip bench env: obs_mode={args.obs_mode}, n_points={args.n_points}, "
        f"{args.steps} steps x best of {args.repeats}, cpu={cpu}, "
        f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}"
    )
    head = (
        f"{'task':<16}{'steps/s':>10}{'ms/step':>10}{'cpu steps/s':>13}"
        f"{'vs robosuite Lift (22/s)':>27}  floor"
    )
    print(head)
    print("-" * len(head))
    rows, ok = [], True
    for t in tasks:
        r = bench_task(
            t, **pick(args, "steps", "warmup", "obs_mode", "n_points", "repeats", "seed")
        )
        passed = r["steps_per_s"] >= FLOOR_STEPS_PER_S
        ok &= passed
        rows.append(r)
        print(
            f"{t:<16}{r['steps_per_s']:>10.1f}{r['ms_per_step']:>10.2f}"
            f"{r['cpu_steps_per_s']:>13.1f}"
            f"{r['steps_per_s'] / ROBOSUITE_LIFT_STEPS_PER_S:>26.1f}x  "
            f"{'ok' if passed else 'BELOW 200'}"
        )
        sys.stdout.flush()
    slowest = min(r["steps_per_s"] for r in rows)
    print(
        f"slowest: {slowest:.1f} steps/s = {slowest / ROBOSUITE_LIFT_STEPS_PER_S:.1f}x "
        f"robosuite Lift with one RGB-D camera (20-24 steps/s on this machine)"
    )
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    ncpu = os.cpu_count() or 1
    if load > 0.5 * ncpu:
        print(
            f"note: load average {load:.1f} on {ncpu} CPUs while measuring: other processes "
            "shared this core, so wall-clock steps/s is stretched; cpu steps/s (this "
            "process's CPU time) is closer to what an idle core gives"
        )
    return 1 if (args.check and not ok) else 0
