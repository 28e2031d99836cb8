"""The tilt setting: the workspace moved by a tilting rigid g while gravity stays world -z."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from equimanip.envs import SETTINGS, TILT_MAX_DEG, make, parse_setting, sample_transform
from equimanip.envs.verify import at_rest_motion, expert_rollout, trajectory_deviation


def _tilt_deg(g) -> float:
    return math.degrees(math.acos(float(g.rotation[2, 2].clamp(-1, 1))))


def test_tilt_is_a_listed_setting_with_a_parsed_angle():
    assert "tilt" in SETTINGS
    assert parse_setting("tilt").tilt_deg is None and parse_setting("tilt").world_gravity
    assert parse_setting("tilt:30").tilt_deg == 30.0
    assert parse_setting("tilt:7.5").tilt_deg == 7.5
    assert not parse_setting("se3").world_gravity and not parse_setting("sim3").world_gravity


@pytest.mark.parametrize(
    "name,match",
    [
        ("bogus", "'bogus'"),
        ("se3:10", "'se3:10'"),
        ("tilt:abc", "'abc'"),
        ("tilt:-5", "'-5'"),
        ("tilt:200", "'200'"),
        ("tilt:nan", "'nan'"),
        ("tilt:", "''"),
    ],
)
def test_bad_setting_names_are_named(name, match):
    with pytest.raises(ValueError, match=match):
        parse_setting(name)
    with pytest.raises(ValueError, match="setting"):
        make("pick_place", name)


def test_tilt_angle_is_uniform_up_to_its_maximum_with_any_yaw():
    angles, azimuths = [], []
    for seed in range(300):
        g = sample_transform("tilt", seed)
        R = g.rotation
        assert torch.allclose(R.T @ R, torch.eye(3, dtype=R.dtype), atol=1e-12)
        assert float(g.scale) == 1.0 and float(g.translation.abs().max()) <= 1.0
        angles.append(_tilt_deg(g))
        azimuths.append(math.atan2(float(R[1, 0]), float(R[0, 0])))  # where g sends +x
    angles = np.array(angles)
    assert angles.max() <= TILT_MAX_DEG + 1e-9 and angles.min() >= 0.0
    # uniform on [0, max]: each third of the range holds about a third of the draws
    counts = np.histogram(angles, bins=3, range=(0.0, TILT_MAX_DEG))[0]
    assert counts.min() > 70, counts
    assert np.histogram(azimuths, bins=4, range=(-math.pi, math.pi))[0].min() > 50


def test_fixed_tilt_keeps_the_seeds_yaw_and_translation():
    """tilt:DEG changes only the angle: the tilt axis, the yaw and the translation of a seed are
    the same at every angle (a curve over angles moves the same scenes further)."""
    for seed in (0, 5):
        gs = {d: sample_transform(f"tilt:{d}", seed) for d in (0, 10, 30, 45)}
        for d, g in gs.items():
            assert abs(_tilt_deg(g) - d) < 1e-9
            assert torch.equal(g.translation, gs[0].translation)
        # at 0° g is the yaw alone; the tilt axis (horizontal, fixed by the seed) is kept by R
        axis = torch.linalg.cross(torch.tensor([0.0, 0, 1], dtype=torch.float64),
                                  gs[30].rotation[:, 2])  # fmt: skip
        axis = axis / axis.norm()
        for d in (10, 45):
            ax = torch.linalg.cross(torch.tensor([0.0, 0, 1], dtype=torch.float64),
                                    gs[d].rotation[:, 2])  # fmt: skip
            assert torch.allclose(ax / ax.norm(), axis, atol=1e-12)


def test_gravity_stays_world_down_while_the_scene_tilts():
    tilt = make("pick_place", "tilt:30", seed=2, obs_mode="state")
    se3 = make("pick_place", "se3", seed=2, obs_mode="state")
    obs, _ = tilt.reset(seed=2)
    assert np.allclose(tilt.model.opt.gravity, [0.0, 0.0, -9.81])
    assert np.allclose(obs["gravity"], [0.0, 0.0, -1.0])
    R = tilt.transform.R
    assert abs(math.degrees(math.acos(R[2, 2])) - 30.0) < 1e-9
    # se3 turns gravity with the scene
    assert np.allclose(se3.model.opt.gravity, se3.transform.R @ np.array([0, 0, -9.81]))


def test_same_seed_same_canonical_variation():
    for task in ("pick_place", "slope_store"):
        can = make(task, "canonical", seed=4, obs_mode="state")
        tilt = make(task, "tilt", seed=4, obs_mode="state")
        assert can.instruction == tilt.instruction
        assert repr(can.variation) == repr(tilt.variation)


def test_no_tilt_is_an_exact_scene_symmetry():
    """tilt:0 is a yaw and a translation: g keeps world -z, so world gravity is g·gravity and
    the expert's trajectory is g·(canonical trajectory) to solver precision."""
    ref = expert_rollout("pick_place", "canonical", seed=1)
    moved = expert_rollout("pick_place", "tilt:0", seed=1)
    dev = trajectory_deviation(ref, moved)
    assert dev["same_length"] and max(dev["objects"], dev["gripper"]) < 1e-6, dev
    assert ref.success and moved.success


