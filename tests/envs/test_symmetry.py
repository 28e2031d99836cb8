"""The scene symmetry is exact: the expert in g·scene follows g·(canonical trajectory).

Fast version: one se3 and one sim3 element per task, whole episodes. The acceptance version
(>= 10 elements per setting) is `@pytest.mark.slow` and `verify.symmetry_report`.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from equimanip.envs import TASKS
from equimanip.envs.base import sample_transform
from equimanip.envs.verify import SCENE_SIZE, expert_rollout, symmetry_report, trajectory_deviation
from equimanip.geometry import Sim3

ALL = sorted(TASKS)


@pytest.mark.parametrize("task", ALL)
def test_expert_trajectory_is_equivariant(task):
    ref = expert_rollout(task, "canonical", seed=1)
    assert ref.success, task
    for setting, tol in (("se3", 1e-6), ("sim3", 1e-5 * SCENE_SIZE)):
        g = sample_transform(setting, 77 + len(task))
        moved = expert_rollout(task, setting, seed=1, transform=g)
        dev = trajectory_deviation(ref, moved)
        assert dev["same_length"] and dev["steps"] > 20, dev
        assert dev["objects"] < tol and dev["gripper"] < tol, (task, setting, dev)
        assert moved.success
        assert [n for _, n in moved.keyframes] == [n for _, n in ref.keyframes]
        # actions map by g as well
        torch.testing.assert_close(
            torch.from_numpy(moved.actions),
            g.apply_action(torch.from_numpy(ref.actions)),
            atol=1e-7 * max(float(g.scale), 1.0),
            rtol=1e-7,
        )


def test_deviation_detects_a_wrong_transform():
    g = sample_transform("se3", 5)
    ref = expert_rollout("pick_place", seed=0)
    moved = expert_rollout("pick_place", "se3", seed=0, transform=g)
    wrong = Sim3.create(
        g.rotation, g.translation + torch.tensor([0.0, 0.0, 1e-3], dtype=torch.float64)
    )
    moved.transform = wrong
    assert trajectory_deviation(ref, moved)["objects"] > 5e-4


def test_symmetry_report_validates_and_reports():
    with pytest.raises(ValueError, match="setting"):
        symmetry_report("pick_place", 1, "canonical")
    with pytest.raises(ValueError, match="n"):
        symmetry_report("pick_place", 0, "se3")
    r = symmetry_report("open_drawer", 1, "sim3", max_steps=25)
    assert r["passed"], r
    assert set(r) >= {"max_objects", "max_gripper", "relative", "per_g", "passed"}


@pytest.mark.slow
@pytest.mark.parametrize("setting", ["se3", "sim3"])
@pytest.mark.parametrize("task", ALL)
def test_symmetry_ten_elements(task, setting):
    r = symmetry_report(task, 10, setting)
    assert r["passed"], (r["max_objects"], r["max_gripper"], r["per_g"])
    assert np.isfinite(r["relative"])


@pytest.mark.parametrize("task", ["open_drawer", "pick_place"])
def test_perturbed_expert_keeps_its_actions_and_its_symmetry(task):
    """DART demonstrations: the executed action is displaced during the approach, the recorded
    one is the clean expert's; the displaced trajectory still maps by g."""
    clean = expert_rollout(task, "canonical", seed=1)
    ref = expert_rollout(task, "canonical", seed=1, perturb=0.03)
    assert ref.success, task
    n = min(len(clean.actions), len(ref.actions))
    np.testing.assert_array_equal(ref.actions[:n], clean.actions[:n])
    approach = ref.keyframes[0][0]  # the step reaching the first named waypoint
    off = np.linalg.norm(ref.gripper[1 : approach + 1] - clean.gripper[1 : approach + 1], axis=1)
    assert off.max() > 0.01, off  # the gripper really left the clean path
    late = ref.keyframes[2][0]  # from the grasp on, the executed action is the recorded one
    np.testing.assert_allclose(ref.gripper[late + 1], clean.gripper[late + 1], atol=2e-3)
    g = sample_transform("sim3", 3)
    moved = expert_rollout(task, "sim3", seed=1, transform=g, perturb=0.03)
    dev = trajectory_deviation(ref, moved)
    assert dev["gripper"] < 1e-5 * SCENE_SIZE and dev["objects"] < 1e-5 * SCENE_SIZE, dev


def test_perturb_must_be_non_negative():
    from equimanip.envs import make

    with pytest.raises(ValueError, match="perturb"):
        make("pick_place", obs_mode="state").expert(perturb=-0.01)
    with pytest.raises(ValueError, match="perturb"):
        make("pick_place", obs_mode="state").expert(perturb=float("nan"))
