"""The arrays the viewer draws, from a store: colours, gripper frames, action tracks, and the
inputs it refuses (with the offending value named)."""

import numpy as np
import pytest
import torch
from _view_fakes import episodes, write

from equimanip.data import ReplayStore, write_store
from equimanip.geometry import quaternion_to_matrix, random_rotation_matrix
from equimanip.view import (
    HEIGHT_COLORMAP,
    action_poses,
    check_step,
    episode_scene,
    gripper_poses,
    open_view_store,
    point_colors,
    track_segments,
    wxyz,
)


def test_colours_come_from_point_rgb(store_path):
    store = ReplayStore.open(store_path)
    scene = episode_scene(store, 1)
    rgb = store.episode(1, ["point_rgb"])["point_rgb"]
    assert scene.colored_by == "point_rgb"
    assert scene.colors.dtype == np.uint8 and scene.colors.shape == rgb.shape
    np.testing.assert_array_equal(scene.colors, np.rint(rgb * 255).astype(np.uint8))
    np.testing.assert_array_equal(scene.points, store.episode(1)["point_cloud"])


def test_colours_from_the_clouds_rgb_channels_in_either_range():
    eps, meta = episodes(1, rgb="cloud")
    scene = episode_scene(ReplayStore.from_episodes(eps, meta), 0)
    assert scene.colored_by == "point_cloud[..., 3:6]" and scene.points.shape[-1] == 3
    want = np.rint(eps[0]["point_cloud"][..., 3:] * 255).astype(np.uint8)
    np.testing.assert_array_equal(scene.colors, want)
    # DP3's coloured clouds hold 0..255: read as such, not clipped to white
    colors, _ = point_colors(eps[0]["point_cloud"][..., :3], want.astype(np.float32))
    np.testing.assert_array_equal(colors, want)


def test_colours_fall_back_to_height_over_the_whole_episode():
    eps, meta = episodes(1, rgb="none")
    pc = eps[0]["point_cloud"]
    scene = episode_scene(ReplayStore.from_episodes(eps, meta), 0)
    assert scene.colored_by == "height"
    z = pc[..., 2]
    lo, hi = np.unravel_index(z.argmin(), z.shape), np.unravel_index(z.argmax(), z.shape)
    np.testing.assert_array_equal(scene.colors[lo], HEIGHT_COLORMAP[0].astype(np.uint8))
    np.testing.assert_array_equal(scene.colors[hi], HEIGHT_COLORMAP[-1].astype(np.uint8))
    # the same height has the same colour at every step (one range for the episode)
    table = z == 0.0  # the synthetic table points lie at z = 0 in every step
    assert table[0].any() and table[-1].any()
    assert len(np.unique(scene.colors[table], axis=0)) == 1
    # one range for all steps: a point at z = 0.5 keeps its colour when step 1 reaches higher
    two = np.zeros((2, 3, 3))
    two[:, 1, 2], two[:, 2, 2] = 0.5, [1.0, 2.0]
    colors, _ = point_colors(two)
    np.testing.assert_array_equal(colors[0, 1], colors[1, 1])
    # a mid-height point gets the middle of the colour map
    mid, _ = point_colors(np.array([[0, 0, 0.0], [0, 0, 0.5], [0, 0, 1.0]]))
    np.testing.assert_array_equal(mid[1], HEIGHT_COLORMAP[2].astype(np.uint8))


def test_gripper_frame_is_the_row_major_rotation_of_agent_pos():
    torch.manual_seed(0)
    rots = random_rotation_matrix(5, dtype=torch.float64).numpy()  # (5, 3, 3), not symmetric
    agent = np.concatenate(
        [np.arange(15.0).reshape(5, 3), rots.reshape(5, 9), np.full((5, 1), 0.4)], -1
    )
    pos, rot = gripper_poses(agent)
    np.testing.assert_allclose(pos, agent[:, :3])
    np.testing.assert_allclose(rot, rots, atol=1e-12)  # columns = the gripper's x, y, z axes
    q = wxyz(rot)  # viser's orientation
    np.testing.assert_allclose(quaternion_to_matrix(torch.from_numpy(q)).numpy(), rots, atol=1e-9)
    # a store's slightly non-orthonormal matrix is made a rotation (keeps x, y's plane)
    pos, rot = gripper_poses(agent + np.r_[0, 0, 0, 1e-3, np.zeros(9)])
    np.testing.assert_allclose(
        rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12
    )


