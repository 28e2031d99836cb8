"""Scripted-expert demonstrations -> a diffusion_policy-layout zarr store (`equimanip collect`,
whose arguments and environment checks are ``equimanip.commands.collect``).

For each attempt (episode seed = ``seed``, ``seed + 1``, ...) the task is reset with that seed,
the task's scripted expert is rolled out, and the episode is kept only if the task's success
detector fired; failed episodes are never written. Attempts stop after ``episodes`` successes or
``ceil(episodes * max_attempts_factor)`` attempts.

Store written (see equimanip.data.store; zarr_format=2; world frame, metres):

    data/point_cloud (T, N, 3) float32       fused depth-camera cloud (FPS, N = n_points)
    data/point_rgb   (T, N, 3) float32       each point's colour in [0, 1]; only with point_rgb
    data/agent_pos   (T, 13) float32         TCP position + rotation row-major + opening
    data/action      (T, 10) float32         target position + [R[:,0], R[:,1]] + finger cmd
    data/wrist_rgb   (T, 84, 84, 3) uint8    only with wrist_rgb=True
    data/state       (T, 7k) float32         object positions + quaternions (wxyz)
    meta/episode_ends (E,) int64, meta/instructions (E,) str,
    meta/keyframes   (K,) int64 global step indices t whose action a_t reaches an expert
                     waypoint (grasp, lift, pre-insert, ...); a keyframe policy at step s
                     targets a_k, k the first keyframe >= s
    meta/attrs.json  task, setting, per-episode seeds / tasks / settings / scene transforms
                     (4x4), keyframe names, n_points, noise, equimanip version

Step t holds the observation before action t.

Each successful episode is written as soon as it ends (the first creates the store atomically,
each later one is appended in place, see ``equimanip.data.store.append_episodes``): a collect
killed at any moment leaves a valid store holding every episode it had completed, never a part
of one. ``--resume`` continues such a store: the same data settings (refused, naming the field,
if one differs), the next seed after its last episode, until it holds ``episodes`` episodes.
``--append`` adds ``episodes`` more episodes to a store (other settings or tasks allowed; seeds
already in it are skipped). Without either, an existing non-empty ``--out`` is refused.
"""

from __future__ import annotations

import math
import numbers
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["RECORDED_OBS_KEYS", "CollectConfig", "collect", "collect_episode"]


@dataclass(kw_only=True)
class CollectConfig:
    """What a collect writes and how: the settings of ``collect`` (``equimanip collect``'s
    arguments); the environment's own limits are the caller's to check."""

    task: str  # task name (see equimanip.envs.TASKS)
    setting: str = "canonical"  # canonical | se3 | sim3 | tilt | tilt:DEG
    episodes: int = 10  # successful episodes to keep (with resume: the store's total)
    out: Path = Path("demos.zarr")  # store path (*.zarr)
    seed: int = 0  # first episode seed (then seed+1, ...)
    append: bool = False  # add to an existing store (seeds already in it are skipped)
    resume: bool = False  # continue an interrupted collect into out (same settings, next seed)
    noise: float = 0.0  # expert waypoint noise (canonical metres)
    # DART: std (canonical metres) of a smooth offset on the executed action during the expert's
    # free-space approach; the stored action stays the expert's (it steers back to its path)
    perturb: float = 0.0
    # std (canonical m) of the gripper's horizontal start offset (0: the fixed start above the
    # table centre, as every evaluation starts): the start no longer tells where the target is
    start_noise: float = 0.0
    max_attempts_factor: float = 2.0  # give up after ceil(episodes * factor) attempts
    n_points: int = 1024  # point-cloud size
    table_points: bool = True  # False: crop the cloud above the table (objects + gripper only)
    gripper_points: bool = True  # False: drop the gripper's own points from the cloud
    point_rgb: bool = False  # also store each cloud point's colour (data/point_rgb)
    wrist_rgb: bool = True  # also store the 84x84 wrist image (needs GL: MUJOCO_GL=egl)
    # False: leave out data/state (object poses, 7 per object: its width differs between tasks,
    # so a store of several tasks, built by --append, is collected without it)
    state: bool = True
    progress: bool = True  # show a progress bar

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        for field, lo, hi in _INT_RANGES:  # then plain Python numbers: they go into JSON attrs
            _check_int(field, getattr(self, field), lo, hi)
            setattr(self, field, int(getattr(self, field)))
        for field, lo, hi in _FLOAT_RANGES:
            _check_float(field, getattr(self, field), lo, hi)
            setattr(self, field, float(getattr(self, field)))
        if self.append and self.resume:
            raise ValueError(
                "append=True and resume=True: pass one (--resume continues an interrupted "
                "collect with its settings, --append adds episodes to a store)"
            )


