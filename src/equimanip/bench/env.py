"""Control steps per second of every task, full observations, one core (`equimanip bench env`:
`equimanip.commands.bench_env`).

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
import time

__all__ = ["FLOOR_STEPS_PER_S", "ROBOSUITE_LIFT_STEPS_PER_S", "bench_task", "one_core"]

ROBOSUITE_LIFT_STEPS_PER_S = 22.0  # robosuite Lift, one RGB-D camera, this machine (20-24)
FLOOR_STEPS_PER_S = 200.0


def one_core() -> str:
    """Pin this process to one CPU with one thread (torch, BLAS, numba, llvmpipe); the CPU."""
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
