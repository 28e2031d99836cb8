"""The environment API: make(), validation, settings, scene construction, observations."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch

from equimanip.envs import OBS_MODES, TASKS, make, sample_transform
from equimanip.envs.base import check_transform
from equimanip.envs.verify import expert_rollout
from equimanip.geometry import Sim3

ALL = sorted(TASKS)


def test_at_least_six_tasks():
    assert {
        "pick_place",
        "stack_blocks",
        "peg_insert",
        "press_button",
        "open_drawer",
        "slope_store",
    } <= set(TASKS)


def test_bad_input_raises_value_error():
    with pytest.raises(ValueError, match="task"):
        make("juggle")
    with pytest.raises(ValueError, match="setting"):
        make("pick_place", "so4")
    with pytest.raises(ValueError, match="obs_mode"):
        make("pick_place", obs_mode="lidar")
    with pytest.raises(ValueError, match="scale"):
        make("pick_place", transform=Sim3.create(scale=0.0))
    bad = Sim3.create(rotation=torch.eye(3, dtype=torch.float64) * 1.1, check=False)
    with pytest.raises(ValueError, match="orthonormal"):
        make("pick_place", transform=bad)
    refl = Sim3.create(
        rotation=torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)), check=False
    )
    with pytest.raises(ValueError, match="orthonormal"):
        check_transform(refl)
    g32 = sample_transform("se3", 2).to(torch.float32)  # float32 is accepted and projected
    r = check_transform(g32).R
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-15)
    env = make("pick_place", obs_mode="state")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(7))
    with pytest.raises(ValueError, match="action"):
        env.step(np.full(10, np.nan))


@pytest.mark.parametrize("task", ALL)
def test_reset_observation_in_space(task):
    env = make(task, obs_mode="state")
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs), {k: getattr(v, "shape", v) for k, v in obs.items()}
    assert isinstance(obs["instruction"], str) and len(obs["instruction"]) > 5
    assert obs["agent_pos"].shape == (13,)
    np.testing.assert_allclose(obs["gravity"], [0.0, 0.0, -1.0], atol=1e-7)  # canonical: -z
    assert obs["state"].shape == (7 * len(env.object_names),)
    np.testing.assert_allclose(obs["agent_pos"][12], 1.0, atol=0.05)  # fingers start open
    m = env.model
    types = {int(t) for t in m.geom_type}
    allowed = {
        int(mujoco.mjtGeom.mjGEOM_BOX),
        int(mujoco.mjtGeom.mjGEOM_CAPSULE),
        int(mujoco.mjtGeom.mjGEOM_SPHERE),
    }
    assert types <= allowed, types
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    np.testing.assert_allclose(m.opt.timestep, 0.005)
    for cam in env.camera_names:
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, cam) >= 0, cam
    assert len(env.camera_names) >= 4 and "wrist" in env.camera_names


def test_instructions_vary_with_seed():
    env = make("stack_blocks", obs_mode="state")
    seen = {env.reset(seed=s)[0]["instruction"] for s in range(8)}
    assert len(seen) >= 3, seen


def test_settings_draw_transforms():
    eye = torch.eye(4, dtype=torch.float64)
    assert torch.equal(make("pick_place").scene_transform.as_matrix(), eye)
    g = make("pick_place", "se3", seed=4).scene_transform
    torch.testing.assert_close(g.scale, torch.tensor(1.0, dtype=torch.float64))
    assert g.translation.abs().max() <= 1.0
    assert (g.rotation - torch.eye(3, dtype=torch.float64)).abs().max() > 1e-3
    scales = [float(sample_transform("sim3", s).scale) for s in range(40)]
    assert 0.5 <= min(scales) and max(scales) <= 2.0 and max(scales) / min(scales) > 2.0
    h = Sim3.create(translation=torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64), scale=1.5)
    env = make("pick_place", "canonical", transform=h, obs_mode="state")
    env.reset(seed=5)
    torch.testing.assert_close(env.scene_transform.as_matrix(), h.as_matrix())


def test_sim3_scene_scales_every_length_and_keeps_masses():
    s = 1.7
    g = Sim3.create(rotation=sample_transform("se3", 1).rotation, scale=s)
    a = make("peg_insert", seed=2, obs_mode="state").model
    b = make("peg_insert", seed=2, transform=g, obs_mode="state").model
    np.testing.assert_allclose(b.geom_solimp[:, 2], s * a.geom_solimp[:, 2], rtol=1e-12)
    np.testing.assert_allclose(b.geom_size, s * a.geom_size, rtol=1e-12)
    np.testing.assert_allclose(b.geom_margin, s * a.geom_margin)
    np.testing.assert_allclose(b.body_mass, a.body_mass, rtol=1e-12)
    np.testing.assert_allclose(b.body_inertia, s**2 * a.body_inertia, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(b.opt.gravity), 9.81 * s, rtol=1e-12)
    np.testing.assert_allclose(b.jnt_range, s * a.jnt_range, rtol=1e-12)
    np.testing.assert_allclose(b.actuator_gainprm[:, 0], a.actuator_gainprm[:, 0])
    np.testing.assert_array_equal(b.eq_solimp[:, 0], b.eq_solimp[:, 1])  # constant impedance


def test_workspace_bounds_and_transform_helpers():
    env = make("pick_place", "sim3", seed=3, obs_mode="state")
    lo, hi = env.workspace_bounds
    assert np.all(lo < hi)
    x = np.array([0.1, -0.2, 0.3])
    np.testing.assert_allclose(env.transform.inv_point(env.transform.point(x)), x, atol=1e-14)


def test_observation_maps_by_g():
    """agent_pos, gravity and the point cloud of the moved scene are g applied to the canonical."""
    g = sample_transform("sim3", 11)
    a = make("pick_place", seed=1, obs_mode="pc", n_points=256)
    b = make("pick_place", seed=1, transform=g, obs_mode="pc", n_points=256)
    oa, _ = a.reset(seed=1)
    ob, _ = b.reset(seed=1)
    s = float(g.scale)
    pa = torch.from_numpy(oa["agent_pos"]).double()
    torch.testing.assert_close(
        torch.from_numpy(ob["agent_pos"]).double(),
        g.apply_agent_pos(pa),
        atol=1e-5 * max(s, 1.0),
        rtol=1e-5,
    )
    torch.testing.assert_close(  # gravity is a direction: it rotates, never scales or shifts
        torch.from_numpy(ob["gravity"]).double(),
        g.apply_directions(torch.from_numpy(oa["gravity"]).double()),
        atol=1e-6,
        rtol=0,
    )
    assert ob["point_cloud"].shape == (256, 3)
    pc = torch.from_numpy(oa["point_cloud"]).double()
    torch.testing.assert_close(
        torch.from_numpy(ob["point_cloud"]).double(),
        g.apply_points(pc),
        atol=1e-5 * max(s, 1.0),
        rtol=1e-5,
    )


def test_start_noise_moves_the_start_only_and_maps_by_g():
    """`start_noise` σ > 0 starts the gripper at a horizontal canonical offset (|each axis| ≤ 2σ,
    fixed per seed) above the same scene; the offset moves with g; σ = 0 is the fixed start."""
    g = sample_transform("sim3", 5)
    fixed = make("open_drawer", obs_mode="state")
    noisy = make("open_drawer", obs_mode="state", start_noise=0.05)
    moved = make("open_drawer", obs_mode="state", start_noise=0.05, transform=g)
    o0, o1, o2 = (e.reset(seed=4)[0] for e in (fixed, noisy, moved))
    off = noisy.start_offset(4)
    assert off[2] == 0.0 and 0.005 < np.abs(off[:2]).max() <= 0.1
    np.testing.assert_array_equal(fixed.start_offset(4), np.zeros(3))
    np.testing.assert_allclose(o1["agent_pos"][:3], o0["agent_pos"][:3] + off, atol=2e-4)
    np.testing.assert_allclose(o1["agent_pos"][3:], o0["agent_pos"][3:], atol=1e-4)
    np.testing.assert_array_equal(o1["state"], o0["state"])  # the same scene for the seed
    assert not np.allclose(noisy.start_offset(5), off)
    s = float(g.scale)
    torch.testing.assert_close(
        torch.from_numpy(o2["agent_pos"]).double(),
        g.apply_agent_pos(torch.from_numpy(o1["agent_pos"]).double()),
        atol=1e-5 * max(s, 1.0),
        rtol=1e-5,
    )
    for bad in (-0.01, float("nan"), 0.5):
        with pytest.raises(ValueError, match="start_noise"):
            make("open_drawer", obs_mode="state", start_noise=bad)


def test_per_ray_depth_scales_by_s():
    from equimanip.envs.sensors import per_ray_depth

    g = sample_transform("sim3", 12)
    a = make("slope_store", seed=2, obs_mode="state")
    b = make("slope_store", seed=2, transform=g, obs_mode="state")
    cams = ("front", "left", "right")
    ha = per_ray_depth(a.model, a.data, cams, width=16, height=12)
    hb = per_ray_depth(b.model, b.data, cams, width=16, height=12)
    np.testing.assert_array_equal(ha.geom, hb.geom)
    ok = ha.valid
    np.testing.assert_allclose(hb.depth[ok], float(g.scale) * ha.depth[ok], rtol=1e-9)


def test_expert_records_keyframes():
    r = expert_rollout("peg_insert", seed=0)
    names = [n for _, n in r.keyframes]
    for k in ("pre_grasp", "grasp", "lift", "pre_insert", "release"):
        assert k in names, names
    assert r.actions.shape[1] == 10


def test_step_clips_far_targets():
    env = make("pick_place", obs_mode="state")
    env.reset(seed=0)
    p0 = env.data.mocap_pos[0].copy()
    a = np.concatenate([p0 + np.array([5.0, 0, 0]), [1, 0, 0, 0, -1, 0], [-1.0]])
    env.step(a)
    np.testing.assert_allclose(np.linalg.norm(env.data.mocap_pos[0] - p0), 0.1, rtol=1e-9)
    assert math.isfinite(float(env.data.qpos.sum()))


def test_obs_modes_documented():
    assert set(OBS_MODES) == {"state", "pc", "rgb", "full"}
