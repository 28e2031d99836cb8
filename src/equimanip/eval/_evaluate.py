"""The one rollout evaluator: N episodes per (task, setting) on seeds disjoint from training's."""

from __future__ import annotations

import copy
import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from equimanip.policies import ChunkedController, load_policy

from ._errors import EvaluationError
from ._report import write_report
from ._stats import wilson_interval
from ._workers import WorkerFailed, run_in_workers

__all__ = ["EVAL_SEED_OFFSET", "evaluate", "load_for_eval", "read_run_info", "rollout"]

# Demonstrations are collected from seed 0 upwards; evaluation seeds start here, so the two never
# overlap for any realistic number of demonstrations.
EVAL_SEED_OFFSET = 10_000
# With an episode timeout, a worker's start-up (spawn, imports, loading the policy) gets at least
# this long: it can take far longer than one episode on a loaded machine.
WORKER_STARTUP_TIMEOUT_S = 300.0

EnvFactory = Callable[..., Any]


def read_run_info(run: str | os.PathLike) -> dict:
    """The ``data.json`` of a training run directory (``{}`` for a saved policy directory).

    Raises ValueError when ``run`` is neither (no ``policy/config.json``, no ``config.json``),
    or when its data.json is not a JSON object.
    """
    path = Path(run)
    if (path / "policy" / "config.json").is_file():
        data = path / "data.json"
        if not data.is_file():
            return {}
        try:
            info = json.loads(data.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{str(data)!r} is not valid JSON: {err}") from err
        if not isinstance(info, dict):
            raise ValueError(f"{str(data)!r} holds a {type(info).__name__}, not a JSON object")
        return info
    if (path / "config.json").is_file():
        return {}
    raise ValueError(
        f"policy_or_run={str(run)!r} is neither a run directory (with policy/) "
        "nor a saved policy (with config.json)"
    )


def _is_handle(policy_or_run: Any) -> bool:
    """A policy that runs elsewhere (``equimanip.serve.RemotePolicy``): not a module, not a
    path, but ``config``, ``info`` and ``make_controller(seed)``."""
    return not isinstance(policy_or_run, (nn.Module, str, os.PathLike)) and hasattr(
        policy_or_run, "make_controller"
    )


def load_for_eval(policy_or_run: Any) -> tuple[Any, dict]:
    """A policy object, a saved policy directory (``config.json``), or a run directory (its
    ``policy/``) -> (policy in eval mode on CPU, info about the run: ``data.json`` if any).
    A remote policy (``equimanip.serve.RemotePolicy``) is returned as it is, with its
    ``info`` (the served run's data.json settings)."""
    if isinstance(policy_or_run, nn.Module):
        return policy_or_run.eval(), {}
    if _is_handle(policy_or_run):
        return policy_or_run, dict(getattr(policy_or_run, "info", None) or {})
    info = read_run_info(policy_or_run)
    path = Path(policy_or_run)
    if (path / "policy" / "config.json").is_file():
        path = path / "policy"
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
        from ..envs.render import save_gif  # temporary file, then rename

        save_gif(frames, gif)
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
    pol = load_for_eval(policy)[0]  # a path loads here; a remote policy connects on first use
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


def _check_numbers(
    episodes: int,
    workers: int,
    seed_offset: int,
    gifs: int,
    max_steps: int | None,
    n_points: int | None,
    episode_timeout: float | None,
) -> None:
    if episodes < 1:
        raise ValueError(f"evaluate: episodes={episodes} must be >= 1")
    if workers < 1:
        raise ValueError(f"evaluate: workers={workers} must be >= 1")
    if seed_offset < 0:
        raise ValueError(f"evaluate: seed_offset={seed_offset} must be >= 0")
    if gifs < 0:
        raise ValueError(f"evaluate: gifs={gifs} must be >= 0")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"evaluate: max_steps={max_steps} must be >= 1 (or None: the task's)")
    if n_points is not None and n_points < 1:
        raise ValueError(f"evaluate: n_points={n_points} must be >= 1 (or None: the run's)")
    if episode_timeout is not None and not episode_timeout > 0:
        raise ValueError(f"evaluate: episode_timeout={episode_timeout} must be > 0 (or None)")


