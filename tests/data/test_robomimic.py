"""robomimic hdf5 import: the quaternion convention, the finger opening, absolute actions and their
frame, point clouds from depth + camera_info, and the refusals naming what is missing."""

import json

import h5py
import numpy as np
import pytest
import torch

from equimanip.data import ReplayStore
from equimanip.data.robomimic import RobomimicOptions, backproject, read_robomimic
from equimanip.geometry import matrix_to_quaternion, random_rotation_matrix

T = 6
BASE_POS = np.array([-0.56, 0.0, 0.912])  # a Panda's base in robosuite's Lift
H, W = 4, 5
CAMERA_HEIGHT = 1.5


def _rotations(seed: int, n: int) -> np.ndarray:
    gen = torch.Generator().manual_seed(seed)
    return random_rotation_matrix(n, generator=gen, dtype=torch.float64).numpy()


def _xyzw(rot: np.ndarray) -> np.ndarray:
    wxyz = matrix_to_quaternion(torch.from_numpy(rot)).numpy()
    return np.concatenate([wxyz[..., 1:], wxyz[..., :1]], -1)


def _axis_angle(rot: np.ndarray) -> np.ndarray:
    from equimanip.geometry import matrix_to_axis_angle

    return matrix_to_axis_angle(torch.from_numpy(rot)).numpy()


def _camera_info():
    """A camera 1.5 m above the table looking straight down (OpenCV axes, camera-to-world)."""
    k = [[4.0, 0.0, W / 2], [0.0, 4.0, H / 2], [0.0, 0.0, 1.0]]
    e = np.eye(4)
    e[:3, :3] = np.diag([1.0, -1.0, -1.0])  # z (the view) points down
    e[:3, 3] = [0.0, 0.0, CAMERA_HEIGHT]
    return {
        "agentview": {"intrinsics": k, "extrinsics": e.tolist()},
        "robot0_eye_in_hand": {"intrinsics": k, "extrinsics": np.eye(4).tolist()},
    }


def make_robomimic_file(
    path, *, absolute="actions_abs", depth=True, delta_controller=True, drop_obs=()
):
    """Two demos in robomimic's layout; returns the ground truth per demo."""
    truth = []
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        env = {
            "env_name": "Lift",
            "type": 1,
            "env_kwargs": {
                "robots": ["Panda"],
                "controller_configs": {"type": "OSC_POSE", "control_delta": delta_controller},
            },
        }
        data.attrs["env_args"] = json.dumps(env)
        rng = np.random.default_rng(0)
        for i in range(2):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = T
            rot = _rotations(i, T)
            pos = rng.uniform(-0.2, 0.2, (T, 3)) + [0.0, 0.0, 1.0]
            opening = np.linspace(1.0, 0.25, T)
            qpos = np.stack([0.04 * opening, -0.04 * opening], -1)
            target_rot = _rotations(10 + i, T)
            target_pos = np.concatenate([pos[1:], pos[-1:]]) + rng.normal(0, 0.005, (T, 3))
            grip = np.where(np.arange(T) >= T // 2, 1.0, -1.0)
            obs = {
                "robot0_eef_pos": pos,
                "robot0_eef_quat": _xyzw(rot),
                "robot0_gripper_qpos": qpos,
                "robot0_base_pos": np.tile(BASE_POS, (T, 1)),
                "robot0_base_quat": np.tile([0.0, 0.0, 0.0, 1.0], (T, 1)),
                "robot0_eye_in_hand_image": rng.integers(0, 256, (T, 8, 8, 3), dtype=np.uint8),
                "object": rng.standard_normal((T, 10)),
            }
            if depth:
                obs["agentview_depth"] = np.full((T, H, W, 1), CAMERA_HEIGHT, np.float32)
                obs["agentview_image"] = rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8)
                obs["robot0_eye_in_hand_depth"] = np.ones((T, 8, 8, 1), np.float32)
                g.attrs["camera_info"] = json.dumps(_camera_info())
            for k, v in obs.items():
                if k not in drop_obs:
                    g.create_dataset(f"obs/{k}", data=v)
            g.create_dataset("actions", data=rng.uniform(-1, 1, (T, 7)))  # delta OSC
            if absolute == "actions_abs":  # in the robot base frame, as robomimic writes it
                act = np.concatenate(
                    [target_pos - BASE_POS, _axis_angle(target_rot), grip[:, None]], -1
                )
                g.create_dataset("actions_abs", data=act)
            elif absolute == "datagen_info":
                pose = np.tile(np.eye(4), (T, 1, 1))
                pose[:, :3, :3], pose[:, :3, 3] = target_rot, target_pos
                g.create_dataset("datagen_info/target_pose", data=pose)
                g.create_dataset("datagen_info/gripper_action", data=grip[:, None])
            truth.append(
                dict(pos=pos, rot=rot, opening=opening, tpos=target_pos, trot=target_rot, grip=grip)
            )
        f.create_dataset("mask/train", data=np.array([b"demo_1"]))
    return truth