# (field, lowest, highest) of each numeric argument; limits of the simulator (n_points,
# start_noise) are checked in main against the environment's own constants
_MAX_SEED = 2**31 - 1
_INT_RANGES = (("episodes", 1, 1_000_000), ("seed", 0, _MAX_SEED), ("n_points", 1, None))
_FLOAT_RANGES = (
    ("noise", 0.0, 1.0),  # canonical metres: a std over 1 m exceeds the 0.9 m workspace
    ("perturb", 0.0, 1.0),
    ("start_noise", 0.0, None),
    ("max_attempts_factor", 1.0, 1000.0),
)


def _check_int(field: str, value, lo: int, hi: int | None) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{field} must be an integer, got {field}={value!r}")
    if value < lo or (hi is not None and value > hi):
        bound = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise ValueError(f"{field} must be {bound}, got {field}={value!r}")


def _check_float(field: str, value, lo: float, hi: float | None) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{field} must be a number, got {field}={value!r}")
    if not math.isfinite(value) or value < lo or (hi is not None and value > hi):
        bound = f"finite and >= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise ValueError(f"{field} must be {bound}, got {field}={value!r}")


_PER_EPISODE = ("seeds", "tasks", "settings", "scene_transforms", "keyframe_names")


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("equimanip")
    except Exception:  # not installed (running from a source tree)
        return "unknown"


# the observation keys an episode records (those the env returns), besides "action"
RECORDED_OBS_KEYS = ("point_cloud", "point_rgb", "agent_pos", "gravity", "wrist_rgb", "state")


def collect_episode(
    env, seed: int, *, noise: float = 0.0, perturb: float = 0.0
) -> tuple[dict, dict] | None:
    """Roll out the expert once from ``env.reset(seed=seed)`` (``noise``, ``perturb``: see
    WaypointExpert; the stored action is the expert's, the executed one may be perturbed).

    Returns ``(arrays, info)`` for a successful episode — arrays ``{key: (T, ...)}`` with step t
    holding the observation before action t; info with ``instruction``, ``keyframes`` (local
    step indices), ``keyframe_names``, ``transform`` (4x4) — or ``None`` if it failed.
    """
    u = env.unwrapped
    obs, _ = env.reset(seed=seed)
    expert = u.expert(noise=noise, perturb=perturb, seed=seed)
    keys = [k for k in RECORDED_OBS_KEYS if k in obs]
    rec: dict[str, list] = {k: [] for k in (*keys, "action")}
    keyframes, names = [], []
    t = 0
    while True:
        action = np.asarray(expert.act(obs), dtype=np.float64)
        for k in keys:
            rec[k].append(np.asarray(obs[k]))
        rec["action"].append(action)
        if expert.keyframe:
            keyframes.append(t)
            names.append(str(expert.keyframe_name))
        obs, _, terminated, truncated, _ = env.step(expert.executed_action)
        t += 1
        if terminated or truncated or expert.done:
            break
    if not u.is_success():
        return None
    arrays = {k: np.stack(v) for k, v in rec.items()}
    for k in ("point_cloud", "point_rgb", "agent_pos", "gravity", "action", "state"):
        if k in arrays:
            arrays[k] = arrays[k].astype(np.float32)
    if "wrist_rgb" in arrays:
        arrays["wrist_rgb"] = arrays["wrist_rgb"].astype(np.uint8)
    info = {
        "instruction": str(u.instruction),
        "keyframes": np.asarray(keyframes, np.int64),
        "keyframe_names": names,
        "transform": u.scene_transform.as_matrix().double().numpy().tolist(),
    }
    return arrays, info


# the settings that make the collected data what it is; a resumed collect must match them all
_DATA_SETTINGS = (
    "task",
    "setting",
    "seed",
    "noise",
    "perturb",
    "start_noise",
    "n_points",
    "table_points",
    "gripper_points",
    "point_rgb",
    "wrist_rgb",
    "state",
)


