"""``import lerobot --kinematics``: joint positions -> the gripper pose by MuJoCo's forward
kinematics, and the 13-value state that is not a pose refused without it."""

import json

import mujoco
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from equimanip.commands import dataset_import
from equimanip.data import ReplayStore
from equimanip.data.lerobot import read_lerobot

tyro = pytest.importorskip("tyro")

# a slide along x, a hinge about z, a tilted hinge, and a finger slide with a range
ARM = """
<mujoco model="arm">
  <worldbody>
    <body name="base" pos="0 0 0.1">
      <joint name="x" type="slide" axis="1 0 0"/>
      <geom type="sphere" size="0.02"/>
      <body name="link" pos="0 0 0.2">
        <joint name="yaw" type="hinge" axis="0 0 1"/>
        <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.01"/>
        <body name="wrist" pos="0.3 0 0">
          <joint name="pitch" type="hinge" axis="0 1 1"/>
          <geom type="sphere" size="0.01"/>
          <site name="ee" pos="0.05 0.01 -0.02" euler="0.3 0.2 0.1"/>
          <body name="finger" pos="0 0 0">
            <joint name="finger" type="slide" axis="0 1 0" range="0 0.04"/>
            <geom type="box" size="0.005 0.005 0.005"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""

URDF = """<?xml version="1.0"?>
<robot name="two_link">
  <link name="base"><inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01"
    ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="upper"><inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01"
    ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="tool"><inertial><mass value="0.1"/><inertia ixx="0.001" iyy="0.001"
    izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="shoulder" type="revolute"><parent link="base"/><child link="upper"/>
    <origin xyz="0 0 0.3"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1"
    velocity="1"/></joint>
  <joint name="elbow" type="revolute"><parent link="upper"/><child link="tool"/>
    <origin xyz="0.4 0 0"/><axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1"
    velocity="1"/></joint>
</robot>
"""

LENGTHS = (5, 4)


def _dataset(root, state: np.ndarray) -> None:
    """A minimal LeRobot v3 dataset: observation.state (T, W), action (T, 10), two episodes."""
    n, width = state.shape
    rng = np.random.default_rng(2)
    action = (0.1 * rng.standard_normal((n, 10))).astype(np.float32)
    ep = np.repeat([0, 1], LENGTHS)
    frame = np.concatenate([np.arange(k) for k in LENGTHS])
    cols = {
        "observation.state": pa.FixedSizeListArray.from_arrays(
            pa.array(state.astype(np.float32).reshape(-1)), width
        ),
        "action": pa.FixedSizeListArray.from_arrays(pa.array(action.reshape(-1)), 10),
        "timestamp": pa.array((frame / 30).astype(np.float32)),
        "frame_index": pa.array(frame),
        "episode_index": pa.array(ep),
        "index": pa.array(np.arange(n)),
        "task_index": pa.array(np.zeros(n, np.int64)),
    }
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(cols), root / "data/chunk-000/file-000.parquet")
    features = {
        "observation.state": {"dtype": "float32", "shape": [width], "names": None},
        "action": {"dtype": "float32", "shape": [10], "names": None},
    }
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        features[k] = {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1]}
    info = {
        "codebase_version": "v3.0",
        "fps": 30,
        "total_episodes": 2,
        "total_frames": n,
        "features": features,
    }
    (root / "meta").mkdir()
    (root / "meta/info.json").write_text(json.dumps(info))


def _joints(n: int, width: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).uniform(-1, 1, (n, width))
    return q.astype(np.float32).astype(np.float64)  # what the float32 column holds


def _reference(xml_path, q: np.ndarray, site: str = "ee") -> np.ndarray:
    """agent_pos's pose part straight from mj_kinematics: joints written in model order."""
    m = mujoco.MjModel.from_xml_path(str(xml_path))
    d = mujoco.MjData(m)
    out = []
    for row in q:
        d.qpos[: len(row)] = row  # hinge / slide joints only: qpos address = joint order
        mujoco.mj_kinematics(m, d)
        if site in [m.site(i).name for i in range(m.nsite)]:
            out.append(np.concatenate([d.site(site).xpos, d.site(site).xmat]))
        else:
            out.append(np.concatenate([d.body(site).xpos, d.body(site).xmat]))
    return np.asarray(out)


def _import(src, out, *extra) -> int:
    args = tyro.cli(dataset_import.Args, args=["lerobot", str(src), "--out", str(out), *extra])
    return dataset_import.main(args)


@pytest.fixture
def arm(tmp_path):
    path = tmp_path / "arm.xml"
    path.write_text(ARM)
    return path


def test_gripper_joint_of_the_model(arm, tmp_path):
    """State = the model's 4 joints in model order; the finger joint's position / its range is
    the opening; the pose is mj_kinematics' site pose."""
    n = sum(LENGTHS)
    q = _joints(n, 4)
    q[:, 3] = np.linspace(-0.01, 0.05, n)  # beyond the range at both ends: clipped
    q = q.astype(np.float32).astype(np.float64)
    _dataset(tmp_path / "lr", q)
    out = tmp_path / "s.zarr"
    assert _import(tmp_path / "lr", out, "--kinematics", str(arm), "--ee-site", "ee",
                   "--gripper-joint", "finger") == 0  # fmt: skip
    store = ReplayStore.open(out)
    pos = np.asarray(store["agent_pos"])
    assert pos.shape == (n, 13) and pos.dtype == np.float32
    np.testing.assert_allclose(pos[:, :12], _reference(arm, q), atol=1e-6)
    np.testing.assert_allclose(pos[:, 12], np.clip(q[:, 3] / 0.04, 0, 1), atol=1e-6)
    r = pos[:, 3:12].reshape(-1, 3, 3)
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape),
                               atol=1e-5)  # fmt: skip
    kin = store.attrs["kinematics"]
    assert kin["ee_site"] == "ee" and kin["joints"] == ["x", "yaw", "pitch", "finger"]