def test_mapping_quaternion_opening_and_base_frame(tmp_path):
    path = tmp_path / "lift.hdf5"
    truth = make_robomimic_file(path)
    episodes, meta, notes = read_robomimic(path)
    assert len(episodes) == 2 and meta["attrs"]["action_source"] == "actions_abs"
    assert meta["attrs"]["action_frame"] == "base" and meta["attrs"]["task"] == "Lift"
    for ep, tr in zip(episodes, truth):
        agent, action = ep["agent_pos"], ep["action"]
        assert agent.shape == (T, 13) and action.shape == (T, 10) and agent.dtype == np.float32
        np.testing.assert_allclose(agent[:, :3], tr["pos"], atol=1e-6)
        # xyzw read as xyzw: the rotation matrix comes back (w-first would scramble it)
        np.testing.assert_allclose(agent[:, 3:12].reshape(T, 3, 3), tr["rot"], atol=1e-6)
        np.testing.assert_allclose(agent[:, 12], tr["opening"], atol=1e-6)
        # the base-frame target moved to the world frame; 6-D = [R[:,0], R[:,1]]
        np.testing.assert_allclose(action[:, :3], tr["tpos"], atol=1e-6)
        np.testing.assert_allclose(action[:, 3:6], tr["trot"][:, :, 0], atol=1e-6)
        np.testing.assert_allclose(action[:, 6:9], tr["trot"][:, :, 1], atol=1e-6)
        np.testing.assert_array_equal(action[:, 9], tr["grip"])
        np.testing.assert_array_equal(ep["gravity"], np.tile([0.0, 0.0, -1.0], (T, 1)))
        assert ep["wrist_rgb"].shape == (T, 8, 8, 3) and ep["wrist_rgb"].dtype == np.uint8
    assert any("eye_in_hand" in n for n in notes)  # the moving camera is not fused


def test_quaternion_convention_is_xyzw(tmp_path):
    """A rotation of 90 degrees about z, written x, y, z, w = (0, 0, sin 45, cos 45)."""
    path = tmp_path / "lift.hdf5"
    make_robomimic_file(path)
    s = np.sqrt(0.5)
    with h5py.File(path, "r+") as f:
        f["data/demo_0/obs/robot0_eef_quat"][...] = np.tile([0.0, 0.0, s, s], (T, 1))
    episodes, _, _ = read_robomimic(path)
    rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(episodes[0]["agent_pos"][0, 3:12].reshape(3, 3), rz, atol=1e-6)


def test_point_cloud_from_depth(tmp_path):
    path = tmp_path / "lift.hdf5"
    make_robomimic_file(path)
    episodes, meta, _ = read_robomimic(path, RobomimicOptions(n_points=8, point_rgb=True))
    pc, rgb = episodes[0]["point_cloud"], episodes[0]["point_rgb"]
    assert (
        pc.shape == (T, 8, 3)
        and rgb.shape == (T, 8, 3)
        and meta["attrs"]["cameras"] == ["agentview"]
    )
    np.testing.assert_allclose(pc[..., 2], 0.0, atol=1e-6)  # every pixel sees the table, z = 0
    # the image footprint at 1.5 m: x in +-(W/2) * 1.5 / 4, y in +-(H/2) * 1.5 / 4
    assert np.abs(pc[..., 0]).max() <= W / 2 * CAMERA_HEIGHT / 4 + 1e-6
    assert np.abs(pc[..., 1]).max() <= H / 2 * CAMERA_HEIGHT / 4 + 1e-6
    assert (rgb >= 0).all() and (rgb <= 1).all()


def test_backproject_pixel_centres():
    k = np.array([[2.0, 0, 1.0], [0, 2.0, 1.0], [0, 0, 1]])
    pts = backproject(np.full((2, 2), 2.0), k, np.eye(4))  # camera frame = world frame
    # pixel (0, 0)'s centre (0.5, 0.5) is 0.5 px left of and above cx, cy = 1: x = y = -0.5
    np.testing.assert_allclose(pts[0], [-0.5, -0.5, 2.0])
    np.testing.assert_allclose(pts[3], [0.5, 0.5, 2.0])


def test_mask_and_datagen_info(tmp_path):
    path = tmp_path / "mg.hdf5"
    truth = make_robomimic_file(path, absolute="datagen_info", depth=False)
    episodes, meta, notes = read_robomimic(path, RobomimicOptions(mask="train"))
    assert meta["attrs"]["demos"] == ["demo_1"] and meta["attrs"]["action_frame"] == "world"
    np.testing.assert_allclose(episodes[0]["action"][:, :3], truth[1]["tpos"], atol=1e-6)
    assert "point_cloud" not in episodes[0]
    assert any(n.startswith("no point cloud") for n in notes)


def test_delta_only_file_refused(tmp_path):
    path = tmp_path / "delta.hdf5"
    make_robomimic_file(path, absolute=None)
    with pytest.raises(ValueError, match=r"no absolute actions.*only delta actions.*actions_abs"):
        read_robomimic(path)
    # a file whose controller records absolute control reads its `actions` ...
    make_robomimic_file(path, absolute=None, delta_controller=False)
    # ... but these are random numbers, not targets near the gripper: the frame check says so
    with pytest.raises(
        ValueError, match=r"'actions' target positions are on median .* not absolute"
    ):
        read_robomimic(path)