def _check_append_matches(old, args: CollectConfig, mode: str = "append") -> None:
    """Refuse (before collecting anything) to add episodes whose layout would differ from
    the store's: cloud size, table points, wrist images, or keys from an older collector."""
    attrs = old.attrs
    for field, value in (
        ("n_points", args.n_points),
        ("table_points", args.table_points),
        ("gripper_points", args.gripper_points),
        ("point_rgb", args.point_rgb),
    ):
        if field in attrs and attrs[field] != value:
            raise ValueError(
                f"{mode}: {field}={value!r} but {str(args.out)!r} was collected with "
                f"{field}={attrs[field]!r}; pass --{field.replace('_', '-')} to match"
            )
    optional = {"wrist_rgb": args.wrist_rgb, "point_rgb": args.point_rgb, "state": args.state}
    expected = {k for k in RECORDED_OBS_KEYS if optional.get(k, True)} | {"action"}
    if set(old.keys()) != expected:
        raise ValueError(
            f"{mode}: {str(args.out)!r} has keys {old.keys()}, new episodes would have "
            f"{sorted(expected)} (another --wrist-rgb / --point-rgb / --state, or a store from an "
            "older collector): collect into a new store"
        )
    for name in ("instructions", "keyframes"):
        if getattr(old, "keyframes_global" if name == "keyframes" else name) is None:
            raise ValueError(
                f"{mode}: {str(args.out)!r} has no meta/{name} (not written by equimanip "
                "collect): collect into a new store"
            )


def _check_resume_matches(old, args: CollectConfig) -> None:
    """A resumed collect continues the store's own collect: every data setting must match."""
    attrs = old.attrs
    for field in ("task", "setting"):
        if attrs.get(field) in (None, "multi"):
            raise ValueError(
                f"resume: {str(args.out)!r} has {field}={attrs.get(field)!r} (not one collect "
                "of one task and setting): use --append to add episodes to it"
            )
    for field in _DATA_SETTINGS:
        if field in attrs and attrs[field] != getattr(args, field):
            raise ValueError(
                f"resume: {field}={getattr(args, field)!r} but {str(args.out)!r} was collected "
                f"with {field}={attrs[field]!r}: pass {_flag(field, attrs[field])} to continue "
                "it, or collect into another --out"
            )
    _check_append_matches(old, args, mode="resume")


def _flag(field: str, value) -> str:
    """The command-line flag that sets ``field`` to ``value``."""
    name = field.replace("_", "-")
    if isinstance(value, bool):
        return f"--{name}" if value else f"--no-{name}"
    return f"--{name} {value}"


def _episode_lists(old) -> dict[str, list]:
    """The per-episode attrs of a store, one entry per committed episode: an interrupted append
    may have written the attrs of an episode it did not commit; a foreign store has none."""
    n = old.n_episodes if old is not None else 0
    attrs = old.attrs if old is not None else {}
    out = {}
    for key in _PER_EPISODE:
        values = list(attrs.get(key, []))
        out[key] = values[:n] if len(values) >= n else [None] * n
    return out


def _is_finite(arrays: dict) -> bool:
    return all(np.isfinite(v).all() for v in arrays.values() if v.dtype.kind == "f")


def _attrs(args: CollectConfig, lists: dict[str, list]) -> dict:
    tasks, settings = lists["tasks"], lists["settings"]
    return {
        "task": args.task if set(tasks) == {args.task} else "multi",
        "setting": args.setting if set(settings) == {args.setting} else "multi",
        **lists,
        "seed": args.seed,
        "n_points": args.n_points,
        "table_points": args.table_points,
        "gripper_points": args.gripper_points,
        "point_rgb": args.point_rgb,
        "wrist_rgb": args.wrist_rgb,
        "state": args.state,
        "noise": args.noise,
        "perturb": args.perturb,
        "start_noise": args.start_noise,
        "control_hz": 10,
        "step_convention": "step t holds the observation before action t",
        "keyframe_convention": "global step t whose action a_t reaches an expert waypoint",
        "equimanip_version": _version(),
    }


def _check_state_width(
    held: tuple[int, ...] | None, state: np.ndarray, args: CollectConfig
) -> None:
    """``held``: the per-step shape of the store's data/state (None: nothing written yet)."""
    if held is not None and tuple(held) != tuple(state.shape[1:]):
        raise ValueError(
            f"data/state of this {args.task} episode is {state.shape[1]} wide (7 per object) but "
            f"{str(args.out)!r} holds {held[0]}-wide states (another task or layout): collect a "
            "store of several tasks with --no-state; the store is unchanged"
        )