def test_last_column_is_the_gripper_when_not_a_model_joint(arm, tmp_path):
    """Without --gripper-joint the state is the model's joints + 1: the last column, normalised
    by its smallest and largest value over the dataset, is the opening."""
    n = sum(LENGTHS)
    q = _joints(n, 5, seed=1)
    _dataset(tmp_path / "lr", q)
    episodes, meta = read_lerobot(tmp_path / "lr", kinematics=arm, ee_site="ee")
    pos = np.concatenate([e["agent_pos"] for e in episodes])
    np.testing.assert_allclose(pos[:, :12], _reference(arm, q[:, :4]), atol=1e-6)
    g = q[:, 4]
    np.testing.assert_allclose(pos[:, 12], (g - g.min()) / (g.max() - g.min()), atol=1e-6)
    assert pos[:, 12].min() == 0 and pos[:, 12].max() == pytest.approx(1)
    assert meta["attrs"]["kinematics"]["gripper_joint"] is None


def test_urdf_link_as_the_end_effector(tmp_path):
    path = tmp_path / "two_link.urdf"
    path.write_text(URDF)
    q = _joints(sum(LENGTHS), 3, seed=2)
    _dataset(tmp_path / "lr", q)
    episodes, _ = read_lerobot(tmp_path / "lr", kinematics=path, ee_site="tool")
    pos = np.concatenate([e["agent_pos"] for e in episodes])
    np.testing.assert_allclose(pos[:, :12], _reference(path, q[:, :2], site="tool"), atol=1e-6)


def test_width_that_does_not_fit_the_model_is_refused(arm, tmp_path):
    _dataset(tmp_path / "lr", _joints(sum(LENGTHS), 7))
    out = tmp_path / "s.zarr"
    with pytest.raises(
        ValueError,
        match=r"observation.state has 7 values, arm.xml has 4 joints \(\+1 gripper\).*"
        r"\['x', 'yaw', 'pitch', 'finger'\]",
    ):
        _import(tmp_path / "lr", out, "--kinematics", str(arm), "--ee-site", "ee")
    with pytest.raises(ValueError, match=r"has 7 values, arm.xml has 4 joints \(gripper 'finger'"):
        _import(tmp_path / "lr", out, "--kinematics", str(arm), "--ee-site", "ee",
                "--gripper-joint", "finger")  # fmt: skip
    with pytest.raises(ValueError, match=r"no site or body 'hand' \(--ee-site\)"):
        _import(tmp_path / "lr", out, "--kinematics", str(arm), "--ee-site", "hand")
    with pytest.raises(ValueError, match=r"--gripper-joint 'yaw' .*no range"):
        read_lerobot(tmp_path / "lr", kinematics=arm, ee_site="ee", gripper_joint="yaw")
    assert not out.exists()


def _poses(n: int, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    state = rng.uniform(-0.5, 0.5, (n, 13))
    r, _ = np.linalg.qr(rng.standard_normal((n, 3, 3)))
    state[:, 3:12] = (r * np.sign(np.linalg.det(r))[:, None, None]).reshape(n, 9)
    state[:, 12] = rng.uniform(0, 1, n)
    return state


def test_13_values_that_are_not_a_pose_are_refused(tmp_path):
    """A 13-joint (or any 13-wide non-pose) state is refused naming episode and frame and
    pointing to --kinematics; nothing is written."""
    state = _poses(sum(LENGTHS))
    state[LENGTHS[0] + 2, 3:12] = np.random.default_rng(4).uniform(-1, 1, 9)  # episode 1, frame 2
    _dataset(tmp_path / "lr", state)
    out = tmp_path / "s.zarr"
    with pytest.raises(
        ValueError,
        match=r"observation.state has 13 values per frame but is not a gripper pose.*"
        r"not a rotation at episode 1, frame 2.*--kinematics MODEL.xml\|URDF --ee-site NAME",
    ):
        _import(tmp_path / "lr", out)
    assert not out.exists()


def test_a_mirrored_rotation_is_refused(tmp_path):
    state = _poses(sum(LENGTHS))
    state[0, 3:6] *= -1  # det -1: orthonormal, but a reflection
    _dataset(tmp_path / "lr", state)
    with pytest.raises(ValueError, match=r"not a rotation at episode 0, frame 0 .*det -1"):
        read_lerobot(tmp_path / "lr")


def test_a_valid_13_value_pose_is_still_accepted(tmp_path):
    state = _poses(sum(LENGTHS))
    _dataset(tmp_path / "lr", state)
    out = tmp_path / "s.zarr"
    assert _import(tmp_path / "lr", out) == 0
    np.testing.assert_array_equal(ReplayStore.open(out)["agent_pos"], state.astype(np.float32))


def test_hinge_positions_beyond_two_pi_are_noted(arm, tmp_path):
    """MuJoCo reads radians; a state in degrees is converted as it is, with a note saying so."""
    q = _joints(sum(LENGTHS), 5, seed=5)
    q[:, 1] *= 180  # yaw in degrees
    _dataset(tmp_path / "lr", q)
    notes = []
    read_lerobot(tmp_path / "lr", kinematics=arm, ee_site="ee", notes=notes)
    assert any("['yaw'] go beyond +-2 pi" in n and "radians" in n for n in notes), notes
    assert any("-> agent_pos: the pose of 'ee' in arm.xml" in n for n in notes), notes
