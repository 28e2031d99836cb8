"""What the viewer draws, as plain arrays: one store episode -> points, colours, gripper poses,
action tracks (world frame, metres). No browser, no GUI: the viser app and the exports both
read an :class:`EpisodeScene`.

Layouts read (docs/datasets.md): ``point_cloud`` (T, n, 3[+3 rgb]); ``point_rgb`` (T, n, 3) in
[0, 1]; ``agent_pos`` (T, 13) = gripper position 3 + rotation matrix row-major 9 + finger
opening 1; ``action`` (T, 10) = target position 3 + 6-D rotation ``[R[:,0], R[:,1]]`` 6 +
finger command 1 (+1 close, -1 open). Step t holds the observation before action t.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from equimanip.data import ReplayStore
from equimanip.geometry import matrix_to_quaternion, rotation_6d_to_matrix

__all__ = [
    "EpisodeScene",
    "HEIGHT_COLORMAP",
    "action_poses",
    "check_episode",
    "check_step",
    "demo_window",
    "episode_scene",
    "gripper_poses",
    "height_colors",
    "open_view_store",
    "point_colors",
    "prediction_track",
    "rgb_to_uint8",
    "scene_bounds",
    "track_segments",
    "wxyz",
]

DEMO_WINDOW = 16  # demonstrated actions drawn from step t when no chunk length says otherwise
# viridis at 0, 1/4, 1/2, 3/4, 1: dark low points, bright high ones; readable on white and black
HEIGHT_COLORMAP = np.array(
    [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64
)


@dataclass(frozen=True, kw_only=True)
class EpisodeScene:
    """One episode's arrays to draw; world frame, metres.

    Attributes:
        episode: the episode index in the store.
        instruction: the episode's language instruction, or ``None``.
        points: (T, n, 3) float32 cloud of each step.
        colors: (T, n, 3) uint8 colour of each point.
        colored_by: ``"point_rgb"``, ``"point_cloud[..., 3:6]"`` or ``"height"``.
        gripper_pos: (T, 3) gripper position at each step (``agent_pos``), or ``None``.
        gripper_rot: (T, 3, 3) gripper rotation (columns: the gripper's axes), or ``None``.
        opening: (T,) finger opening in [0, 1], or ``None``.
        action_pos: (T, 3) demonstrated target position of action t, or ``None``.
        action_rot: (T, 3, 3) its rotation, or ``None``.
        finger_cmd: (T,) its finger command (+1 close, -1 open), or ``None``.
        keyframes: (K,) int64 steps (local to the episode) whose action reaches a waypoint
            (``meta/keyframes``), or ``None``.
    """

    episode: int
    instruction: str | None
    points: np.ndarray
    colors: np.ndarray
    colored_by: str
    gripper_pos: np.ndarray | None
    gripper_rot: np.ndarray | None
    opening: np.ndarray | None
    action_pos: np.ndarray | None
    action_rot: np.ndarray | None
    finger_cmd: np.ndarray | None
    keyframes: np.ndarray | None = None

    @property
    def n_steps(self) -> int:
        return int(self.points.shape[0])


# ------------------------------------------------------------------------- checks
def open_view_store(path: str | os.PathLike) -> ReplayStore:
    """Open the store at ``path`` for viewing: it must exist and hold ``data/point_cloud``.
    Raises ValueError (:class:`~equimanip.data.StoreError`) naming the path."""
    store = ReplayStore.open(Path(path), required=())
    if "point_cloud" not in store:
        raise ValueError(
            f"store={str(path)!r} has no data/point_cloud, which equimanip view draws; its "
            f"keys: {store.keys()} (equimanip collect records one)"
        )
    if store.n_episodes == 0:
        raise ValueError(f"store={str(path)!r} has no episodes")
    return store


def check_episode(store: ReplayStore, episode: int) -> int:
    """``episode`` if it indexes one of the store's episodes, else ValueError naming it."""
    n = store.n_episodes
    return _in_range("episode", episode, n, lambda: f"{_where(store)} has {n} episode(s)")


def check_step(scene: EpisodeScene, step: int) -> int:
    """``step`` if it is a step of the scene's episode, else ValueError naming it."""
    n = scene.n_steps
    return _in_range("step", step, n, lambda: f"episode {scene.episode} has {n} steps")


def _in_range(name: str, value: int, n: int, has: Callable[[], str]) -> int:
    """``value`` as an int if ``0 <= value < n``, else ValueError: ``name=value`` is out of
    range, ``has()``, and the valid range."""
    if not 0 <= value < n:
        raise ValueError(f"{name}={value} is out of range: {has()}, 0..{n - 1}")
    return int(value)


def _where(store: ReplayStore) -> str:
    return "the store" if store.path is None else f"store {str(store.path)!r}"


# ------------------------------------------------------------------------- colours
def rgb_to_uint8(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) colours in [0, 1] -> (..., 3) uint8. Values above 1 anywhere mean the array is
    in [0, 255] (DP3's coloured clouds); values outside the range are clipped."""
    rgb = np.asarray(rgb, dtype=np.float64)
    scale = 1.0 if rgb.size == 0 or float(rgb.max()) <= 1.0 + 1e-6 else 1.0 / 255.0
    return np.clip(np.rint(rgb * scale * 255.0), 0, 255).astype(np.uint8)


def height_colors(z: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """Heights (...,) -> (..., 3) uint8 from :data:`HEIGHT_COLORMAP`, ``lo`` (default: the
    lowest z) darkest, ``hi`` (the highest) brightest; a flat cloud is the middle colour."""
    z = np.asarray(z, dtype=np.float64)
    lo = float(z.min()) if lo is None else lo
    hi = float(z.max()) if hi is None else hi
    u = np.full_like(z, 0.5) if hi - lo <= 1e-12 else np.clip((z - lo) / (hi - lo), 0.0, 1.0)
    pos = u * (len(HEIGHT_COLORMAP) - 1)
    i = np.minimum(pos.astype(np.int64), len(HEIGHT_COLORMAP) - 2)
    f = (pos - i)[..., None]
    rgb = (1 - f) * HEIGHT_COLORMAP[i] + f * HEIGHT_COLORMAP[i + 1]
    return np.rint(rgb).astype(np.uint8)


def point_colors(
    point_cloud: np.ndarray, point_rgb: np.ndarray | None = None
) -> tuple[np.ndarray, str]:
    """Colours of a cloud (..., n, 3[+3]) -> ((..., n, 3) uint8, source).

    The source is, in order: ``point_rgb`` (..., n, 3) when given; the cloud's channels 3:6
    when it has them; the height z over all of ``point_cloud`` (so colours stay put while a
    time slider moves)."""
    pc = np.asarray(point_cloud)
    if point_rgb is not None:
        rgb = np.asarray(point_rgb)
        if rgb.shape != (*pc.shape[:-1], 3):
            raise ValueError(
                f"point_rgb has shape {rgb.shape}; point_cloud {pc.shape} needs "
                f"{(*pc.shape[:-1], 3)}"
            )
        return rgb_to_uint8(rgb), "point_rgb"
    if pc.shape[-1] >= 6:
        return rgb_to_uint8(pc[..., 3:6]), "point_cloud[..., 3:6]"
    return height_colors(pc[..., 2]), "height"


# ------------------------------------------------------------------------- poses
def gripper_poses(agent_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``agent_pos`` (T, >=12) -> (positions (T, 3), rotations (T, 3, 3)), world frame.

    The row-major matrix ``agent_pos[:, 3:12]`` is made exactly orthonormal from its first two
    columns (Gram-Schmidt), as the keyframe controller reads it."""
    a = np.asarray(agent_pos, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] < 12:
        raise ValueError(
            f"agent_pos has shape {a.shape}; the viewer needs (T, 13): position 3 + rotation "
            "matrix row-major 9 + opening 1"
        )
    m = a[:, 3:12].reshape(-1, 3, 3)
    d6 = np.concatenate([m[:, :, 0], m[:, :, 1]], axis=-1)
    return a[:, :3].copy(), rotation_6d_to_matrix(torch.from_numpy(d6)).numpy()


def action_poses(action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Actions (..., 10) -> (positions (..., 3), rotations (..., 3, 3), finger (...,))."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape[-1] < 10:
        raise ValueError(
            f"action has shape {a.shape}; the viewer needs (..., 10): position 3 + 6-D "
            "rotation + finger 1"
        )
    rot = rotation_6d_to_matrix(torch.from_numpy(np.ascontiguousarray(a[..., 3:9]))).numpy()
    return a[..., :3].copy(), rot, a[..., 9].copy()


def wxyz(rotation: np.ndarray) -> np.ndarray:
    """Rotation (..., 3, 3) -> quaternion (..., 4) wxyz (what viser's ``wxyz=`` takes)."""
    return matrix_to_quaternion(torch.from_numpy(np.asarray(rotation, np.float64))).numpy()


def track_segments(points: np.ndarray) -> np.ndarray:
    """A polyline (k, 3) -> its segments (max(k - 1, 0), 2, 3)."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    return np.stack([p[:-1], p[1:]], axis=1) if len(p) > 1 else np.zeros((0, 2, 3), np.float32)


def demo_window(predictions: object | None) -> int:
    """How many demonstrated actions from step t to draw beside a prediction: as many as a
    chunk covers from its ``action_start`` (:data:`DEMO_WINDOW` without a run, or for a
    keyframe policy). Reads ``kind``, ``horizon`` and ``action_start`` of ``predictions``."""
    if predictions is None or getattr(predictions, "kind", "chunk") == "keyframe":
        return DEMO_WINDOW
    start = int(getattr(predictions, "action_start", 0))
    return max(1, int(getattr(predictions, "horizon", DEMO_WINDOW)) - start)


def prediction_track(
    scene: EpisodeScene,
    step: int,
    prediction: np.ndarray,
    *,
    kind: str = "chunk",
    action_start: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A prediction (h, 10) at ``step`` -> (polyline (k, 3), position (3,), rotation (3, 3)):
    for a chunk, its positions from ``action_start`` (the action at ``step``) on and that
    action's pose; for a keyframe, the line from the gripper to it and its pose."""
    pos, rot, _ = action_poses(prediction)
    if kind == "keyframe":
        start = scene.gripper_pos[step] if scene.gripper_pos is not None else pos[0]
        return np.stack([start, pos[0]]), pos[0], rot[0]
    first = min(max(int(action_start), 0), len(pos) - 1)
    return pos[first:], pos[first], rot[first]


def scene_bounds(scene: EpisodeScene) -> tuple[np.ndarray, float]:
    """(centre (3,), radius) of everything drawn over the whole episode: for the camera."""
    parts = [scene.points.reshape(-1, 3)]
    parts += [p for p in (scene.gripper_pos, scene.action_pos) if p is not None]
    pts = np.concatenate(parts).astype(np.float64)
    lo, hi = pts.min(0), pts.max(0)
    return (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)


# ------------------------------------------------------------------------- episode
def episode_scene(store: ReplayStore, episode: int) -> EpisodeScene:
    """The arrays to draw for ``episode`` of ``store`` (checked: ValueError naming the episode
    out of range, or a key of the wrong shape). ``agent_pos`` and ``action`` are optional."""
    episode = check_episode(store, episode)
    store.require(("point_cloud",), needed_by="equimanip view")
    keys = [k for k in ("point_cloud", "point_rgb", "agent_pos", "action") if k in store]
    ep = store.episode(episode, keys)
    pc = np.asarray(ep["point_cloud"])
    if pc.ndim != 3 or pc.shape[-1] < 3:
        raise ValueError(
            f"{_where(store)}: data/point_cloud has steps of shape {pc.shape[1:]}; the viewer "
            "needs (n, 3) or (n, 6)"
        )
    colors, colored_by = point_colors(pc, ep.get("point_rgb"))
    grip_pos = grip_rot = opening = None
    if "agent_pos" in ep:
        grip_pos, grip_rot = gripper_poses(ep["agent_pos"])
        if ep["agent_pos"].shape[1] > 12:
            opening = np.asarray(ep["agent_pos"][:, 12], np.float64)
    act_pos = act_rot = finger = None
    if "action" in ep:
        act_pos, act_rot, finger = action_poses(ep["action"])
    instr = store.instructions[episode] if store.instructions is not None else None
    keyframes = store.keyframes(episode) if store.keyframes_global is not None else None
    return EpisodeScene(
        episode=episode,
        instruction=instr,
        points=np.ascontiguousarray(pc[..., :3], dtype=np.float32),
        colors=colors,
        colored_by=colored_by,
        gripper_pos=grip_pos,
        gripper_rot=grip_rot,
        opening=opening,
        action_pos=act_pos,
        action_rot=act_rot,
        finger_cmd=finger,
        keyframes=keyframes,
    )
