"""`table_points=False`: the cloud is cropped above the table, and still maps by g."""

import numpy as np
import torch

from equimanip.envs import make
from equimanip.envs._scene import ABOVE_TABLE_Z
from equimanip.geometry import Sim3


def test_cloud_above_table_is_equivariant():
    g = Sim3.random(
        translation_range=1.0, scale_range=(0.5, 2.0), generator=torch.Generator().manual_seed(3)
    )
    env0 = make("pick_place", seed=2, n_points=256, table_points=False)
    env1 = make("pick_place", seed=2, n_points=256, table_points=False, transform=g)
    with_table = make("pick_place", seed=2, n_points=256)
    pc0 = env0.reset(seed=2)[0]["point_cloud"]
    pc1 = env1.reset(seed=2)[0]["point_cloud"]
    full = with_table.reset(seed=2)[0]["point_cloud"]
    assert pc0[:, 2].min() >= ABOVE_TABLE_Z  # canonical scene: table top is z = 0
    assert full[:, 2].min() < ABOVE_TABLE_Z  # the default keeps the table
    assert len(np.unique(pc0.round(6), axis=0)) == 256  # enough distinct hits for FPS
    s = float(g.scale)
    moved = g.apply_points(torch.from_numpy(pc0).double()).numpy()
    np.testing.assert_allclose(pc1, moved, atol=2e-5 * s, rtol=0)
    for env in (env0, env1, with_table):
        env.close()


def _on_gripper(env, pc: np.ndarray) -> np.ndarray:
    """Mask of cloud points (n, 3) on a gripper geom: re-cast and match by geom id."""
    pts, _, geom = env._sensors.candidates(env.data)
    d = np.linalg.norm(pc[:, None, :3] - pts[None], axis=-1)
    return np.isin(geom[d.argmin(1)], env.gripper_geoms()) & (d.min(1) < 1e-6)


def test_cloud_without_gripper_points_is_equivariant():
    """`gripper_points=False` drops the gripper's own hits (a segmented-out robot) and still
    maps by g; the default keeps them (the gripper starts in view above the table)."""
    g = Sim3.random(
        translation_range=1.0, scale_range=(0.5, 2.0), generator=torch.Generator().manual_seed(5)
    )
    kw = dict(seed=4, n_points=256, table_points=False)
    with_gripper = make("open_drawer", **kw)
    env0 = make("open_drawer", gripper_points=False, **kw)
    env1 = make("open_drawer", gripper_points=False, transform=g, **kw)
    full = with_gripper.reset(seed=4)[0]["point_cloud"]
    pc0 = env0.reset(seed=4)[0]["point_cloud"]
    pc1 = env1.reset(seed=4)[0]["point_cloud"]
    assert len(with_gripper.gripper_geoms()) >= 3  # palm and two fingers
    assert _on_gripper(with_gripper, full).sum() > 0
    env0._sensors._excluded = np.zeros(0, np.int64)  # recast with the gripper visible
    assert _on_gripper(env0, pc0).sum() == 0
    assert len(np.unique(pc0.round(6), axis=0)) == 256
    moved = g.apply_points(torch.from_numpy(pc0).double()).numpy()
    np.testing.assert_allclose(pc1, moved, atol=2e-5 * float(g.scale), rtol=0)
    for env in (with_gripper, env0, env1):
        env.close()


def test_point_colours_are_the_hit_geoms_and_invariant():
    """`point_rgb=True` adds each point's colour (the geom it lies on); the cloud itself is the
    one without colours, and under g the colours stay the same while the points move by g."""
    g = Sim3.random(
        translation_range=1.0, scale_range=(0.5, 2.0), generator=torch.Generator().manual_seed(7)
    )
    kw = dict(seed=6, n_points=256, table_points=False)
    plain = make("open_drawer", **kw)
    env0 = make("open_drawer", point_rgb=True, **kw)
    env1 = make("open_drawer", point_rgb=True, transform=g, **kw)
    obs_plain, obs0, obs1 = (e.reset(seed=6)[0] for e in (plain, env0, env1))
    assert "point_rgb" not in obs_plain
    assert env0.observation_space["point_rgb"].shape == (256, 3)
    np.testing.assert_array_equal(obs0["point_cloud"], obs_plain["point_cloud"])
    rgb = obs0["point_rgb"]
    assert rgb.shape == (256, 3) and rgb.dtype == np.float32
    pts, _, geom = env0._sensors.candidates(env0.data)
    d = np.linalg.norm(obs0["point_cloud"][:, None] - pts[None], axis=-1)
    hit = geom[d.argmin(1)]
    np.testing.assert_allclose(rgb, env0.model.geom_rgba[hit, :3], atol=1e-6)
    handle = env0.model.geom("handle").id
    assert (hit == handle).sum() > 0  # the dark handle is in view, in its own colour
    np.testing.assert_array_equal(obs1["point_rgb"], rgb)
    moved = g.apply_points(torch.from_numpy(obs0["point_cloud"]).double()).numpy()
    np.testing.assert_allclose(obs1["point_cloud"], moved, atol=2e-5 * float(g.scale), rtol=0)
    for env in (plain, env0, env1):
        env.close()
