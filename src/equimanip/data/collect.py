"""`equimanip collect`: scripted-expert demonstrations -> a diffusion_policy-layout zarr store.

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

Step t holds the observation before action t. The store is built in a temporary directory and
swapped in by renames; ``append`` builds old + new episodes in the temporary directory (the old
ones are never modified in place), so an interruption at any point leaves the store as it was.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Args", "collect_episode", "main"]


@dataclass(kw_only=True)
class Args:
    """Collect expert demonstrations (successful episodes only) into a zarr store."""

    task: str  # task name (see equimanip.envs.TASKS)
    setting: str = "canonical"  # canonical | se3 | sim3
    episodes: int = 10  # successful episodes to keep
    out: Path = Path("demos.zarr")  # store path (*.zarr)
    seed: int = 0  # first episode seed (then seed+1, ...)
    append: bool = False  # add to an existing store (seeds already in it are skipped)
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
    progress: bool = True  # show a progress bar

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes=}")
        if self.noise < 0:
            raise ValueError(f"noise must be >= 0, got {self.noise=}")
        if not self.perturb >= 0:
            raise ValueError(f"perturb must be >= 0, got {self.perturb=}")
        if self.max_attempts_factor < 1.0:
            raise ValueError(f"max_attempts_factor must be >= 1, got {self.max_attempts_factor=}")
        if self.n_points < 1:
            raise ValueError(f"n_points must be >= 1, got {self.n_points=}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed=}")


_PER_EPISODE = ("seeds", "tasks", "settings", "scene_transforms", "keyframe_names")


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("equimanip")
    except Exception:  # not installed (running from a source tree)
        return "unknown"


def _check_task_setting(task: str, setting: str) -> None:
    from ..envs import SETTINGS, TASKS

    if task not in TASKS:
        raise ValueError(f"task must be one of {sorted(TASKS)}, got {task!r}")
    if setting not in SETTINGS:
        raise ValueError(f"setting must be one of {SETTINGS}, got {setting!r}")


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


def _check_append_matches(old, args: Args) -> None:
    """Refuse (before collecting anything) to append episodes whose layout would differ from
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
                f"append: {field}={value!r} but {str(args.out)!r} was collected with "
                f"{field}={attrs[field]!r}; pass --{field.replace('_', '-')} to match"
            )
    optional = {"wrist_rgb": args.wrist_rgb, "point_rgb": args.point_rgb}
    expected = {k for k in RECORDED_OBS_KEYS if optional.get(k, True)} | {"action"}
    if set(old.keys()) != expected:
        raise ValueError(
            f"append: {str(args.out)!r} has keys {old.keys()}, new episodes would have "
            f"{sorted(expected)} (another --wrist-rgb / --point-rgb, or a store from an older "
            "collector): collect into a new store"
        )


def main(args: Args) -> int:
    """Run the collection; returns 0 when ``args.episodes`` episodes were written, else 1."""
    from ..envs import make
    from .store import ReplayStore, write_store

    _check_task_setting(args.task, args.setting)
    out = args.out
    old_attrs: dict = {}
    n_old = 0
    if out.exists() and not args.append:
        raise ValueError(f"out={str(out)!r} exists; pass append=True (--append) to add to it")
    if args.append and out.exists():
        old = ReplayStore.open(out)
        n_old = old.n_episodes
        old_attrs = dict(old.attrs)
        _check_append_matches(old, args)
        for key in _PER_EPISODE:  # stores not written by collect: pad their per-episode lists
            if len(old_attrs.get(key, [])) != n_old:
                old_attrs[key] = [None] * n_old
    done_seeds = {
        (tk, st, sd)
        for tk, st, sd in zip(
            old_attrs.get("tasks", []), old_attrs.get("settings", []), old_attrs.get("seeds", [])
        )
    }
    obs_mode = "full" if args.wrist_rgb else "pc"
    env = make(
        args.task,
        setting=args.setting,
        seed=args.seed,
        obs_mode=obs_mode,
        n_points=args.n_points,
        table_points=args.table_points,
        gripper_points=args.gripper_points,
        point_rgb=args.point_rgb,
        start_noise=args.start_noise,
    )
    max_attempts = int(math.ceil(args.episodes * args.max_attempts_factor))
    episodes, infos, seeds = [], [], []
    bar = None
    if args.progress:
        from tqdm import tqdm

        bar = tqdm(
            total=args.episodes,
            desc=f"collect {args.task}/{args.setting}",
            unit="ep",
            file=sys.stderr,
        )
    t0 = time.perf_counter()
    attempts, seed = 0, args.seed
    try:
        while len(episodes) < args.episodes and attempts < max_attempts:
            if (args.task, args.setting, seed) in done_seeds:
                seed += 1
                continue
            attempts += 1
            res = collect_episode(env, seed, noise=args.noise, perturb=args.perturb)
            if res is not None:
                episodes.append(res[0])
                infos.append(res[1])
                seeds.append(seed)
                if bar is not None:
                    bar.update(1)
            if bar is not None:
                bar.set_postfix(attempts=attempts, failed=attempts - len(episodes))
            seed += 1
    finally:
        if bar is not None:
            bar.close()
        env.close()
    if not episodes:
        print(
            f"collect: no successful episode in {attempts} attempts; nothing written",
            file=sys.stderr,
        )
        return 1
    tasks = list(old_attrs.get("tasks", [])) + [args.task] * len(episodes)
    settings = list(old_attrs.get("settings", [])) + [args.setting] * len(episodes)
    attrs = {
        "task": args.task if len(set(tasks)) == 1 else "multi",
        "setting": args.setting if len(set(settings)) == 1 else "multi",
        "seeds": list(old_attrs.get("seeds", [])) + seeds,
        "tasks": tasks,
        "settings": settings,
        "scene_transforms": list(old_attrs.get("scene_transforms", []))
        + [i["transform"] for i in infos],
        "keyframe_names": list(old_attrs.get("keyframe_names", []))
        + [i["keyframe_names"] for i in infos],
        "n_points": args.n_points,
        "table_points": args.table_points,
        "gripper_points": args.gripper_points,
        "point_rgb": args.point_rgb,
        "noise": args.noise,
        "perturb": args.perturb,
        "start_noise": args.start_noise,
        "control_hz": 10,
        "step_convention": "step t holds the observation before action t",
        "keyframe_convention": "global step t whose action a_t reaches an expert waypoint",
        "equimanip_version": _version(),
    }
    meta = {
        "instructions": [i["instruction"] for i in infos],
        "keyframes": [i["keyframes"] for i in infos],
        "attrs": attrs,
    }
    write_store(out, episodes, meta, append=args.append)
    steps = sum(len(e["action"]) for e in episodes)
    dt = time.perf_counter() - t0
    print(
        f"collect: wrote {len(episodes)} episodes ({steps} steps) of {args.task}/{args.setting} "
        f"to {str(out)!r} (store now has {n_old + len(episodes)} episodes; {attempts} "
        f"attempts, {attempts - len(episodes)} failed; {dt:.1f} s)",
        file=sys.stderr,
    )
    return 0 if len(episodes) == args.episodes else 1
