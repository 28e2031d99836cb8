"""The wrist image is invariant under the scene's motion: camera, scene and light move together.

Measured 2026-12-17 (seed 3, the transforms of seed 11, steps 0-30 of the expert, open_drawer
and press_button every 5 steps): almost every frame equal to within 1 grey level of 255; in 4 of
28 frames 3-6 of the 21,168 channel values (<= 0.03%) differ by up to 69 levels — edge pixels
whose centre an object boundary crosses, flipped by OpenGL's float32 vertex transforms of the
moved scene (the simulated state agrees to ~1e-13 m). So E3Flow's image branch, which enters
only the invariant (type-0) channels, keeps the policy equivariant on this benchmark up to
those edge pixels.
"""

from __future__ import annotations

import numpy as np
import pytest

from equimanip.envs import TASKS, make
from equimanip.envs.base import sample_transform


def _frames(task, setting, transform, steps=(0, 15, 30)):
    env = make(task, setting, seed=3, obs_mode="rgb", transform=transform)
    obs, _ = env.reset(seed=3)
    ex = env.expert()
    frames = {0: obs["wrist_rgb"].astype(np.int16)}
    for t in range(1, max(steps) + 1):
        ex.act()
        obs, *_ = env.step(ex.executed_action)
        if t in steps:
            frames[t] = obs["wrist_rgb"].astype(np.int16)
    return frames


@pytest.mark.parametrize("task", sorted(TASKS))
def test_wrist_rgb_is_invariant_under_se3_and_sim3(task):
    ref = _frames(task, "canonical", None)
    assert all(f.std() > 5 for f in ref.values()), "a blank image would make this vacuous"
    for setting in ("se3", "sim3"):
        moved = _frames(task, setting, sample_transform(setting, 11))
        for t, f in ref.items():
            diff = np.abs(moved[t] - f)
            flipped = float((diff > 2).mean())  # edge pixels; everything else within 2 levels
            assert flipped <= 1e-3 and diff.mean() < 0.05, (task, setting, t, flipped)


def test_the_comparison_sees_a_moved_camera():
    # the check is not blind: one expert step of the gripper changes the image a lot
    f = _frames("pick_place", "canonical", None, steps=(0, 15))
    assert np.abs(f[15] - f[0]).mean() > 1.0
