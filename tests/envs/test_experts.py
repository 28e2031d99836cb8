"""Scripted experts succeed; success detectors do not fire on a do-nothing policy."""

from __future__ import annotations

import numpy as np
import pytest

from equimanip.envs import TASKS, make
from equimanip.envs.verify import expert_rollout, expert_success_rate

ALL = sorted(TASKS)


@pytest.mark.parametrize("task", ALL)
def test_expert_succeeds_one_seed(task):
    r = expert_rollout(task, "canonical", seed=0)
    assert r.success, task


@pytest.mark.parametrize("task", ALL)
def test_idle_policy_does_not_succeed(task):
    env = make(task, obs_mode="state")
    obs, _ = env.reset(seed=0)
    hold = env.canonical_to_world_action(*env.canonical_gripper_target(), -1.0)
    for _ in range(15):
        env.step(hold)
    assert not env.is_success(), task


def test_noisy_expert_and_rate_function():
    r = expert_rollout("pick_place", seed=2, noise=0.003)
    assert r.success
    assert expert_success_rate("press_button", "canonical", [0, 1]) == 1.0
    with pytest.raises(ValueError, match="seeds"):
        expert_success_rate("press_button", "canonical", [])
    with pytest.raises(ValueError, match="noise"):
        make("pick_place", obs_mode="state").expert(noise=-1.0)


@pytest.mark.slow
@pytest.mark.parametrize("setting", ["canonical", "se3", "sim3"])
@pytest.mark.parametrize("task", ALL)
def test_expert_success_ten_seeds(task, setting):
    rate = expert_success_rate(task, setting, range(10))
    np.testing.assert_array_less(0.95 - 1e-9, rate)


@pytest.mark.parametrize("shift", [-0.005, 0.005])
def test_drawer_grasp_is_inside_its_depth_tolerance(monkeypatch, shift):
    """The expert's grasp must not sit at the edge of the depth window in which a grasp opens the
    drawer (a policy that imitates it with ±5 mm of error then fails on one side): measured, the
    window spans the handle's centre to ~3 cm past it, and the expert grasps 1.5 cm past it."""
    from equimanip.envs.tasks import OpenDrawer

    monkeypatch.setattr(OpenDrawer, "GRASP_DEPTH", OpenDrawer.GRASP_DEPTH + shift)
    for seed in (0, 3):
        assert expert_rollout("open_drawer", seed=seed).success, (shift, seed)
