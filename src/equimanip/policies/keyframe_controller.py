"""KeyframeController: the rollout controller of keyframe policies (EquAct).

A keyframe policy predicts the next waypoint (position, rotation, finger command), not the
next action. The controller moves the commanded gripper pose from the last target to that
keyframe as the benchmark's scripted expert moves between waypoints (envs/expert.py): straight
line in position, geodesic in rotation, both finished on the same control tick, at most
``step`` (scene-scaled) metres and ``rot_step`` radians per tick, the keyframe's finger command
for the whole segment. It then holds the keyframe until the gripper has settled there (the
hand within ``reach_tol`` of it, the fingers no longer moving; at most ``max_hold`` ticks, for a
target that contact blocks) and asks the policy for the next keyframe on that observation, the
one :class:`~equimanip.data.KeyframeDataset` pairs with it. After ``max_keyframes`` predictions
in an episode it holds its last target::

    ctrl = KeyframeController(policy)
    ctrl.reset()
    while not done:
        action = ctrl.act(obs)       # obs: one unbatched frame {key: (...)} + "instruction"
        obs, ... = env.step(action)  # action: (10,) float32, world frame

Lengths (``step``, ``reach_tol``) are canonical metres times the scene's scale, a dimensionless
number fixed on the episode's first observation, so the controller's motion in a scene scaled
by s (``sim3``) is the scaled motion. The scale comes from, in order: ``scale=`` (a number, or
a function of the observation frame); the policy's ``scene_scale(batch) -> (b,)`` (the scale
its own canonicalisation uses, 1 for the training scenes); or ``reference_spread=`` (metres):
the first point cloud's mean distance to its centroid divided by it. The environment's
``scene_scale`` is not used: a controller sees observations only, as on a robot.

Policy interface: ``predict_action(batch, generator) -> (b, 1, 10)`` world frame, with
``batch = {key: (1, 1, ...) for key in config.obs_keys, "instruction": [str]}``: the frame's
``instruction`` (the environment's observation carries it) or the ``instruction=`` override,
as a list of b strings. Keyframe datasets give ``obs/instruction_id`` instead; a policy accepts
either (policies/components/language.py resolves both).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch

from equimanip.data.keyframes import point_spread
from equimanip.geometry import (
    axis_angle_to_matrix,
    geodesic_angle,
    matrix_to_axis_angle,
    rotation_6d_to_matrix,
)

from .components.rollout import frame_tensors, predict_in_eval_mode

__all__ = ["DEFAULT_MAX_KEYFRAMES", "EXPERT_ROT_STEP", "EXPERT_STEP", "KeyframeController"]

# the scripted expert's default speed per 10 Hz control tick (envs.expert.Waypoint.step /
# .rot_step; a test keeps them equal): canonical metres, radians
EXPERT_STEP = 0.03
EXPERT_ROT_STEP = 0.25
# keyframes per episode when the policy's config names none (the tasks need at most 8)
DEFAULT_MAX_KEYFRAMES = 20

Scale = float | Callable[[Mapping[str, Any]], float]


class KeyframeController:
    """Moves to each predicted keyframe at the expert's speed, then asks for the next.

    Args:
        policy: ``config.obs_keys`` and ``predict_action(batch, generator) -> (b, 1, 10)``.
        generator: passed to ``predict_action`` (reproducible rollouts).
        max_keyframes: predictions per episode (default ``config.max_keyframes`` if the
            config has one, else DEFAULT_MAX_KEYFRAMES).
        step, rot_step: the most a segment moves per control tick: canonical metres (times
            the scene's scale) and radians.
        reach_tol, rot_tol: the gripper has reached a keyframe within these (canonical metres
            times the scale; radians), ...
        open_tol: ... and its finger opening ([0, 1]) changed by at most this in the last tick.
        min_hold, max_hold: ticks the keyframe is held before asking for the next one: at
            least / at most (a blocked target: a press, an insertion).
        scale, reference_spread: where the scene's scale comes from (module docstring).
        instruction: overrides the frames' ``instruction`` (e.g. an operator's command).

    Attributes: ``n_predictions`` (this episode), ``keyframes`` (the predicted (10,) actions),
    ``budget_exhausted``, ``scale`` (this episode's, once known).
    """

    def __init__(
        self,
        policy: Any,
        *,
        generator: torch.Generator | None = None,
        max_keyframes: int | None = None,
        step: float = EXPERT_STEP,
        rot_step: float = EXPERT_ROT_STEP,
        reach_tol: float = 0.005,
        rot_tol: float = 0.05,
        open_tol: float = 0.02,
        min_hold: int = 1,
        max_hold: int = 8,
        scale: Scale | None = None,
        reference_spread: float | None = None,
        instruction: str | None = None,
    ) -> None:
        cfg = policy.config
        if max_keyframes is None:
            max_keyframes = int(getattr(cfg, "max_keyframes", DEFAULT_MAX_KEYFRAMES))
        for name, v in (("step", step), ("rot_step", rot_step), ("reach_tol", reach_tol),
                        ("rot_tol", rot_tol), ("open_tol", open_tol)):  # fmt: skip
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"KeyframeController: {name}={v!r} must be a finite number > 0")
        if max_keyframes < 1 or min_hold < 0 or max_hold < max(1, min_hold):
            raise ValueError(
                f"KeyframeController: {max_keyframes=} must be >= 1 and "
                f"{min_hold=} <= {max_hold=} with max_hold >= 1"
            )
        if isinstance(scale, (int, float)) and not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"KeyframeController: scale={scale!r} must be > 0")
        if reference_spread is not None and not (
            math.isfinite(reference_spread) and reference_spread > 0
        ):
            raise ValueError(
                f"KeyframeController: reference_spread={reference_spread!r} must be > 0 metres"
            )
        if scale is None and reference_spread is None and not hasattr(policy, "scene_scale"):
            raise ValueError(
                "KeyframeController needs the scene's scale: a policy with scene_scale(batch), "
                "scale= (a number or a function of the observation), or reference_spread= "
                "(the training scenes' point-cloud spread, metres)"
            )
        self.policy, self.generator = policy, generator
        self.obs_keys = tuple(cfg.obs_keys)
        self.max_keyframes = int(max_keyframes)
        self.step, self.rot_step = float(step), float(rot_step)
        self.reach_tol, self.rot_tol, self.open_tol = float(reach_tol), float(rot_tol), open_tol
        self.min_hold, self.max_hold = int(min_hold), int(max_hold)
        self._scale_source, self.reference_spread = scale, reference_spread
        self.instruction = instruction
        self.reset_state()

    # ---------------------------------------------------------------- episode state
    def reset_state(self) -> None:
        self.scale: float | None = None
        self.n_predictions = 0
        self.keyframes: list[np.ndarray] = []
        self.budget_exhausted = False
        self._pos: np.ndarray | None = None  # commanded pose, world frame (float64)
        self._rot: np.ndarray | None = None
        self._grip = -1.0
        self._segment: list[tuple[np.ndarray, np.ndarray]] = []  # poses still to command
        self._held = 0  # ticks the current keyframe has been held
        self._prev_opening: float | None = None
        self._opening: float | None = None  # the frame between begin_act and end_act

    def reset(self) -> None:
        """Start a new episode: forget the plan, the scale and the count; reset the policy."""
        self.reset_state()
        self.policy.reset()

    # ---------------------------------------------------------------- control
    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """One unbatched frame (``agent_pos`` (13,), the policy's keys, ``instruction``) ->
        action (10,) float32, world frame. A missing key raises ValueError naming it."""
        batch = self.begin_act(obs)
        return self.end_act(None if batch is None else self._predict_batch(batch))

    # ``act`` in two halves, for a caller that runs the prediction itself (the policy server
    # predicts the keyframes of several controllers in one batched forward): ``begin_act``
    # returns the policy's input when a keyframe is due, else None; ``end_act`` takes
    # ``predict_action(batch, generator=self.generator)`` (or None) and returns the action.
    def begin_act(self, obs: Mapping[str, Any]) -> dict[str, Any] | None:
        """Read one frame; the policy's input ``{key: (1, 1, ...), "instruction": [str]}`` if
        the next keyframe is due now, else None."""
        agent = _array(obs, "agent_pos", (13,))
        hand_pos, hand_rot = agent[:3], agent[3:12].reshape(3, 3)
        opening = float(agent[12])
        if self._pos is None:  # the episode's first frame: start from where the hand is
            self.scale = self._measure_scale(obs)
            self._pos, self._rot = hand_pos.copy(), _orthonormal(hand_rot)
        batch = None
        if not self._segment and self._settled(hand_pos, hand_rot, opening):
            if self.n_predictions >= self.max_keyframes:
                self.budget_exhausted = True
            else:
                batch = self._policy_input(obs)
        self._opening = opening
        return batch

    def end_act(self, out: torch.Tensor | None) -> np.ndarray:
        """The action to execute now; ``out`` (1, 1, 10) is the prediction on
        :meth:`begin_act`'s batch (None when it returned None)."""
        if out is not None:
            self._plan(self._keyframe(out))
        self._prev_opening = self._opening
        if self._segment:
            self._pos, self._rot = self._segment.pop(0)
        else:
            self._held += 1
        return _action(self._pos, self._rot, self._grip)

    def _settled(self, hand_pos: np.ndarray, hand_rot: np.ndarray, opening: float) -> bool:
        """Ready for the next keyframe: none predicted yet, or the current one reached."""
        if self.n_predictions == 0:
            return True
        if self._held < self.min_hold:
            return False
        if self._held >= self.max_hold:
            return True
        near = np.linalg.norm(hand_pos - self._pos) <= self.reach_tol * self.scale
        turned = _angle(_orthonormal(hand_rot), self._rot) <= self.rot_tol
        still = self._prev_opening is not None and abs(opening - self._prev_opening) <= (
            self.open_tol
        )
        return bool(near and turned and still)

    def _plan(self, keyframe: np.ndarray) -> None:
        """The segment from the commanded pose to ``keyframe`` (10,), as the expert moves."""
        target_pos = keyframe[:3].astype(np.float64)
        target_rot = rotation_6d_to_matrix(torch.from_numpy(keyframe[3:9].astype(np.float64)))
        rel = matrix_to_axis_angle(torch.from_numpy(self._rot).T @ target_rot)  # body frame
        dist = float(np.linalg.norm(target_pos - self._pos))
        ang = float(rel.norm())
        n = max(
            1,
            math.ceil(dist / (self.step * self.scale) - 1e-6),
            math.ceil(ang / self.rot_step - 1e-6),
        )
        f = torch.arange(1, n + 1, dtype=torch.float64) / n  # (n,)
        rots = torch.from_numpy(self._rot) @ axis_angle_to_matrix(f[:, None] * rel)  # (n, 3, 3)
        rots[-1] = target_rot  # end exactly on the keyframe
        p0 = self._pos
        self._segment = [(p0 + float(fi) * (target_pos - p0), r.numpy()) for fi, r in zip(f, rots)]
        self._segment[-1] = (target_pos, self._segment[-1][1])
        self._grip = float(np.clip(keyframe[9], -1.0, 1.0))
        self._held = 0

    def _policy_input(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        frame = frame_tensors(obs, self.obs_keys, self.policy, "KeyframeController")
        batch: dict[str, Any] = {k: x[None, None] for k, x in frame.items()}  # (1, 1, ...)
        text = self.instruction if self.instruction is not None else obs.get("instruction")
        if text is not None:
            batch["instruction"] = [str(text)]
        return batch

    def _predict_batch(self, batch: dict[str, Any]) -> torch.Tensor:
        return predict_in_eval_mode(self.policy, batch, self.generator)

    def _keyframe(self, out: torch.Tensor) -> np.ndarray:
        if tuple(out.shape) != (1, 1, 10):
            raise ValueError(
                f"KeyframeController: predict_action returned shape {tuple(out.shape)}; a "
                "keyframe policy returns (b=1, 1, 10)"
            )
        keyframe = out[0, 0].detach().to("cpu", torch.float64).numpy()
        if not np.all(np.isfinite(keyframe)):
            raise ValueError(
                f"KeyframeController: the policy predicted a non-finite keyframe {keyframe}"
            )
        self.n_predictions += 1
        self.keyframes.append(keyframe.astype(np.float32))
        return keyframe

    def _measure_scale(self, obs: Mapping[str, Any]) -> float:
        src = self._scale_source
        if callable(src):
            value = float(src(obs))
        elif src is not None:
            value = float(src)
        elif hasattr(self.policy, "scene_scale"):
            batch = {
                k: torch.as_tensor(np.asarray(obs[k]))[None, None]
                for k in self.obs_keys
                if k in obs
            }
            value = float(self.policy.scene_scale(batch)[0])
        else:
            cloud = _array(obs, "point_cloud", None)
            value = point_spread(cloud[:, :3]) / self.reference_spread
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"KeyframeController: the scene's scale is {value!r}; it must be > 0")
        return value


def _array(obs: Mapping[str, Any], key: str, shape: tuple[int, ...] | None) -> np.ndarray:
    if key not in obs:
        raise ValueError(f"KeyframeController: observation lacks key {key!r}; got {sorted(obs)}")
    x = obs[key]
    x = x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)
    x = x.astype(np.float64)
    if shape is not None and x.shape != shape:
        raise ValueError(f"KeyframeController: observation {key!r} must be {shape}; got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"KeyframeController: observation {key!r} holds NaN or inf")
    return x


def _orthonormal(R: np.ndarray) -> np.ndarray:
    """The nearest rotation (float32 observations are orthonormal to ~1e-7 only)."""
    u, _, vt = np.linalg.svd(R)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(geodesic_angle(torch.from_numpy(a), torch.from_numpy(b)))


def _action(pos: np.ndarray, rot: np.ndarray, grip: float) -> np.ndarray:
    return np.concatenate([pos, rot[:, 0], rot[:, 1], [grip]]).astype(np.float32)
