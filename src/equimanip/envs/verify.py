"""Checks behind the benchmark's claims: exact scene symmetry and expert success.

`symmetry_report(task, n, setting)`: for n group elements g drawn as the setting draws them, run
the scripted expert in the canonical scene and in the scene moved by g (same seed), map the moved
trajectory back by g⁻¹ and report the largest object-position and gripper-position deviation
over the whole episode (canonical metres; `relative` = deviation / SCENE_SIZE).

`expert_success_rate(task, setting, seeds)`: fraction of seeds on which the expert succeeds.

`at_rest_motion(task, setting, seed)`: in a setting whose gravity does not turn with the scene
("tilt"), how far each object moved between its placement and the first observation, and how far
that first observation is from g·(the canonical first observation), both in canonical metres.
`tilt_table(...)` runs both over tilt angles, `symmetry_table(...)` the symmetry and success of
every task (`python -m equimanip.commands.verify [tilt]`).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from ..geometry import Sim3
from . import TASKS, make
from .base import SETTINGS, parse_setting, sample_transform

__all__ = [
    "Rollout",
    "SCENE_SIZE",
    "at_rest_motion",
    "expert_rollout",
    "expert_success_rate",
    "symmetry_report",
    "symmetry_table",
    "tilt_table",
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
    if setting not in ("se3", "sim3"):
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


def at_rest_motion(task: str, setting: str, seed: int) -> dict[str, float]:
    """Object motion at reset in ``setting`` (canonical metres, largest over the objects).

    ``settle``: |x(first observation) − x(placement)| in the setting's own scene, mapped back by
    g⁻¹ (the 1 mm drop onto the support, plus any sliding the tilt starts);
    ``vs_canonical``: |g⁻¹·x(first observation) − x_canonical(first observation)| for the same
    seed: how far the setting's first observation is from g·(the canonical one). Zero to solver
    precision in se3 / sim3, where gravity turns with the scene.
    """
    parse_setting(setting)

    def first_and_placed(name: str):
        env = make(task, name, seed=seed, obs_mode="state")
        env.reset(seed=seed)
        g = env.transform
        placed = mujoco.MjData(env.model)  # qpos0: the bodies where the scene put them
        mujoco.mj_forward(env.model, placed)
        ids = env._obj_ids
        return g.inv_point(env.data.xpos[ids]), g.inv_point(placed.xpos[ids])

    first, placed = first_and_placed(setting)
    first_c, _ = first_and_placed("canonical")
    dist = lambda a, b: float(np.linalg.norm(a - b, axis=-1).max()) if len(a) else 0.0  # noqa: E731
    return {"settle": dist(first, placed), "vs_canonical": dist(first, first_c)}


def tilt_table(
    tasks: Sequence[str] = tuple(TASKS),
    degrees: Sequence[float] = (0.0, 15.0, 30.0, 45.0),
    seeds: Iterable[int] = range(100),
    echo: bool = True,
) -> list[dict]:
    """Expert success and at-rest motion per task and fixed tilt ("tilt:DEG"), one row each:
    {"task", "deg", "success", "n", "settle_median", "settle_max", "vs_canonical_median",
    "vs_canonical_max"} (metres). Prints a markdown table as it goes when ``echo``."""
    seeds = list(seeds)
    if not seeds:
        raise ValueError("seeds must be non-empty")
    rows = []
    if echo:
        print(
            "| task | tilt | expert success | settle median / max (mm) | "
            "first obs vs g·canonical median / max (mm) |"
        )
        print("|---|---|---|---|---|")
    for task in tasks:
        for deg in degrees:
            setting = f"tilt:{deg:g}"
            ok = [expert_rollout(task, setting, s).success for s in seeds]
            motion = [at_rest_motion(task, setting, s) for s in seeds]
            settle = np.array([m["settle"] for m in motion])
            vs = np.array([m["vs_canonical"] for m in motion])
            row = {
                "task": task,
                "deg": float(deg),
                "success": float(np.mean(ok)),
                "n": len(seeds),
                "settle_median": float(np.median(settle)),
                "settle_max": float(settle.max()),
                "vs_canonical_median": float(np.median(vs)),
                "vs_canonical_max": float(vs.max()),
            }
            rows.append(row)
            if echo:
                print(
                    f"| {task} | {deg:g}° | {100 * row['success']:.0f}% | "
                    f"{1e3 * row['settle_median']:.2f} / {1e3 * row['settle_max']:.2f} | "
                    f"{1e3 * row['vs_canonical_median']:.3f} / "
                    f"{1e3 * row['vs_canonical_max']:.3f} |",
                    flush=True,
                )
    return rows


def symmetry_table(n_elements: int = 10, n_seeds: int = 100) -> bool:
    """`make repro-envs`: symmetry (n_elements g per setting) and expert success per task.

    Prints a markdown table as it goes; returns False when a task misses a floor (symmetry, or
    95% expert success in any setting).
    """
    print(
        "| task | se3 max dev (m) | sim3 max dev (m) | expert success "
        + " / ".join(SETTINGS)
        + " |"
    )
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
    return ok
