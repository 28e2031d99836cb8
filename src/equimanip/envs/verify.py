"""Checks behind the benchmark's claims: exact scene symmetry and expert success.

`symmetry_report(task, n, setting)`: for n group elements g drawn as the setting draws them, run
the scripted expert in the canonical scene and in the scene moved by g (same seed), map the moved
trajectory back by g⁻¹ and report the largest object-position and gripper-position deviation
over the whole episode (canonical metres; `relative` = deviation / SCENE_SIZE).

`expert_success_rate(task, setting, seeds)`: fraction of seeds on which the expert succeeds.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ..geometry import Sim3
from . import TASKS, make
from .base import SETTINGS, sample_transform

__all__ = [
    "Rollout",
    "SCENE_SIZE",
    "expert_rollout",
    "expert_success_rate",
    "symmetry_report",
    "trajectory_deviation",
]

SCENE_SIZE = 0.9  # canonical table width (m): the scene size in the sim3 criterion


@dataclass
class Rollout:
    objects: np.ndarray  # (T + 1, k, 3) world object positions (after reset, after each step)
    gripper: np.ndarray  # (T + 1, 3) world TCP positions
    actions: np.ndarray  # (T, 10) world actions
    keyframes: list  # [(step, name)]
    success: bool
    transform: Sim3


def expert_rollout(
    task: str,
    setting: str = "canonical",
    seed: int = 0,
    transform: Sim3 | None = None,
    max_steps: int | None = None,
    noise: float = 0.0,
    perturb: float = 0.0,
) -> Rollout:
    """Run the scripted expert for one episode (state observations only); ``actions`` are the
    expert's (recorded) actions, the executed ones are perturbed when ``perturb`` > 0."""
    env = make(task, setting, seed=seed, transform=transform, obs_mode="state")
    env.reset(seed=seed)
    ex = env.expert(noise=noise, perturb=perturb)
    horizon = env.max_steps if max_steps is None else max_steps
    objs = [env.data.xpos[env._obj_ids].copy()]
    grip = [env.data.xpos[env._grip_id].copy()]
    acts, kfs = [], []
    for t in range(horizon):
        a = ex.act()
        if ex.done:
            break
        env.step(ex.executed_action)
        acts.append(a)
        if ex.keyframe:
            kfs.append((t, ex.keyframe_name))
        objs.append(env.data.xpos[env._obj_ids].copy())
        grip.append(env.data.xpos[env._grip_id].copy())
    return Rollout(
        np.stack(objs),
        np.stack(grip),
        np.array(acts).reshape(-1, 10),
        kfs,
        env.is_success(),
        env.scene_transform,
    )


def trajectory_deviation(ref: Rollout, moved: Rollout) -> dict[str, float]:
    """Largest |g⁻¹·x_moved(t) - x_ref(t)| (canonical m) over time, objects and the gripper."""
    g = moved.transform
    R, t, s = (g.rotation.numpy(), g.translation.numpy(), float(g.scale))
    back = lambda x: ((x - t) @ R) / s  # noqa: E731
    T = min(len(ref.objects), len(moved.objects))
    do = np.abs(back(moved.objects[:T]) - ref.objects[:T]).max() if ref.objects.size else 0.0
    dg = np.abs(back(moved.gripper[:T]) - ref.gripper[:T]).max()
    return {
        "objects": float(do),
        "gripper": float(dg),
        "steps": int(T - 1),
        "same_length": bool(len(ref.objects) == len(moved.objects)),
    }


def symmetry_report(
    task: str, n: int = 10, setting: str = "se3", seed: int = 0, max_steps: int | None = None
) -> dict:
    """Expert trajectory in g·scene vs g·(canonical trajectory) for n elements g of `setting`.

    Returns {"task", "setting", "n", "max_objects", "max_gripper", "relative", "per_g": [...],
    "passed"}; passed uses the benchmark's floor: 1e-6 m for se3, 1e-5 × SCENE_SIZE for sim3.
    """
    if setting not in SETTINGS or setting == "canonical":
        raise ValueError(f"setting must be 'se3' or 'sim3', got {setting!r}")
    if n <= 0:
        raise ValueError(f"n must be > 0, got {n}")
    ref = expert_rollout(task, "canonical", seed, max_steps=max_steps)
    per = []
    for i in range(n):
        g = sample_transform(setting, 1000 + 7919 * i + seed)
        moved = expert_rollout(task, setting, seed, transform=g, max_steps=max_steps)
        dev = trajectory_deviation(ref, moved)
        dev["scale"] = float(g.scale)
        per.append(dev)
    mo = max(d["objects"] for d in per)
    mg = max(d["gripper"] for d in per)
    tol = 1e-6 if setting == "se3" else 1e-5 * SCENE_SIZE
    return {
        "task": task,
        "setting": setting,
        "n": n,
        "max_objects": mo,
        "max_gripper": mg,
        "relative": max(mo, mg) / SCENE_SIZE,
        "per_g": per,
        "passed": bool(max(mo, mg) <= tol and all(d["same_length"] for d in per)),
    }


def expert_success_rate(
    task: str, setting: str = "canonical", seeds: Iterable[int] = range(100), noise: float = 0.0
) -> float:
    """Fraction of `seeds` on which the scripted expert succeeds in `setting`."""
    seeds = list(seeds)
    if not seeds:
        raise ValueError("seeds must be non-empty")
    ok = [expert_rollout(task, setting, s, noise=noise).success for s in seeds]
    return float(np.mean(ok))


def _failed_seeds(task: str, setting: str, seeds: Iterable[int]) -> list[int]:
    return [s for s in seeds if not expert_rollout(task, setting, s).success]


def main(n_elements: int = 10, n_seeds: int = 100) -> int:
    """`make repro-envs`: symmetry (n_elements g per setting) and expert success per task.

    Prints a markdown table; exits non-zero when a task misses a floor (symmetry, or 95%
    expert success in any setting).
    """
    print("| task | se3 max dev (m) | sim3 max dev (m) | expert success canonical / se3 / sim3 |")
    print("|---|---|---|---|")
    ok = True
    for task in TASKS:
        se3 = symmetry_report(task, n_elements, "se3")
        sim3 = symmetry_report(task, n_elements, "sim3")
        rates = [expert_success_rate(task, s, range(n_seeds)) for s in SETTINGS]
        ok &= se3["passed"] and sim3["passed"] and min(rates) >= 0.95
        dev = [max(r["max_objects"], r["max_gripper"]) for r in (se3, sim3)]
        print(
            f"| {task} | {dev[0]:.1e} | {dev[1]:.1e} | "
            + " / ".join(f"{100 * r:.0f}%" for r in rates)
            + " |",
            flush=True,
        )
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
