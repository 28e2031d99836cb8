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
