"""KeyframeController: reaches each keyframe at the expert's speed, scales with the scene,
keeps the keyframe budget, passes the instruction; on a fake arm and on the real benchmark."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from torch import nn

from equimanip.data.collect import collect_episode
from equimanip.data.keyframes import point_spread
from equimanip.envs import Waypoint, make, sample_transform
from equimanip.geometry import Sim3, geodesic_angle, rotation_6d_to_matrix
from equimanip.policies.keyframe_controller import (
    EXPERT_ROT_STEP,
    EXPERT_STEP,
    KeyframeController,
)

R_DOWN = np.diag([1.0, -1.0, -1.0])
START = np.array([0.0, 0.0, 0.3])
CLOUD = np.random.default_rng(0).uniform(-0.3, 0.3, (64, 3))
REF_SPREAD = point_spread(CLOUD)


@dataclass
class _Config:
    obs_keys: tuple[str, ...] = ("point_cloud", "agent_pos")


class ScriptedKeyframes(nn.Module):
    """A keyframe policy that returns known keyframes in order (the last one again after)."""

    def __init__(self, keyframes, **config) -> None:
        super().__init__()
        self.config = _Config(**config)
        self.register_buffer("anchor", torch.zeros(1))
        self.keyframes = [np.asarray(k, np.float32) for k in keyframes]
        self.batches: list[dict] = []
        self.i = 0

    def reset(self) -> None:
        self.i = 0

    def predict_action(self, batch, generator=None):
        self.batches.append(batch)
        k = self.keyframes[min(self.i, len(self.keyframes) - 1)]
        self.i += 1
        return torch.from_numpy(k)[None, None]


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _keyframe(pos, rot, grip) -> np.ndarray:
    return np.concatenate([pos, rot[:, 0], rot[:, 1], [grip]])


class FakeArm:
    """The hand reaches the commanded pose one tick later (as the benchmark's does) and never
    goes below the canonical floor z = 0; the fingers follow the command one tick later. The
    scene is the canonical one moved by ``g``: observations and actions are world frame."""

    def __init__(self, g: Sim3 | None = None, instruction: str | None = "pick up the red block"):
        self.g = g or Sim3.identity()
        self.instruction = instruction
        self.hand = _keyframe(START, R_DOWN, -1.0)  # canonical, (10,)
        self.command = self.hand.copy()

    def obs(self) -> dict:
        pos, rot = self.hand[:3], rotation_6d_to_matrix(torch.from_numpy(self.hand[3:9])).numpy()
        opening = 1.0 if self.hand[9] < 0 else 0.4
        agent = torch.from_numpy(np.concatenate([pos, rot.reshape(9), [opening]]))
        out = {
            "agent_pos": self.g.apply_agent_pos(agent).numpy().astype(np.float32),
            "point_cloud": self.g.apply_points(torch.from_numpy(CLOUD)).numpy().astype(np.float32),
        }
        if self.instruction is not None:
            out["instruction"] = self.instruction
        return out

    def step(self, action: np.ndarray) -> dict:
        self.hand = self.command.copy()
        self.hand[2] = max(self.hand[2], 0.0)
        self.command = self.g.inverse().apply_action(torch.from_numpy(action).double()).numpy()
        return self.obs()


def _run(ctrl: KeyframeController, arm: FakeArm, ticks: int) -> np.ndarray:
    ctrl.reset()
    obs = arm.obs()
    actions = []
    for _ in range(ticks):
        actions.append(ctrl.act(obs))
        obs = arm.step(actions[-1])
    return np.stack(actions)


# three keyframes: move 0.1 m while turning 0.5 rad, close there, lift 0.15 m
GRASP = START + np.array([0.1, 0.0, 0.0])
KEYFRAMES = [
    _keyframe(GRASP, _rot_z(0.5) @ R_DOWN, -1.0),
    _keyframe(GRASP, _rot_z(0.5) @ R_DOWN, 1.0),
    _keyframe(GRASP + np.array([0, 0, 0.15]), _rot_z(0.5) @ R_DOWN, 1.0),
]


def test_constants_are_the_experts():
    assert (EXPERT_STEP, EXPERT_ROT_STEP) == (Waypoint.step, Waypoint.rot_step)


def test_reaches_each_keyframe_at_the_experts_speed():
    policy = ScriptedKeyframes(KEYFRAMES)
    ctrl = KeyframeController(policy, reference_spread=REF_SPREAD, max_keyframes=3)
    actions = _run(ctrl, FakeArm(), 30)
    assert ctrl.n_predictions == 3 and ctrl.scale == pytest.approx(1.0)
    # the first segment: 0.1 m at <= 0.03 m a tick -> 4 equal steps, 0.5 rad turned on the way
    np.testing.assert_allclose(np.diff(actions[:4, 0]), [0.025] * 3, atol=1e-6)
    np.testing.assert_allclose(actions[3], KEYFRAMES[0], atol=1e-6)
    steps = np.linalg.norm(np.diff(actions[:, :3], axis=0), axis=1)
    assert steps.max() <= EXPERT_STEP + 1e-6
    rots = rotation_6d_to_matrix(torch.from_numpy(actions[:, 3:9]).double())
    assert float(geodesic_angle(rots[:-1], rots[1:]).max()) <= EXPERT_ROT_STEP + 1e-6
    # asked for each next keyframe only once the hand is there (the batch it was given)
    for prev, batch in zip(KEYFRAMES, policy.batches[1:]):
        hand = batch["agent_pos"][0, 0].double().numpy()
        assert np.linalg.norm(hand[:3] - prev[:3]) <= 0.005
        assert batch["agent_pos"].shape == (1, 1, 13) and batch["point_cloud"].shape == (
            1,
            1,
            64,
            3,
        )
    # the finger command is the keyframe's for its whole segment; the last target is held
    assert set(actions[:4, 9]) == {-1.0} and actions[-1, 9] == 1.0
    np.testing.assert_allclose(actions[-1], KEYFRAMES[-1], atol=1e-6)


@pytest.mark.parametrize("s", [0.5, 2.0])
def test_motion_scales_with_the_scene(s):
    """g·scene (rotated, moved, scaled by s) -> g·(the canonical commands), tick for tick."""
    rnd = Sim3.random(translation_range=1.0, generator=torch.Generator().manual_seed(5))
    g = Sim3(rnd.rotation, rnd.translation, torch.tensor(s, dtype=torch.float64))
    moved = [g.apply_action(torch.from_numpy(k)).numpy() for k in KEYFRAMES]
    ref = _run(KeyframeController(ScriptedKeyframes(KEYFRAMES), reference_spread=REF_SPREAD),
               FakeArm(), 40)  # fmt: skip
    ctrl = KeyframeController(ScriptedKeyframes(moved), reference_spread=REF_SPREAD)
    got = _run(ctrl, FakeArm(g), 40)
    assert ctrl.scale == pytest.approx(s, rel=1e-6)
    back = g.inverse().apply_action(torch.from_numpy(got).double()).numpy()
    np.testing.assert_allclose(back, ref, atol=1e-5)
    # a controller stepping in metres (scale fixed at 1) takes another number of ticks
    metres = _run(KeyframeController(ScriptedKeyframes(moved), scale=1.0), FakeArm(g), 40)
    first = lambda a: int(np.argmax(np.linalg.norm(a[:, :3] - moved[0][:3], axis=1) < 1e-5))
    assert first(metres) != first(got) == 3


def test_policy_scene_scale_is_used():
    calls = []

    class WithScale(ScriptedKeyframes):
        def scene_scale(self, batch):
            calls.append(batch["point_cloud"].shape)
            return torch.tensor([0.5])

    ctrl = KeyframeController(WithScale(KEYFRAMES))
    actions = _run(ctrl, FakeArm(), 12)
    assert ctrl.scale == 0.5 and calls == [(1, 1, 64, 3)]  # once, on the first frame
    # 0.1 m at 0.015 m a tick: 7 ticks to the first keyframe
    np.testing.assert_allclose(actions[6], KEYFRAMES[0], atol=1e-6)
    assert np.linalg.norm(actions[5, :3] - KEYFRAMES[0][:3]) > 1e-3


def test_keyframe_budget_is_enforced():
    far = _keyframe(START + np.array([0.05, 0, 0]), R_DOWN, -1.0)
    policy = ScriptedKeyframes([far, KEYFRAMES[0]] * 5)
    ctrl = KeyframeController(policy, reference_spread=REF_SPREAD, max_keyframes=3)
    actions = _run(ctrl, FakeArm(), 40)
    assert ctrl.n_predictions == 3 and len(policy.batches) == 3 and ctrl.budget_exhausted
    np.testing.assert_allclose(actions[-15:], np.repeat(far[None], 15, 0), atol=1e-6)
    ctrl.reset()  # a new episode gets a new budget
    assert ctrl.n_predictions == 0 and not ctrl.budget_exhausted and ctrl.keyframes == []


def test_a_blocked_keyframe_is_left_after_max_hold():
    below = _keyframe(np.array([0.0, 0.0, -0.05]), R_DOWN, -1.0)  # under the floor
    policy = ScriptedKeyframes([below, KEYFRAMES[0]])
    ctrl = KeyframeController(policy, reference_spread=REF_SPREAD, max_hold=5)
    actions = _run(ctrl, FakeArm(), 30)
    at_target = np.linalg.norm(actions[:, :3] - below[:3], axis=1) < 1e-6
    arrived = int(np.argmax(at_target))
    held = int(np.argmin(at_target[arrived:]))  # commands of the blocked target in a row
    assert ctrl.n_predictions == 2 and held == 1 + 5  # its arrival, 5 ticks held, then on


def test_instruction_convention():
    policy = ScriptedKeyframes(KEYFRAMES)
    _run(KeyframeController(policy, reference_spread=REF_SPREAD), FakeArm(), 2)
    assert policy.batches[0]["instruction"] == ["pick up the red block"]
    policy = ScriptedKeyframes(KEYFRAMES)
    ctrl = KeyframeController(policy, reference_spread=REF_SPREAD, instruction="open the drawer")
    _run(ctrl, FakeArm(), 2)
    assert policy.batches[0]["instruction"] == ["open the drawer"]
    policy = ScriptedKeyframes(KEYFRAMES)
    _run(KeyframeController(policy, reference_spread=REF_SPREAD), FakeArm(instruction=None), 2)
    assert "instruction" not in policy.batches[0]


def test_bad_input_is_named():
    policy = ScriptedKeyframes(KEYFRAMES)
    with pytest.raises(ValueError, match="needs the scene's scale"):
        KeyframeController(policy)
    with pytest.raises(ValueError, match="step=0"):
        KeyframeController(policy, scale=1.0, step=0)
    with pytest.raises(ValueError, match="max_keyframes=0"):
        KeyframeController(policy, scale=1.0, max_keyframes=0)
    with pytest.raises(ValueError, match="reference_spread=-1"):
        KeyframeController(policy, reference_spread=-1.0)
    ctrl = KeyframeController(policy, reference_spread=REF_SPREAD)
    obs = FakeArm().obs()
    with pytest.raises(ValueError, match="lacks key 'point_cloud'"):
        ctrl.act({k: v for k, v in obs.items() if k != "point_cloud"})
    ctrl.reset()
    bad = dict(obs, agent_pos=np.full(13, np.nan, np.float32))
    with pytest.raises(ValueError, match="'agent_pos' holds NaN"):
        ctrl.act(bad)

    class Chunky(ScriptedKeyframes):
        def predict_action(self, batch, generator=None):
            return torch.zeros(1, 16, 10)

    ctrl = KeyframeController(Chunky(KEYFRAMES), scale=1.0)
    with pytest.raises(ValueError, match=r"returned shape \(1, 16, 10\)"):
        ctrl.act(obs)


# ------------------------------------------------------------------ the real benchmark
def test_expert_keyframes_solve_the_task_in_canonical_and_sim3():
    """An oracle returning the expert's recorded keyframes (and the episode's last step)
    succeeds through the controller, in the canonical scene and the same scene under sim3,
    with the scale taken from the observed point cloud."""
    seed = 3
    s = float(sample_transform("sim3", seed).scale)
    ticks = {}
    for setting in ("canonical", "sim3"):
        env = make("pick_place", setting=setting, obs_mode="pc", n_points=32)
        arrays, info = collect_episode(env, seed)
        if setting == "canonical":
            reference = point_spread(arrays["point_cloud"][0])
        kf = list(info["keyframes"]) + [len(arrays["action"]) - 1]
        policy = ScriptedKeyframes([arrays["action"][k] for k in sorted(set(kf))])
        ctrl = KeyframeController(policy, reference_spread=reference)
        obs, _ = env.reset(seed=seed)
        ctrl.reset()
        t, done = 0, False
        while not done:  # the env truncates at its max_steps
            obs, _, terminated, truncated, _ = env.step(ctrl.act(obs))
            t, done = t + 1, terminated or truncated
        assert env.unwrapped.is_success(), setting
        assert ctrl.n_predictions == len(policy.keyframes)
        ticks[setting] = (t, ctrl.scale)
        env.close()
    assert ticks["sim3"][0] == ticks["canonical"][0]
    assert ticks["sim3"][1] == pytest.approx(s * ticks["canonical"][1], rel=1e-3)
