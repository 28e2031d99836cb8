"""The one rollout evaluator: N episodes per (task, setting) on seeds disjoint from training's."""

from __future__ import annotations

import copy
import json
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from equimanip.policies import ChunkedController, load_policy

from ._report import write_report
from ._stats import wilson_interval

__all__ = ["EVAL_SEED_OFFSET", "load_for_eval", "evaluate", "rollout"]

# Demonstrations are collected from seed 0 upwards; evaluation seeds start here, so the two never
# overlap for any realistic number of demonstrations.
EVAL_SEED_OFFSET = 10_000

EnvFactory = Callable[..., Any]


def load_for_eval(policy_or_run: nn.Module | str | os.PathLike) -> tuple[nn.Module, dict]:
    """A policy object, a saved policy directory (``config.json``), or a run directory (its
    ``policy/``) -> (policy in eval mode on CPU, info about the run: ``data.json`` if any)."""
    if isinstance(policy_or_run, nn.Module):
        return policy_or_run.eval(), {}
    path = Path(policy_or_run)
    info: dict = {}
    if (path / "policy" / "config.json").is_file():
        if (path / "data.json").is_file():
            info = json.loads((path / "data.json").read_text())
        path = path / "policy"
    elif not (path / "config.json").is_file():
        raise ValueError(
            f"policy_or_run={str(policy_or_run)!r} is neither a run directory (with policy/) "
            "nor a saved policy (with config.json)"
        )
    return load_policy(path), info


def _obs_mode(policy: nn.Module) -> str:
    keys = set(getattr(policy.config, "obs_keys", ()))
    pc, rgb = "point_cloud" in keys, "wrist_rgb" in keys
    return "full" if pc and rgb else "pc" if pc else "rgb" if rgb else "state"


def env_kwargs_for(policy: nn.Module, info: dict, n_points: int | None = None) -> dict[str, Any]:
    """``make(task, setting, **kwargs)`` keywords that observe what ``policy`` was trained on:
    its obs mode (``point_rgb`` when it observes the points' colours), and the run's
    ``n_points`` / ``table_points`` / ``gripper_points`` (``info`` from load_for_eval)."""
    return {
        "obs_mode": _obs_mode(policy),
        "n_points": int(n_points or info.get("n_points") or 1024),
        "table_points": bool(info.get("table_points", True)),  # as in training
        "gripper_points": bool(info.get("gripper_points", True)),
        "point_rgb": "point_rgb" in set(getattr(policy.config, "obs_keys", ())),
    }


def controller_for(policy: nn.Module, seed: int):
    """The rollout controller of ``policy``, its sampling noise seeded by ``seed``."""
    if hasattr(policy, "make_controller"):  # families with their own rollout logic
        return policy.make_controller(seed=seed)
    device = next(iter(policy.buffers()), torch.empty(0)).device
    gen = torch.Generator(device).manual_seed(seed)
    return ChunkedController(policy, generator=gen)


def _frame(env: Any, obs: dict) -> np.ndarray | None:
    try:
        return np.asarray(env.unwrapped.render(), dtype=np.uint8)
    except Exception:  # no GL: fall back to the wrist camera when observed
        rgb = obs.get("wrist_rgb") if isinstance(obs, dict) else None
        return None if rgb is None else np.asarray(rgb, dtype=np.uint8)


def _write_gif(frames: list[np.ndarray], path: Path, fps: int = 10) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)


def rollout(
    policy: nn.Module, env: Any, seed: int, *, max_steps: int | None = None, gif: Path | None = None
) -> dict[str, Any]:
    """One episode from ``env.reset(seed=seed)``: ``{seed, success, steps, seconds}``.

    The episode ends at success (``terminated``), at the env's time limit (``truncated``) or
    after ``max_steps``. Sampling noise is seeded by ``seed``, so a result does not depend on
    which worker ran it. ``gif``: write the episode's frames there.
    """
    t0 = time.perf_counter()
    ctrl = controller_for(policy, seed)
    obs, _ = env.reset(seed=seed)
    ctrl.reset()
    frames = [f] if gif is not None and (f := _frame(env, obs)) is not None else []
    steps, success, info = 0, False, {}
    while True:
        action = ctrl.act(obs)
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        if gif is not None and (f := _frame(env, obs)) is not None:
            frames.append(f)
        if terminated or truncated or (max_steps is not None and steps >= max_steps):
            break
    u = env.unwrapped
    success = bool(u.is_success()) if hasattr(u, "is_success") else bool(info.get("success"))
    if frames and gif is not None:
        _write_gif(frames, gif)
    return {"seed": seed, "success": success, "steps": steps, "seconds": time.perf_counter() - t0}


# ---------------------------------------------------------------- worker state (one per process)
_STATE: dict[str, Any] = {}


def _init_worker(
    policy: Any,
    task: str,
    make_env: EnvFactory | None,
    env_kwargs: dict,
    max_steps: int | None,
    threads: int | None,
) -> None:
    if threads is not None:
        torch.set_num_threads(threads)
    if make_env is None:
        from equimanip.envs import make as make_env
    pol = load_for_eval(policy)[0] if not isinstance(policy, nn.Module) else policy.eval()
    _STATE.clear()
    _STATE.update(
        policy=pol,
        task=task,
        make_env=make_env,
        env_kwargs=env_kwargs,
        max_steps=max_steps,
        envs={},
    )