def test_scene_poses_follow_agent_pos_and_action(store_path):
    store = ReplayStore.open(store_path)
    ep = store.episode(0)
    scene = episode_scene(store, 0)
    np.testing.assert_allclose(
        scene.gripper_rot, ep["agent_pos"][:, 3:12].reshape(-1, 3, 3), atol=1e-6
    )
    np.testing.assert_allclose(scene.opening, ep["agent_pos"][:, 12])
    pos, rot, finger = action_poses(ep["action"])
    np.testing.assert_allclose(scene.action_pos, ep["action"][:, :3], atol=1e-7)
    np.testing.assert_allclose(rot[:, :, 0], ep["action"][:, 3:6], atol=1e-6)  # R[:, 0]
    np.testing.assert_allclose(rot[:, :, 1], ep["action"][:, 6:9], atol=1e-6)  # R[:, 1]
    np.testing.assert_array_equal(scene.finger_cmd, ep["action"][:, 9])
    assert scene.instruction == store.instructions[0]
    np.testing.assert_array_equal(scene.keyframes, store.keyframes(0))


def test_track_segments():
    p = np.arange(12.0).reshape(4, 3)
    seg = track_segments(p)
    assert seg.shape == (3, 2, 3)
    np.testing.assert_array_equal(seg[:, 0], p[:-1])
    np.testing.assert_array_equal(seg[:, 1], p[1:])
    assert track_segments(p[:1]).shape == (0, 2, 3)


# ------------------------------------------------------------------------- bad input
def test_a_missing_store_is_named(tmp_path):
    missing = tmp_path / "nope.zarr"
    with pytest.raises(ValueError, match="nope.zarr.*does not exist"):
        open_view_store(missing)


def test_a_store_without_point_cloud_is_named(tmp_path):
    eps, meta = episodes(1)
    for ep in eps:
        del ep["point_cloud"], ep["point_rgb"]
    path = write(tmp_path / "state_only.zarr", eps, meta)
    with pytest.raises(ValueError, match=r"state_only\.zarr.*no data/point_cloud"):
        open_view_store(path)


def test_an_episode_out_of_range_is_named(store_path):
    store = open_view_store(store_path)
    with pytest.raises(ValueError, match=r"episode=2 is out of range.*2 episode\(s\), 0\.\.1"):
        episode_scene(store, 2)
    with pytest.raises(ValueError, match="episode=-1"):
        episode_scene(store, -1)


def test_a_step_out_of_range_is_named(store_path):
    scene = episode_scene(open_view_store(store_path), 0)
    with pytest.raises(ValueError, match=r"step=12 is out of range.*12 steps, 0\.\.11"):
        check_step(scene, 12)


def test_a_cloud_or_agent_pos_of_the_wrong_shape_is_named(tmp_path):
    eps, meta = episodes(1)
    eps[0]["agent_pos"] = eps[0]["agent_pos"][:, :7].copy()
    with pytest.raises(ValueError, match=r"agent_pos has shape \(12, 7\)"):
        episode_scene(ReplayStore.from_episodes(eps, meta), 0)
    eps, meta = episodes(1)
    eps[0]["point_cloud"] = eps[0]["point_cloud"][..., :2].copy()
    write_store(tmp_path / "flat.zarr", eps, meta)
    with pytest.raises(ValueError, match=r"flat\.zarr.*point_cloud has steps of shape \(64, 2\)"):
        episode_scene(ReplayStore.open(tmp_path / "flat.zarr"), 0)