def collect(args: CollectConfig, make_env: Callable[[], Any]) -> int:
    """Run the collection into ``args.out``; returns 0 when the episodes asked for were written,
    else 1. ``make_env()`` -> the gymnasium env to roll the expert out in (made once the store
    has been checked, closed at the end).

    Each successful episode is in the store as soon as it ends (see the module docstring).
    The store is locked for the whole run (:class:`~equimanip.data._lock.StoreLock`): a second
    collect into it meanwhile is refused at once, naming this one, before it collects anything.
    """
    from ._lock import StoreLock

    with StoreLock(args.out):
        return _collect(args, make_env)


def _collect(args: CollectConfig, make_env: Callable[[], Any]) -> int:
    from equimanip.io import recover_dir

    from .store import ReplayStore, append_episodes, write_store

    out = args.out
    recover_dir(out)  # an interrupted swap: the store is put back before it is looked at
    has_data = out.exists() and (not out.is_dir() or any(out.iterdir()))
    if has_data and not (args.append or args.resume):
        raise ValueError(
            f"out={str(out)!r} exists and is not empty; nothing was changed: pass --resume to "
            "continue the collect that made it (same settings), --append to add episodes "
            "to it, or choose another --out"
        )
    old = ReplayStore.open(out) if has_data else None  # refuses a damaged store
    n_old = 0 if old is None else old.n_episodes
    max_attempts = int(math.ceil(args.episodes * args.max_attempts_factor))
    lists = _episode_lists(old)
    attempts, seed, wanted = 0, args.seed, args.episodes
    if old is not None and args.resume:
        _check_resume_matches(old, args)
        wanted = args.episodes - n_old
        mine = [
            sd
            for tk, st, sd in zip(lists["tasks"], lists["settings"], lists["seeds"])
            if (tk, st) == (args.task, args.setting) and sd is not None
        ]
        seed = max(mine) + 1 if mine else args.seed
        attempts = max(0, seed - args.seed)  # the seeds an uninterrupted run tried so far
        if wanted <= 0:
            print(f"collect: {str(out)!r} already holds {n_old} episodes", file=sys.stderr)
            return 0
    elif old is not None:
        _check_append_matches(old, args)
    done_seeds = set(zip(lists["tasks"], lists["settings"], lists["seeds"]))
    env = make_env()
    bar = None
    if args.progress:
        from tqdm import tqdm

        bar = tqdm(
            total=wanted,
            desc=f"collect {args.task}/{args.setting}",
            unit="ep",
            file=sys.stderr,
        )
    t0 = time.perf_counter()
    kept = steps = failed = 0
    state_shape = old.spec("state")[1] if old is not None and "state" in old else None
    try:
        while kept < wanted and attempts < max_attempts:
            if (args.task, args.setting, seed) in done_seeds:
                seed += 1
                continue
            attempts += 1
            res = collect_episode(env, seed, noise=args.noise, perturb=args.perturb)
            if res is not None and not _is_finite(res[0]):
                print(f"collect: seed {seed} gave a NaN / inf value; not kept", file=sys.stderr)
                res = None
            if res is None:
                failed += 1
            else:
                arrays, info = res
                if not args.state:
                    arrays.pop("state", None)
                else:  # 7 per object: tasks (and some tasks' variations) differ
                    _check_state_width(state_shape, arrays["state"], args)
                    state_shape = tuple(arrays["state"].shape[1:])
                for key, value in (
                    ("seeds", seed),
                    ("tasks", args.task),
                    ("settings", args.setting),
                    ("scene_transforms", info["transform"]),
                    ("keyframe_names", info["keyframe_names"]),
                ):
                    lists[key].append(value)
                meta = {
                    "instructions": [info["instruction"]],
                    "keyframes": [info["keyframes"]],
                    "attrs": _attrs(args, lists),
                }
                if old is None and kept == 0:
                    write_store(out, [arrays], meta)  # a new store, swapped in whole
                else:
                    append_episodes(out, [arrays], meta)  # committed by one rename
                kept += 1
                steps += len(arrays["action"])
                if bar is not None:
                    bar.update(1)
            if bar is not None:
                bar.set_postfix(attempts=attempts, failed=failed)
            seed += 1
    finally:
        if bar is not None:
            bar.close()
        env.close()
    if kept == 0:
        print(
            f"collect: no successful episode in {attempts} attempts; nothing written",
            file=sys.stderr,
        )
        return 1
    dt = time.perf_counter() - t0
    print(
        f"collect: wrote {kept} episodes ({steps} steps) of {args.task}/{args.setting} "
        f"to {str(out)!r} (store now has {n_old + kept} episodes; {attempts} attempts in all, "
        f"{failed} failed now; {dt:.1f} s)",
        file=sys.stderr,
    )
    return 0 if kept == wanted else 1
