"""Scripted waypoint experts, planned in the canonical frame and mapped by the scene transform.

A task plans a list of `Waypoint`s (canonical frame: TCP position (3,), rotation (3, 3), finger
command ±1) from the object poses read from the simulator and mapped back by g⁻¹. The expert
moves its commanded target toward the next waypoint by at most `step` metres and `rot_step`
radians per control step (canonical units), holds for `hold` steps on arrival, and emits the
action g·(target). Its decisions never depend on measured quantities after planning, so the
expert trajectory in the scene moved by g is g·(canonical trajectory) to solver precision.

Perturbed demonstrations (DART, Laskey et al. 2017): with ``perturb`` > 0 the expert's executed
action (`executed_action`) is its target displaced by a smooth random offset during the
free-space approach, while the recorded action stays the expert's own target; a demonstration
then shows, from states off the clean path, the action that returns to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Waypoint", "WaypointExpert", "rotation_step"]


@dataclass
class Waypoint:
    pos: np.ndarray  # (3,) canonical TCP position, metres
    rot: np.ndarray  # (3, 3) canonical gripper rotation
    grip: float  # finger command for the segment toward this waypoint: +1 close, -1 open
    name: str | None = None  # keyframe name (grasp, lift, pre-insert, ...) or None
    hold: int = 0  # control steps to hold on arrival
    step: float = 0.03  # max translation per control step (canonical m)
    rot_step: float = 0.25  # max rotation per control step (rad)


def _axis_angle(Rm: np.ndarray) -> tuple[np.ndarray, float]:
    """Axis and angle of a rotation; atan2 form (arccos loses ~1e-8 rad near 0)."""
    v = np.array([Rm[2, 1] - Rm[1, 2], Rm[0, 2] - Rm[2, 0], Rm[1, 0] - Rm[0, 1]])
    n = float(np.linalg.norm(v))
    ang = float(np.arctan2(n / 2.0, (np.trace(Rm) - 1.0) / 2.0))
    if ang == 0.0 or n == 0.0 and ang < 1.0:
        return np.array([1.0, 0.0, 0.0]), 0.0
    if n < 1e-6 and ang > 1.0:  # angle ~ pi: axis from the symmetric part
        w, V = np.linalg.eigh((Rm + Rm.T) / 2.0)
        return V[:, np.argmax(w)], ang
    return v / n, ang


def _rodrigues(axis: np.ndarray, ang: float) -> np.ndarray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * k + (1 - np.cos(ang)) * (k @ k)


def rotation_step(Ra: np.ndarray, Rb: np.ndarray, max_angle: float) -> tuple[np.ndarray, bool]:
    """Rotate Ra toward Rb by at most max_angle (geodesic); returns (R, reached)."""
    axis, ang = _axis_angle(Ra.T @ Rb)
    if ang <= max_angle:
        return Rb.copy(), True
    return Ra @ _rodrigues(axis, max_angle), False


class WaypointExpert:
    """Follows canonical waypoints; `act()` returns the world-frame action (10,).

    Attributes: `keyframe` (True on the step whose action reaches a named waypoint),
    `keyframe_name`, `done` (all waypoints reached and held), `executed_action` (the action to
    send this step: `act()`'s, displaced during the approach when ``perturb`` > 0).

    noise: std of a fixed offset on each unnamed waypoint (canonical metres): another path.
    perturb: std of the executed action's approach offset (canonical metres): see the module.
    """

    # the perturbation's correlation per control step (an Ornstein-Uhlenbeck offset that
    # decorrelates over ~5 steps: slow enough for the gripper to follow it)
    PERTURB_RHO = math.exp(-1.0 / 5.0)

    def __init__(
        self,
        env,
        waypoints: list[Waypoint],
        *,
        noise: float = 0.0,
        perturb: float = 0.0,
        seed: int = 0,
    ):
        if noise < 0:
            raise ValueError(f"noise must be >= 0, got {noise}")
        if not perturb >= 0:
            raise ValueError(f"perturb must be >= 0, got {perturb}")
        self.env = env
        self.rng = np.random.default_rng(seed)
        self.waypoints = []
        for w in waypoints:  # small noise on intermediate (unnamed) waypoints only, canonical
            if noise > 0 and w.name is None:
                w = Waypoint(
                    w.pos + self.rng.normal(0.0, noise, 3),
                    w.rot,
                    w.grip,
                    w.name,
                    w.hold,
                    w.step,
                    w.rot_step,
                )
            self.waypoints.append(w)
        # the free-space approach: every segment up to the first named waypoint (perturbed)
        named = [i for i, w in enumerate(self.waypoints) if w.name is not None]
        self.approach_end = named[0] if named else len(self.waypoints) - 1
        self.perturb = float(perturb)
        self.offset = self.rng.normal(0.0, self.perturb, 3) if self.perturb else np.zeros(3)
        self.executed_action: np.ndarray | None = None
        pos, rot = env.canonical_gripper_target()
        self.pos, self.rot, self.grip = pos.copy(), rot.copy(), -1.0
        self.i, self.held, self.j, self.k = 0, 0, 0, 0
        self.keyframe, self.keyframe_name, self.done = False, None, False

    def _start_segment(self) -> None:
        """Fix the segment's step count from its length (robust to rounding at exact multiples)."""
        w = self.waypoints[self.i]
        self.p0, self.r0 = self.pos.copy(), self.rot.copy()
        self.axis, ang = _axis_angle(self.r0.T @ w.rot)
        self.ang = ang
        dist = float(np.linalg.norm(w.pos - self.p0))
        self.k = max(1, math.ceil(dist / w.step - 1e-6), math.ceil(ang / w.rot_step - 1e-6))
        self.j = 0

    def act(self, obs=None) -> np.ndarray:
        """World-frame action (10,) = target position, [R[:, 0], R[:, 1]], finger command."""
        self.keyframe, self.keyframe_name = False, None
        segment = self.i
        if self.i < len(self.waypoints):
            w = self.waypoints[self.i]
            if self.j == 0 and self.held == 0:
                self._start_segment()
            self.grip = w.grip
            if self.j < self.k:
                self.j += 1
                f = self.j / self.k
                if self.j == self.k:
                    self.pos, self.rot = w.pos.copy(), w.rot.copy()
                else:
                    self.pos = self.p0 + f * (w.pos - self.p0)
                    self.rot = self.r0 @ _rodrigues(self.axis, f * self.ang)
                if self.j == self.k and w.name is not None:
                    self.keyframe, self.keyframe_name = True, w.name
            if self.j == self.k:
                if self.held >= w.hold:
                    self.i, self.held, self.j = self.i + 1, 0, 0
                else:
                    self.held += 1
        else:
            self.done = True
        action = self.env.canonical_to_world_action(self.pos, self.rot, self.grip)
        self.executed_action = action
        if self.perturb and segment <= self.approach_end:
            rho = self.PERTURB_RHO
            self.offset = rho * self.offset + math.sqrt(1 - rho * rho) * self.rng.normal(
                0.0, self.perturb, 3
            )
            self.executed_action = self.env.canonical_to_world_action(
                self.pos + self.offset, self.rot, self.grip
            )
        return action
