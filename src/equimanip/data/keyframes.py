"""Keyframes for demonstrations that record none, and how well they match recorded ones.

Convention (the one ``equimanip collect`` records in ``meta/keyframes``): local step k of an
episode is a keyframe when its action ``a_k`` reaches a waypoint of the demonstration (grasp,
lift, place, ...); step t holds the observation before action t, so the observation at t + 1
is the first one taken after ``a_k`` was sent.

:func:`detect_keyframes` finds them from ``agent_pos`` and ``action`` alone, by the heuristic
of PerAct / RVT / EquAct's data pipelines:

* **gripper**: the finger command (``action[:, 9]``, +1 close / -1 open) changes sign between
  steps t - 1 and t. Both are keyframes: t - 1 is the pose at which the gripper acts (the
  ``grasp`` / ``place`` arrival), t the command that closes or opens it (``close``,
  ``release``).
* **rest**: the hand (``agent_pos[:, :3]``) moves less than ``rest_speed`` per control step for
  at least ``min_rest`` consecutive steps; the keyframe is the step whose action brought it to
  rest (the step before the first still observation; the start pose, still from step 0, is
  not one). The speed is measured in units of the
  scene's own length (``scale``, see :func:`episode_scale`), never in metres: a recording of
  the scene scaled by s (``sim3``) gives the same keyframes.
* **final step**: the episode's last step (the demonstration ends where its goal is reached).
* **corners** (optional, off by default; not in the papers): the commanded path (``action``'s
  position and rotation) changes direction or speed by more than ``corners`` (relative), the
  signature of a waypoint for a scripted expert that moves at constant speed per segment.
  Scale-free by construction.

:func:`match_keyframes` scores detected against recorded keyframes: precision and recall with
one-to-one matches within ±``tolerance`` steps.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "KeyframeRule",
    "KeyframeScore",
    "detect_keyframes",
    "episode_scale",
    "match_keyframes",
    "point_spread",
    "store_keyframes",
]

# below this spread (metres) a scene has no usable length scale (one point, or all equal)
_MIN_SPREAD = 1e-9


@dataclass(frozen=True, kw_only=True)
class KeyframeRule:
    """The keyframe heuristic's settings (see the module docstring).

    Attributes:
        gripper: keyframes where the finger command changes sign (t - 1 and t).
        rest_speed: the hand is at rest below this displacement per control step, in units of
            the scene's scale (:func:`episode_scale`); the default is 2 mm per step at this
            benchmark's spread (0.36 m), under the slowest expert motion (4 mm per step).
        min_rest: consecutive still steps that make a rest (1: the expert's 2-step hold at
            ``pre_insert`` shows as one still step behind the hand's one-step lag).
        final_step: the episode's last step is a keyframe.
        corners: None (off), or the relative change of the commanded per-step motion
            (position or rotation) that marks a waypoint, e.g. 0.1.
    """

    gripper: bool = True
    rest_speed: float = 0.005
    min_rest: int = 1
    final_step: bool = True
    corners: float | None = None

    def __post_init__(self) -> None:
        if not self.rest_speed >= 0:
            raise ValueError(f"KeyframeRule: {self.rest_speed=} must be >= 0 (0: no rest rule)")
        if self.min_rest < 1:
            raise ValueError(f"KeyframeRule: {self.min_rest=} must be >= 1")
        if self.corners is not None and not self.corners > 0:
            raise ValueError(f"KeyframeRule: {self.corners=} must be > 0 or None")


def point_spread(points: np.ndarray) -> float:
    """Mean distance of ``(n, 3)`` points to their centroid (float64), the scene length a
    similarity g = (R, t, s) multiplies by s (EquiBot's canonical scale)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, np.shape(points)[-1])[:, :3]
    return float(np.linalg.norm(p - p.mean(0), axis=1).mean())


def episode_scale(store, episode: int) -> float:
    """The length (metres) that keyframe thresholds of ``episode`` are relative to: the spread
    of the first observed point cloud (:func:`point_spread`), or, in a store without
    ``point_cloud``, the spread of the hand's path over the episode. Both scale by s under a
    similarity of the scene. Raises ValueError when the spread is 0 (no scale)."""
    sl = store.episode_slice(int(episode))
    if "point_cloud" in store:
        spread, what = point_spread(store["point_cloud"][sl.start]), "point_cloud at its step 0"
    else:
        spread, what = point_spread(store["agent_pos"][sl, :3]), "gripper path (agent_pos)"
    if not spread > _MIN_SPREAD:
        raise ValueError(
            f"{store._where()}: episode {episode} has no length scale for keyframe detection: "
            f"the spread of its {what} is {spread!r} m"
        )
    return spread


def _check_arrays(agent_pos: np.ndarray, action: np.ndarray, scale: float) -> None:
    if agent_pos.ndim != 2 or agent_pos.shape[1] < 3:
        raise ValueError(f"detect_keyframes: agent_pos must be (T, 13); got {agent_pos.shape}")
    if action.ndim != 2 or action.shape[1] != 10 or len(action) != len(agent_pos):
        raise ValueError(
            f"detect_keyframes: action must be (T={len(agent_pos)}, 10) (position, 6-D rotation,"
            f" finger command); got {action.shape}"
        )
    if not (np.isfinite(scale) and scale > _MIN_SPREAD):
        raise ValueError(f"detect_keyframes: scale={scale!r} must be a positive length (metres)")


def _rest_keyframes(hand: np.ndarray, threshold: float, min_rest: int) -> list[int]:
    """Steps whose action brought the hand to a rest of >= min_rest still steps."""
    still = np.linalg.norm(np.diff(hand, axis=0), axis=1) < threshold  # still[t]: p_t -> p_t+1
    out, t, T = [], 0, len(still)
    while t < T:
        if not still[t]:
            t += 1
            continue
        end = t
        while end < T and still[end]:
            end += 1
        if end - t >= min_rest and t > 0:  # a rest from step 0 on is the start, not a waypoint
            out.append(t - 1)  # p_t is the first still observation: a_{t-1} brought it there
        t = end
    return out


def _rotation_6d_to_matrix(d6: np.ndarray) -> np.ndarray:
    """(T, 6) = [R[:, 0], R[:, 1]] -> (T, 3, 3) by Gram-Schmidt."""
    x = d6[:, :3] / np.linalg.norm(d6[:, :3], axis=1, keepdims=True)
    y = d6[:, 3:] - x * np.sum(x * d6[:, 3:], axis=1, keepdims=True)
    y = y / np.linalg.norm(y, axis=1, keepdims=True)
    return np.stack([x, y, np.cross(x, y)], axis=2)


def _corner_keyframes(action: np.ndarray, tol: float) -> list[int]:
    """Steps k after which the commanded per-step motion changes (k ends a segment): the
    displacement a_{t+1} - a_t, and the rotation increment R_t^T R_{t+1} (constant along a
    geodesic, unlike the 6-D difference); each compared relative to its own size."""
    rot = _rotation_6d_to_matrix(action[:, 3:9])  # (T, 3, 3)
    step_pos = np.diff(action[:, :3], axis=0)  # (T - 1, 3)
    step_rot = (np.swapaxes(rot[:-1], 1, 2) @ rot[1:] - np.eye(3)).reshape(-1, 9)
    out = []
    for d in (step_pos, step_rot):
        into, out_of = np.linalg.norm(d[:-1], axis=1), np.linalg.norm(d[1:], axis=1)
        change = np.linalg.norm(d[1:] - d[:-1], axis=1)
        # a segment ends where it arrives moving (the start of a motion after a hold is not one)
        corner = (change > tol * np.maximum(into, out_of)) & (into > 0)
        out.extend((np.flatnonzero(corner) + 1).tolist())
    return out


def detect_keyframes(
    agent_pos: np.ndarray,
    action: np.ndarray,
    *,
    scale: float,
    rule: KeyframeRule | None = None,
) -> np.ndarray:
    """Keyframes of one episode (see the module docstring) -> (K,) int64 sorted local steps.

    Args:
        agent_pos: (T, 13) world frame (the hand's position is columns 0-2).
        action: (T, 10) world frame (position, 6-D rotation, finger command ±1).
        scale: the scene's length in metres (:func:`episode_scale`); ``rule.rest_speed`` is
            relative to it.
    """
    rule = rule or KeyframeRule()
    agent_pos = np.asarray(agent_pos, dtype=np.float64)
    action = np.asarray(action, dtype=np.float64)
    _check_arrays(agent_pos, action, scale)
    T = len(action)
    kf: list[int] = []
    if rule.gripper:
        closed = action[:, 9] > 0
        change = np.flatnonzero(closed[1:] != closed[:-1]) + 1  # command differs from t - 1
        kf += change.tolist() + (change - 1).tolist()
    if rule.rest_speed > 0:
        kf += _rest_keyframes(agent_pos[:, :3], rule.rest_speed * scale, rule.min_rest)
    if rule.corners is not None:
        kf += _corner_keyframes(action, rule.corners)
    if rule.final_step:
        kf.append(T - 1)
    return np.unique(np.asarray(kf, dtype=np.int64))


def store_keyframes(
    store, *, rule: KeyframeRule | None = None, episodes: Sequence[int] | None = None
) -> list[np.ndarray]:
    """:func:`detect_keyframes` on each episode of ``store`` (all by default) -> a list of
    (K_i,) int64 local steps, the ``meta["keyframes"]`` that :func:`write_store` takes.

    Raises ValueError naming the store and the key when it lacks ``agent_pos`` or ``action``
    (the hand and gripper signals the heuristic needs) or holds them in another layout."""
    for key, width in (("agent_pos", 13), ("action", 10)):
        if key not in store:
            raise ValueError(
                f"{store._where()} has no meta/keyframes and no data/{key} to find them from "
                f"(keyframe detection needs the hand's pose and the gripper command); keys: "
                f"{store.keys()}"
            )
        got = store.spec(key)[1]
        if got != (width,):
            raise ValueError(
                f"{store._where()}: data/{key} is {got} per step; keyframe detection needs "
                f"({width},) (equimanip's layout)"
            )
    eps = range(store.n_episodes) if episodes is None else episodes
    out = []
    for e in eps:
        sl = store.episode_slice(int(e))
        out.append(
            detect_keyframes(
                store["agent_pos"][sl],
                store["action"][sl],
                scale=episode_scale(store, int(e)),
                rule=rule,
            )
        )
    return out


@dataclass(frozen=True)
class KeyframeScore:
    """Detected vs recorded keyframes: one-to-one matches within ±tolerance steps."""

    matched: int
    detected: int
    recorded: int
    tolerance: int

    @property
    def precision(self) -> float:
        return self.matched / self.detected if self.detected else 1.0

    @property
    def recall(self) -> float:
        return self.matched / self.recorded if self.recorded else 1.0


def match_keyframes(
    detected: Sequence[np.ndarray], recorded: Sequence[np.ndarray], *, tolerance: int = 1
) -> KeyframeScore:
    """Score per-episode ``detected`` against ``recorded`` keyframes (lists of local steps).

    Each recorded keyframe matches at most one detected one within ±``tolerance`` steps and
    vice versa (greedy by distance, nearest pairs first)."""
    if len(detected) != len(recorded):
        raise ValueError(
            f"match_keyframes: {len(detected)} detected episodes vs {len(recorded)} recorded"
        )
    if tolerance < 0:
        raise ValueError(f"match_keyframes: {tolerance=} must be >= 0")
    matched = n_det = n_rec = 0
    for det, rec in zip(detected, recorded):
        det, rec = np.asarray(det, np.int64), np.asarray(rec, np.int64)
        n_det, n_rec = n_det + det.size, n_rec + rec.size
        pairs = sorted(
            (abs(int(d) - int(r)), i, j)
            for i, d in enumerate(det)
            for j, r in enumerate(rec)
            if abs(int(d) - int(r)) <= tolerance
        )
        used_d, used_r = set(), set()
        for _, i, j in pairs:
            if i not in used_d and j not in used_r:
                used_d.add(i)
                used_r.add(j)
        matched += len(used_d)
    return KeyframeScore(matched, n_det, n_rec, tolerance)