def _check_task(task: str, own_info: dict, allow_other_task: bool) -> None:
    """Refuse a task other than the one the run's data.json names (``multi``: any task)."""
    trained = own_info.get("task")
    if trained and trained != "multi" and trained != task and not allow_other_task:
        raise ValueError(
            f"evaluate: task={task!r}, but the run was trained on task {trained!r} (its "
            "data.json): evaluate on its own task, or pass allow_other_task=True "
            "(--allow-other-task) to evaluate it on another one"
        )


def _summary(rs: list[dict]) -> dict[str, Any]:
    """One setting's row; a setting with no finished episode (a partial run) has no rate."""
    rs = sorted(rs, key=lambda r: r["seed"])
    n, k = len(rs), sum(r["success"] for r in rs)
    lo, hi = wilson_interval(k, n) if n else (None, None)
    return {
        "episodes": n,
        "successes": k,
        "success_rate": k / n if n else None,
        "ci_low": lo,
        "ci_high": hi,
        "mean_steps": float(np.mean([r["steps"] for r in rs])) if n else None,
        "results": rs,
    }


def evaluate(
    policy_or_run: Any,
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
    allow_other_task: bool = False,
    episode_timeout: float | None = None,
    progress: bool = True,
    gravity_obs: str = "world",
) -> dict[str, Any]:
    """Roll out a policy for ``episodes`` episodes in each setting; success with Wilson 95% CIs.

    policy_or_run: a Policy, a saved policy directory, a training run directory (its EMA
    ``policy/``; the run's ``data.json`` supplies ``task`` and ``n_points`` when not given),
    or a policy behind a server, ``equimanip.serve.RemotePolicy("ws://HOST:PORT")``: the
    episodes run through the server (the served run's data settings stand for data.json;
    each worker opens its own connection; each episode's reset sends its seed, so results
    match local evaluation seed for seed).
    Episode ``i`` of every setting uses env seed ``seed_offset + i`` (demonstrations use seeds
    from 0, so the default offset 10 000 keeps them disjoint; the same scene variation is then
    seen in every setting, under that setting's transform). workers > 1: that many spawned
    processes with one torch thread each. out_dir: write ``results.json``, ``results.md``,
    ``success_rate.png`` (and ``gifs/`` with the first ``gifs`` episodes of each setting).
    run_info: a run's ``data.json`` contents (``task``, ``n_points``, ``table_points``,
    ``gripper_points``) for a policy object, which carries none (the trainer's evaluation).
    make_env(task, setting=, seed=, **kw): environment factory (default ``equimanip.envs.make``;
    must be picklable when workers > 1).

    A run directory whose data.json names another task (not ``multi``) is refused unless
    ``allow_other_task``; the results record ``trained_task`` and ``other_task`` either way
    (``run_info``'s task, the caller's own statement, is recorded, not enforced).

    Failures stop the evaluation within seconds, never hang it: a worker that dies (segfault,
    out-of-memory kill), raises, or spends more than ``episode_timeout`` seconds on one episode
    (more than max(episode_timeout, 300 s) on its start-up) raises ``EvaluationError`` naming
    the episode (task, setting, seed); the episodes that finished are in its ``results``,
    marked ``"partial": True`` and written to ``results.partial.{json,md,png}`` in out_dir (a
    complete earlier ``results.json`` stays). An episode that raises with workers=1 does the
    same. ``episode_timeout`` runs the episodes in worker processes even for workers=1.
    gravity_obs: what the ``gravity`` observation holds (``equimanip.envs.make``): "world"
    (the physical gravity) or "workspace" (the workspace's down axis, as a robot's base frame
    gives it); they differ only in the "tilt" settings.

    Returns ``{"policy", "task", "trained_task", "other_task", "partial", "failure",
    "seed_offset", "settings": {name: {"episodes", "successes", "success_rate", "ci_low",
    "ci_high", "mean_steps", "results": [per episode]}}, ...}``.
    """
    _check_numbers(episodes, workers, seed_offset, gifs, max_steps, n_points, episode_timeout)
    from equimanip.envs.base import GRAVITY_OBS

    if gravity_obs not in GRAVITY_OBS:
        raise ValueError(f"evaluate: gravity_obs={gravity_obs!r} must be one of {GRAVITY_OBS}")
    settings = tuple(settings)
    if not settings:
        raise ValueError("evaluate: settings is empty")
    if isinstance(policy_or_run, nn.Module):
        own_info: dict = {}
    elif _is_handle(policy_or_run):
        own_info = load_for_eval(policy_or_run)[1]
    else:
        own_info = read_run_info(policy_or_run)
    info = {**(run_info or {}), **own_info}
    task = task or info.get("task")
    if not task:
        raise ValueError("evaluate: task is required (the run does not name one)")
    _check_task(task, own_info, allow_other_task)
    if make_env is None:
        from equimanip.envs import SETTINGS, TASKS, invalid_settings

        if task not in TASKS:
            raise ValueError(f"evaluate: task={task!r} is not one of {sorted(TASKS)}")
        bad = invalid_settings(settings)
        if bad:
            raise ValueError(f"evaluate: settings {bad} are not in {SETTINGS} (or 'tilt:DEG')")
    policy, _ = load_for_eval(policy_or_run)
    env_kwargs = env_kwargs_for(policy, info, n_points) if make_env is None else {}
    if make_env is None and gravity_obs != "world":
        env_kwargs["gravity_obs"] = gravity_obs
    out = Path(out_dir) if out_dir is not None else None
    jobs = []
    for s in settings:
        for i in range(episodes):
            name = f"{s.replace(':', '-')}_{seed_offset + i}.gif"  # "tilt:30" -> "tilt-30_…"
            gif = str(out / "gifs" / name) if out and i < gifs else None
            jobs.append((s, seed_offset + i, gif))

    t0 = time.perf_counter()
    per_setting: dict[str, list[dict]] = {s: [] for s in settings}
    failure: dict[str, Any] | None = None
    cause: BaseException | None = None
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc=f"eval {task}", unit="ep")

    def record(setting: str, result: dict) -> None:
        per_setting[setting].append(result)
        if bar is not None:
            bar.update(1)

    in_processes = workers > 1 or episode_timeout is not None
    if not isinstance(policy_or_run, nn.Module):
        source: Any = policy_or_run  # each worker loads it
    elif not in_processes:
        source = policy  # in place, on its device (e.g. the trainer's EMA copy on a GPU)
    else:
        source = copy.deepcopy(policy).cpu()  # pickled to the workers
    init = (source, task, make_env, env_kwargs, max_steps)
    try:
        if not in_processes:
            _init_worker(*init, None)
            try:
                for job in jobs:
                    try:
                        record(*_run_job(job))
                    except Exception as err:
                        failure = _failure(task, job, f"{type(err).__name__}: {err}")
                        cause = err
                        break
            finally:
                _close_envs()
        else:
            try:
                run_in_workers(
                    jobs,
                    _run_job,
                    processes=workers,
                    initializer=_init_worker,
                    initargs=(*init, 1),
                    timeout=episode_timeout,
                    startup_timeout=None
                    if episode_timeout is None
                    else max(episode_timeout, WORKER_STARTUP_TIMEOUT_S),
                    on_result=lambda job, out: record(*out),
                )
            except WorkerFailed as err:
                failure = _failure(task, err.job, err.reason)
                cause = err.__cause__ or err
    finally:
        if bar is not None:
            bar.close()

    results: dict[str, Any] = {
        "policy": getattr(getattr(policy, "config", None), "name", type(policy).__name__),
        "run": None if isinstance(policy_or_run, nn.Module) else str(policy_or_run),
        "task": task,
        "trained_task": info.get("task"),
        "other_task": bool(info.get("task")) and info.get("task") not in (task, "multi"),
        "partial": failure is not None,
        "failure": failure,
        "seed_offset": seed_offset,
        "gravity_obs": gravity_obs,
        "episodes_per_setting": episodes,
        "workers": workers,
        "seconds": time.perf_counter() - t0,
        "settings": {s: _summary(per_setting[s]) for s in settings},
    }
    if out is not None:
        results["files"] = {k: str(v) for k, v in write_report(results, out).items()}
    if failure is not None:
        done = sum(r["episodes"] for r in results["settings"].values())
        where = f"; written to {results['files']['json']}" if out is not None else ""
        at = (
            f"at episode task={task!r}, setting={failure['setting']!r}, seed={failure['seed']}"
            if failure["seed"] is not None
            else f"while a worker was starting up (task={task!r})"
        )
        raise EvaluationError(
            f"evaluation stopped {at}: {failure['reason']}. {done} of {len(jobs)} episodes "
            f"finished (partial results{where})",
            episode=failure,
            results=results,
        ) from cause
    return results


def _failure(task: str, job: tuple[str, int, str | None] | None, reason: str) -> dict[str, Any]:
    setting, seed = (job[0], job[1]) if job is not None else (None, None)  # None: start-up
    return {"task": task, "setting": setting, "seed": seed, "reason": reason}
