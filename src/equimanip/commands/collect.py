"""`equimanip collect`: scripted-expert demonstrations -> a diffusion_policy-layout zarr store.

The store, its layout and the collect loop (resume, append, one episode committed at a time)
are ``equimanip.data.collect``; this module checks the task, the setting and the simulator's
limits, and makes the environment the loop rolls the expert out in.
"""

from __future__ import annotations

from dataclasses import dataclass

from equimanip.data.collect import CollectConfig, collect

__all__ = ["Args", "main"]


@dataclass(kw_only=True)
class Args(CollectConfig):
    """Collect expert demonstrations (successful episodes only) into a zarr store."""


def _check_task_setting(task: str, setting: str) -> None:
    from equimanip.envs import TASKS, check_setting

    if task not in TASKS:
        raise ValueError(f"task must be one of {sorted(TASKS)}, got {task!r}")
    check_setting(setting)


def _check_env_limits(args: CollectConfig) -> None:
    """The simulator's own limits, checked before anything is collected or written."""
    from equimanip.envs.base import MAX_START_NOISE
    from equimanip.envs.sensors import PointCloudConfig

    most = PointCloudConfig().max_candidates  # FPS picks n_points among at most this many
    if args.n_points > most:
        raise ValueError(f"n_points must be in [1, {most}], got n_points={args.n_points}")
    if args.start_noise > MAX_START_NOISE:
        raise ValueError(
            f"start_noise must be in [0, {MAX_START_NOISE}] (canonical m), "
            f"got start_noise={args.start_noise!r}"
        )


def main(args: CollectConfig) -> int:
    """Run the collection; returns 0 when the episodes asked for were written, else 1 (see
    :func:`equimanip.data.collect.collect`)."""
    from equimanip.envs import make

    _check_task_setting(args.task, args.setting)
    _check_env_limits(args)

    def make_env():
        return make(
            args.task,
            setting=args.setting,
            seed=args.seed,
            obs_mode="full" if args.wrist_rgb else "pc",
            n_points=args.n_points,
            table_points=args.table_points,
            gripper_points=args.gripper_points,
            point_rgb=args.point_rgb,
            start_noise=args.start_noise,
        )

    return collect(args, make_env)
