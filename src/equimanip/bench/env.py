"""`equimanip bench env`: control steps per second of every task, full observations, one core.

Each task is reset, then stepped with its scripted expert's actions (reset again when an
episode ends); only ``env.step`` + ``expert.act`` are timed, resets are not. The process is
pinned to one CPU (``os.sched_setaffinity``) with torch, BLAS and Mesa's llvmpipe limited to one
thread, so the number is what one core gives. Observations: ``obs_mode="full"`` = agent_pos,
state, instruction, the fused 1024-point cloud (3 ray-cast depth cameras) and the 84x84 wrist
RGB image (EGL). Reference: robosuite's Lift with one RGB-D camera ran 20-24 steps/s on this
machine; the table prints the ratio to 22.

Wall-clock steps/s is the headline; "cpu steps/s" (process CPU time) is printed beside it
because on a shared machine other processes stretch wall time but not this process's CPU time.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass

__all__ = ["Args", "bench_task", "main"]

ROBOSUITE_LIFT_STEPS_PER_S = 22.0  # robosuite Lift, one RGB-D camera, this machine (20-24)
FLOOR_STEPS_PER_S = 200.0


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
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps=}")
        if self.warmup < 0:
            raise ValueError(f"warmup must be >= 0, got {self.warmup=}")
        if self.repeats < 1:
            raise ValueError(f"repeats must be >= 1, got {self.repeats=}")
        if self.n_points < 1:
            raise ValueError(f"n_points must be >= 1, got {self.n_points=}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed=}")
        if self.obs_mode not in ("full", "pc", "rgb", "state"):
            raise ValueError(f"obs_mode must be full | pc | rgb | state, got {self.obs_mode=}")


def _one_core() -> str:
    os.environ["LP_NUM_THREADS"] = "1"  # Mesa llvmpipe render threads (read at GL start)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    import torch

    torch.set_num_threads(1)
    cpu = "all"
    if hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[-1]})
        cpu = str(cpus[-1])
    return cpu


def bench_task(
    task: str,
    *,
    steps: int,
    warmup: int = 20,
    obs_mode: str = "full",
    n_points: int = 1024,
    repeats: int = 1,
    seed: int = 0,
    **kw,
) -> dict:
    """Time ``steps`` expert control steps of one task; returns steps/s (best of repeats)."""
    from ..envs import make

    env = make(task, obs_mode=obs_mode, n_points=n_points, seed=seed, **kw)
    u = env.unwrapped
    state = {"seed": seed}

    def fresh():
        obs, _ = env.reset(seed=state["seed"])
        state["seed"] += 1
        return obs, u.expert()

    obs, expert = fresh()
    episodes = 0

    def run(n: int) -> float:
        nonlocal obs, expert, episodes
        wall = cpu = 0.0
        for _ in range(n):
            t0, c0 = time.perf_counter(), time.process_time()
            a = expert.act(obs)
            obs, _, term, trunc, _ = env.step(a)
            wall += time.perf_counter() - t0
            cpu += time.process_time() - c0
            if term or trunc or expert.done:
                obs, expert = fresh()
                episodes += 1
        return wall, cpu

    run(warmup)
    runs = [run(steps) for _ in range(repeats)]
    wall = min(r[0] for r in runs)
    cpu = min(r[1] for r in runs)
    points = obs.get("point_cloud")
    env.close()
    return {
        "task": task,
        "steps_per_s": steps / wall,
        "ms_per_step": 1e3 * wall / steps,
        "cpu_steps_per_s": steps / max(cpu, 1e-9),
        "points": None if points is None else tuple(points.shape),
        "episodes": episodes,
    }


def main(args: Args) -> int:
    from ..envs import TASKS

    tasks = list(args.tasks) or sorted(TASKS)
    for t in tasks:
        if t not in TASKS:
            raise ValueError(f"tasks: {t!r} is not one of {sorted(TASKS)}")
    cpu = _one_core() if args.one_core else "all"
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
            t,
            steps=args.steps,
            warmup=args.warmup,
            obs_mode=args.obs_mode,
            n_points=args.n_points,
            repeats=args.repeats,
            seed=args.seed,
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
