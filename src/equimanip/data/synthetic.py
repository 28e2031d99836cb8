"""A small synthetic store in the equimanip layout, for tests and examples (no simulator).

Each episode: a box at a random table position; the gripper moves from a random start to the
box, closes, and lifts. ``point_cloud`` samples the box surface and the table; ``agent_pos``
follows ``action`` with a one-step lag; ``gravity`` is the unit "down" (0, 0, -1). All world
frame, metres, float32.
"""

from __future__ import annotations

import os

import numpy as np

from .store import ReplayStore, write_store

__all__ = ["make_synthetic_episodes", "make_synthetic_store"]


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_synthetic_episodes(
    n_episodes: int = 4,
    episode_len: int = 24,
    n_points: int = 64,
    *,
    rgb: bool = False,
    wrist_rgb: tuple[int, int] | None = None,
    seed: int = 0,
) -> tuple[list[dict[str, np.ndarray]], dict]:
    """Episodes ``[{point_cloud (T, n, 3|6), agent_pos (T, 13), gravity (T, 3), action (T, 10)
    [, wrist_rgb (T, H, W, 3) uint8]}]`` and meta (instructions, keyframes, attrs)."""
    if n_episodes < 1 or episode_len < 4 or n_points < 8:
        raise ValueError(
            f"make_synthetic_episodes: {n_episodes=} >= 1, {episode_len=} >= 4, {n_points=} >= 8"
        )
    rng = np.random.default_rng(seed)
    episodes, keyframes = [], []
    T = episode_len
    for _ in range(n_episodes):
        box = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), 0.03])
        yaw = rng.uniform(-np.pi, np.pi)
        start = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 0.3])
        t_grasp = T // 2
        u = np.clip(np.arange(T) / max(1, t_grasp), 0, 1)[:, None]
        lift = np.clip((np.arange(T) - t_grasp) / max(1, T - t_grasp), 0, 1)[:, None]
        pos = (1 - u) * start + u * box + lift * np.array([0.0, 0.0, 0.2])
        yaws = (1 - u[:, 0]) * 0.0 + u[:, 0] * yaw
        rots = np.stack([_rot_z(a) @ np.diag([1.0, -1.0, -1.0]) for a in yaws])  # pointing down
        finger_cmd = np.where(np.arange(T) >= t_grasp, 1.0, -1.0)
        action = np.concatenate([pos, rots[:, :, 0], rots[:, :, 1], finger_cmd[:, None]], -1)
        prev = np.concatenate([action[:1], action[:-1]])  # state lags the command by one step
        opening = np.where(prev[:, 9] > 0, 0.3, 1.0)
        agent_pos = np.concatenate(
            [
                np.concatenate([pos[:1], pos[:-1]]),
                np.concatenate([rots[:1], rots[:-1]]).reshape(T, 9),
                opening[:, None],
            ],
            -1,
        )
        n_box = n_points // 2
        local = rng.uniform(-0.03, 0.03, size=(T, n_box, 3))
        face = rng.integers(0, 3, size=(T, n_box))
        np.put_along_axis(
            local, face[..., None], 0.03 * np.sign(rng.standard_normal((T, n_box, 1))), -1
        )
        box_pts = local @ _rot_z(yaw).T + box
        table = np.concatenate(
            [
                rng.uniform(-0.4, 0.4, size=(T, n_points - n_box, 2)),
                np.zeros((T, n_points - n_box, 1)),
            ],
            -1,
        )
        pc = np.concatenate([box_pts, table], 1)
        if rgb:
            col = np.concatenate(
                [
                    np.tile([0.8, 0.1, 0.1], (T, n_box, 1)),
                    np.tile([0.5, 0.5, 0.5], (T, n_points - n_box, 1)),
                ],
                1,
            )
            pc = np.concatenate([pc, col], -1)
        ep = {
            "point_cloud": pc.astype(np.float32),
            "agent_pos": agent_pos.astype(np.float32),
            "gravity": np.tile(np.float32([0.0, 0.0, -1.0]), (T, 1)),
            "action": action.astype(np.float32),
        }
        if wrist_rgb is not None:
            h, w = wrist_rgb
            ep["wrist_rgb"] = rng.integers(0, 256, size=(T, h, w, 3), dtype=np.uint8)
        episodes.append(ep)
        keyframes.append(np.array([t_grasp, T - 1]))
    meta = {
        "instructions": ["pick up the box"] * n_episodes,
        "keyframes": keyframes,
        "attrs": {"task": "synthetic_pick", "seed": seed},
    }
    return episodes, meta


def make_synthetic_store(
    path: str | os.PathLike | None = None,
    n_episodes: int = 4,
    episode_len: int = 24,
    n_points: int = 64,
    *,
    rgb: bool = False,
    wrist_rgb: tuple[int, int] | None = None,
    seed: int = 0,
) -> ReplayStore:
    """A synthetic :class:`ReplayStore`; written to ``path`` and reopened when ``path`` is
    given, in memory otherwise."""
    eps, meta = make_synthetic_episodes(
        n_episodes, episode_len, n_points, rgb=rgb, wrist_rgb=wrist_rgb, seed=seed
    )
    if path is None:
        return ReplayStore.from_episodes(eps, meta)
    return ReplayStore.open(write_store(path, eps, meta))