def _run_job(job: tuple[str, int, str | None]) -> tuple[str, dict[str, Any]]:
    setting, seed, gif = job
    envs = _STATE["envs"]
    if setting not in envs:
        envs[setting] = _STATE["make_env"](
            _STATE["task"], setting=setting, seed=seed, **_STATE["env_kwargs"]
        )
    res = rollout(
        _STATE["policy"],
        envs[setting],
        seed,
        max_steps=_STATE["max_steps"],
        gif=Path(gif) if gif else None,
    )
    return setting, res


def _close_envs() -> None:
    for env in _STATE.get("envs", {}).values():
        close = getattr(env, "close", None)
        if close is not None:
            close()
    _STATE.clear()


def evaluate(
    policy_or_run: nn.Module | str | os.PathLike,
    task: str | None = None,
    settings: Sequence[str] = ("canonical",),
    episodes: int = 20,
    *,
    seed_offset: int = EVAL_SEED_OFFSET,
    workers: int = 1,
    out_dir: str | os.PathLike | None = None,
    gifs: int = 0,
    max_steps: int | None = None,
    n_points: int | None = None,
    run_info: dict | None = None,
    make_env: EnvFactory | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Roll out a policy for ``episodes`` episodes in each setting; success with Wilson 95% CIs.

    policy_or_run: a Policy, a saved policy directory, or a training run directory (its EMA
    ``policy/``; the run's ``data.json`` supplies ``task`` and ``n_points`` when not given).
    Episode ``i`` of every setting uses env seed ``seed_offset + i`` (demonstrations use seeds
    from 0, so the default offset 10 000 keeps them disjoint; the same scene variation is then
    seen in every setting, under that setting's transform). workers > 1: a spawn pool of that
    many processes with one torch thread each. out_dir: write ``results.json``, ``results.md``,
    ``success_rate.png`` (and ``gifs/`` with the first ``gifs`` episodes of each setting).
    run_info: a run's ``data.json`` contents (``task``, ``n_points``, ``table_points``,
    ``gripper_points``) for a policy object, which carries none (the trainer's evaluation).
    make_env(task, setting=, seed=, **kw): environment factory (default ``equimanip.envs.make``;
    must be picklable when workers > 1).

    Returns ``{"policy", "task", "seed_offset", "settings": {name: {"episodes", "successes",
    "success_rate", "ci_low", "ci_high", "mean_steps", "results": [per episode]}}, ...}``.
    """
    policy, info = load_for_eval(policy_or_run)
    info = {**(run_info or {}), **info}
    task = task or info.get("task")
    if not task:
        raise ValueError("evaluate: task is required (the run does not name one)")
    settings = tuple(settings)
    if not settings:
        raise ValueError("evaluate: settings is empty")
    if episodes < 1:
        raise ValueError(f"evaluate: episodes={episodes} must be >= 1")
    if workers < 1:
        raise ValueError(f"evaluate: workers={workers} must be >= 1")
    if seed_offset < 0:
        raise ValueError(f"evaluate: seed_offset={seed_offset} must be >= 0")
    if make_env is None:
        from equimanip.envs import SETTINGS, TASKS

        if task not in TASKS:
            raise ValueError(f"evaluate: task={task!r} is not one of {sorted(TASKS)}")
        bad = [s for s in settings if s not in SETTINGS]
        if bad:
            raise ValueError(f"evaluate: settings {bad} are not in {SETTINGS}")
    env_kwargs = env_kwargs_for(policy, info, n_points) if make_env is None else {}
    out = Path(out_dir) if out_dir is not None else None
    jobs = []
    for s in settings:
        for i in range(episodes):
            gif = str(out / "gifs" / f"{s}_{seed_offset + i}.gif") if out and i < gifs else None
            jobs.append((s, seed_offset + i, gif))

    t0 = time.perf_counter()
    per_setting: dict[str, list[dict]] = {s: [] for s in settings}
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc=f"eval {task}", unit="ep")
    if not isinstance(policy_or_run, nn.Module):
        source: Any = policy_or_run  # each worker loads it
    elif workers == 1:
        source = policy  # in place, on its device (e.g. the trainer's EMA copy on a GPU)
    else:
        source = copy.deepcopy(policy).cpu()  # pickled to the workers
    init = (source, task, make_env, env_kwargs, max_steps)
    try:
        if workers == 1:
            _init_worker(*init, None)
            for job in jobs:
                s, r = _run_job(job)
                per_setting[s].append(r)
                if bar is not None:
                    bar.update(1)
            _close_envs()
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(
                min(workers, len(jobs)), initializer=_init_worker, initargs=(*init, 1)
            ) as pool:
                for s, r in pool.imap_unordered(_run_job, jobs):
                    per_setting[s].append(r)
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()

    results: dict[str, Any] = {
        "policy": getattr(getattr(policy, "config", None), "name", type(policy).__name__),
        "run": None if isinstance(policy_or_run, nn.Module) else str(policy_or_run),
        "task": task,
        "seed_offset": seed_offset,
        "episodes_per_setting": episodes,
        "workers": workers,
        "seconds": time.perf_counter() - t0,
        "settings": {},
    }
    for s in settings:
        rs = sorted(per_setting[s], key=lambda r: r["seed"])
        k = sum(r["success"] for r in rs)
        lo, hi = wilson_interval(k, len(rs))
        results["settings"][s] = {
            "episodes": len(rs),
            "successes": k,
            "success_rate": k / len(rs),
            "ci_low": lo,
            "ci_high": hi,
            "mean_steps": float(np.mean([r["steps"] for r in rs])),
            "results": rs,
        }
    if out is not None:
        results["files"] = {k: str(v) for k, v in write_report(results, out).items()}
    return results