def test_wrong_frame_and_missing_base_refused(tmp_path):
    path = tmp_path / "lift.hdf5"
    make_robomimic_file(path, drop_obs=("robot0_base_pos",))
    with pytest.raises(
        ValueError, match=r"robot base frame but demo_0 has no obs/robot0_base_pos.*--base-pose"
    ):
        read_robomimic(path)
    episodes, _, _ = read_robomimic(path, RobomimicOptions(base_pose="-0.56,0,0.912"))
    assert episodes[0]["action"].shape == (T, 10)
    with pytest.raises(ValueError, match=r"on median 1\.\d+ m .*--action-frame base"):
        read_robomimic(path, RobomimicOptions(action_frame="world"))


def test_missing_obs_and_bad_gripper_named(tmp_path):
    path = tmp_path / "lift.hdf5"
    make_robomimic_file(path, drop_obs=("robot0_gripper_qpos",))
    with pytest.raises(ValueError, match=r"demo_0 lacks obs \['robot0_gripper_qpos'\]"):
        read_robomimic(path)
    make_robomimic_file(path)
    with pytest.raises(ValueError, match=r"outside \[0, 1\]: set --gripper-width"):
        read_robomimic(path, RobomimicOptions(gripper_width=0.04))
    with pytest.raises(ValueError, match=r"camera 'frontview' needs obs/frontview_depth"):
        read_robomimic(path, RobomimicOptions(cameras="frontview"))
    with pytest.raises(ValueError, match="has no mask/valid"):
        read_robomimic(path, RobomimicOptions(mask="valid"))
    (tmp_path / "x.hdf5").write_text("not hdf5")
    with pytest.raises(ValueError, match="is not an hdf5 file"):
        read_robomimic(tmp_path / "x.hdf5")


def test_cli_import_then_equibot_dataset(tmp_path):
    """`equimanip import robomimic` writes a store equibot builds its dataset from."""
    tyro = pytest.importorskip("tyro")
    from equimanip.commands import dataset_import
    from equimanip.commands.train import build_policy_config
    from equimanip.policies import make_policy

    path = tmp_path / "lift.hdf5"
    make_robomimic_file(path)
    out = tmp_path / "lift.zarr"
    argv = ["robomimic", str(path), "--out", str(out), "--n-points", "16", "--mask", "train"]
    assert dataset_import.main(tyro.cli(dataset_import.Args, args=argv)) == 0
    store = ReplayStore.open(out)
    assert store.n_episodes == 1 and store.keys() == [
        "action",
        "agent_pos",
        "gravity",
        "point_cloud",
        "wrist_rgb",
    ]
    policy = make_policy(build_policy_config("equibot", "tiny", ("horizon=4", "n_action_steps=2")))
    assert len(policy.make_dataset(store)) > 0


def _flip_in_file(path, offset: int, mask: int) -> None:
    raw = bytearray(path.read_bytes())
    raw[offset] ^= mask
    path.write_bytes(bytes(raw))


def test_damaged_hdf5_is_refused_by_name(tmp_path):
    """A flipped byte inside a dataset imported with exit 0 (agent_pos z 0.816 -> 0.566 in the
    report). Where the file has HDF5's own check (a fletcher32 checksum per chunk), its failure
    names the demo and dataset; without one, an exponent bit flipped into a coordinate of
    1e307 m (inf once in float32) is refused by the coordinate check (±1e3 m), naming key,
    episode and step."""
    from equimanip.commands import dataset_import
    from equimanip.commands.dataset import ImportRobomimic

    path = tmp_path / "lift.hdf5"
    make_robomimic_file(path)
    with h5py.File(path, "r+") as f:  # demo_1's positions with fletcher32, chunked
        obs = f["data/demo_1/obs"]
        pos = obs["robot0_eef_pos"][()]
        del obs["robot0_eef_pos"]
        obs.create_dataset("robot0_eef_pos", data=pos, chunks=(T, 3), fletcher32=True)
    with h5py.File(path, "r") as f:
        info = f["data/demo_1/obs/robot0_eef_pos"].id.get_chunk_info(0)
        plain = f["data/demo_0/obs/robot0_eef_pos"].id.get_offset()  # contiguous float64
    checked = tmp_path / "checked.hdf5"
    checked.write_bytes(path.read_bytes())
    _flip_in_file(checked, info.byte_offset + 20, 0x04)
    with pytest.raises(ValueError, match=r"demo_1/robot0_eef_pos cannot be read .*damaged"):
        read_robomimic(checked)
    _flip_in_file(path, plain + 2 * 3 * 8 + 7, 0x40)  # step 2, x: the exponent's top bit
    out = tmp_path / "s.zarr"
    with pytest.raises(
        ValueError, match=r"key 'agent_pos' holds the coordinate -?inf at episode 0, step 2"
    ):
        dataset_import.main(ImportRobomimic(src=path, out=out))
    assert not out.exists()