@pytest.mark.parametrize("task", ["pick_place", "slope_store", "press_button"])
def test_first_tilted_observation_is_g_canonical_up_to_the_at_rest_motion(task):
    """At 15°: the gripper pose is g·(canonical) to 1e-6 m; objects differ only by how they
    settled under world gravity (measured: < 1.5 mm); the ray-cast hits are g·(canonical
    hits) exactly except on those objects and their shadows."""
    seed, setting = 3, "tilt:15"
    can = make(task, "canonical", seed=seed, n_points=256)
    tilt = make(task, setting, seed=seed, n_points=256)
    oc, _ = can.reset(seed=seed)
    ot, _ = tilt.reset(seed=seed)
    g = tilt.transform
    a = oc["agent_pos"].astype(np.float64)
    ga = np.concatenate([g.point(a[:3]), (g.R @ a[3:12].reshape(3, 3)).ravel(), a[12:]])
    assert np.abs(ga - ot["agent_pos"]).max() < 1e-6
    motion = at_rest_motion(task, setting, seed)
    assert 1e-5 < motion["vs_canonical"] < 1.5e-3, motion
    assert motion["settle"] < 3e-3, motion
    hits_c = torch.from_numpy(g.point(can._sensors.candidates(can.data)[0]))
    hits_t = torch.from_numpy(tilt._sensors.candidates(tilt.data)[0])
    nearest = torch.cdist(hits_t, hits_c).min(dim=1).values
    assert float((nearest < 1e-6).double().mean()) > 0.98


def test_at_rest_motion_is_zero_in_the_exact_settings():
    for setting in ("se3", "sim3"):
        m = at_rest_motion("pick_place", setting, 2)
        assert m["vs_canonical"] < 1e-8, (setting, m)


def test_gravity_observation_as_the_workspace_down_axis():
    """gravity_obs="workspace": the observation is g·(-z), the physics keeps world gravity; in
    se3 both choices give the same observation."""
    tilt = make("pick_place", "tilt:30", seed=2, obs_mode="state", gravity_obs="workspace")
    obs, _ = tilt.reset(seed=2)
    assert np.allclose(obs["gravity"], -tilt.transform.R[:, 2], atol=1e-7)
    assert np.allclose(tilt.model.opt.gravity, [0.0, 0.0, -9.81])
    se3 = [make("pick_place", "se3", seed=2, obs_mode="state", gravity_obs=k) for k in
           ("world", "workspace")]  # fmt: skip
    o1, o2 = (e.reset(seed=2)[0]["gravity"] for e in se3)
    assert np.allclose(o1, o2, atol=1e-7)
    with pytest.raises(ValueError, match="gravity_obs.*'imu'"):
        make("pick_place", "tilt", gravity_obs="imu")
