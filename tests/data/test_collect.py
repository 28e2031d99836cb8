"""`equimanip collect`: layout of the written store, append, interruption, failed episodes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from equimanip.commands.collect import Args, main
from equimanip.data import collect as collect_mod
from equimanip.data.store import ReplayStore

TASK = "pick_place"


def _args(out: Path, **kw) -> Args:
    base = dict(task=TASK, episodes=2, out=out, n_points=64, wrist_rgb=False, progress=False)
    base.update(kw)
    return Args(**base)


@pytest.fixture(scope="module")
def store2(tmp_path_factory) -> Path:
    """Two real expert episodes (with wrist RGB), collected once for the module."""
    out = tmp_path_factory.mktemp("collect") / "demo.zarr"
    assert main(_args(out, wrist_rgb=True)) == 0
    return out


def test_layout_keys_shapes_dtypes(store2: Path) -> None:
    assert (store2 / ".zgroup").exists()  # zarr_format=2: readable by zarr 2
    root = zarr.open_group(str(store2), mode="r")
    ends = np.asarray(root["meta/episode_ends"][:])
    assert ends.dtype == np.int64 and ends.shape == (2,) and 0 < ends[0] < ends[1]
    t = int(ends[-1])
    expect = {
        "point_cloud": ((t, 64, 3), np.float32),
        "agent_pos": ((t, 13), np.float32),
        "gravity": ((t, 3), np.float32),
        "action": ((t, 10), np.float32),
        "wrist_rgb": ((t, 84, 84, 3), np.uint8),
    }
    n_state = root["data/state"].shape[1]
    assert n_state % 7 == 0 and n_state >= 7  # per object: position + quaternion
    expect["state"] = ((t, n_state), np.float32)
    assert sorted(root["data"].array_keys()) == sorted(expect)
    for key, (shape, dtype) in expect.items():
        arr = root[f"data/{key}"]
        assert arr.shape == shape and arr.dtype == dtype, (key, arr.shape, arr.dtype)
    instr = np.asarray(root["meta/instructions"][:]).tolist()
    assert len(instr) == 2 and all("bin" in s for s in instr), instr
    kf = np.asarray(root["meta/keyframes"][:])
    assert kf.dtype == np.int64 and kf.size >= 4 and np.all(np.diff(kf) > 0) and kf[-1] < t
    attrs = json.loads((store2 / "meta" / "attrs.json").read_text())
    assert attrs["task"] == TASK and attrs["setting"] == "canonical"
    assert attrs["seeds"] == [0, 1] and attrs["n_points"] == 64
    assert attrs["noise"] == 0.0 and attrs["perturb"] == 0.0 and attrs["gripper_points"] is True
    assert attrs["start_noise"] == 0.0 and attrs["point_rgb"] is False
    assert len(attrs["keyframe_names"]) == 2 and "grasp" in attrs["keyframe_names"][0]
    assert np.asarray(attrs["scene_transforms"]).shape == (2, 4, 4)
    assert "equimanip_version" in attrs
    # finger command is +-1, rotation 6-D columns are unit vectors
    act = np.asarray(root["data/action"][:])
    np.testing.assert_array_equal(np.sort(np.unique(act[:, 9])), np.array([-1, 1], np.float32))
    np.testing.assert_allclose(np.linalg.norm(act[:, 3:6], axis=1), 1.0, atol=1e-5)
    # no temporary directory is left beside the store; only its lock file (data/_lock.py)
    assert sorted(p.name for p in store2.parent.iterdir()) == [".demo.zarr.lock", "demo.zarr"]


def test_step_t_holds_observation_before_action_t(store2: Path) -> None:
    from equimanip.envs import make

    st = ReplayStore.open(store2)
    env = make(TASK, seed=0, obs_mode="state")
    obs, _ = env.reset(seed=1)
    ep = st.episode(1)
    np.testing.assert_allclose(ep["agent_pos"][0], obs["agent_pos"], atol=1e-6)
    obs, *_ = env.step(ep["action"][0].astype(np.float64))
    np.testing.assert_allclose(ep["agent_pos"][1], obs["agent_pos"], atol=1e-5)
    env.close()


def test_append_keeps_old_episodes_and_skips_their_seeds(store2: Path, tmp_path: Path) -> None:
    import shutil

    out = tmp_path / "a.zarr"
    shutil.copytree(store2, out)
    before = ReplayStore.open(out)
    old = {k: before[k].copy() for k in ("action", "agent_pos", "point_cloud")}
    assert main(_args(out, episodes=1, append=True, wrist_rgb=True)) == 0
    after = ReplayStore.open(out)
    assert after.n_episodes == 3
    np.testing.assert_array_equal(after.episode_ends[:2], before.episode_ends)
    n = before.n_steps
    for k, v in old.items():
        np.testing.assert_array_equal(after[k][:n], v)
    assert after.attrs["seeds"] == [0, 1, 2]  # seeds 0 and 1 were already there
    assert len(after.instructions) == 3 and len(after.attrs["keyframe_names"]) == 3
    assert after.keyframes(2).size >= 4


def _fake_episode(env, seed, *, noise=0.0, perturb=0.0):
    """A stand-in for the expert rollout: 3 steps, fails on odd seeds."""
    if seed % 2:
        return None
    t = 3
    arrays = {
        "point_cloud": np.full((t, 64, 3), seed, np.float32),
        "agent_pos": np.full((t, 13), seed, np.float32),
        "gravity": np.tile(np.float32([0, 0, -1]), (t, 1)),
        "action": np.full((t, 10), seed, np.float32),
        "state": np.full((t, *env.observation_space["state"].shape), seed, np.float32),
    }
    info = {
        "instruction": f"fake {seed}",
        "keyframes": np.array([1], np.int64),
        "keyframe_names": ["grasp"],
        "transform": np.eye(4).tolist(),
    }
    return arrays, info


def test_append_with_another_layout_is_refused_before_collecting(
    store2: Path, tmp_path: Path, monkeypatch
) -> None:
    import shutil

    out = tmp_path / "m.zarr"
    shutil.copytree(store2, out)
    calls = []
    monkeypatch.setattr(collect_mod, "collect_episode", lambda *a, **k: calls.append(1))
    with pytest.raises(ValueError, match="n_points=32"):
        main(_args(out, episodes=1, append=True, wrist_rgb=True, n_points=32))
    with pytest.raises(ValueError, match="gripper_points=False"):
        main(_args(out, episodes=1, append=True, wrist_rgb=True, gripper_points=False))
    with pytest.raises(ValueError, match="point_rgb=True"):
        main(_args(out, episodes=1, append=True, wrist_rgb=True, point_rgb=True))
    with pytest.raises(ValueError, match="keys"):
        main(_args(out, episodes=1, append=True, wrist_rgb=False))
    assert calls == []
    assert ReplayStore.open(out).n_episodes == 2


def test_point_colours_are_stored_with_their_cloud(tmp_path: Path) -> None:
    """`--point-rgb` stores data/point_rgb (T, N, 3) beside an unchanged point_cloud."""
    out = tmp_path / "rgb.zarr"
    assert main(_args(out, episodes=1, point_rgb=True)) == 0
    store = ReplayStore.open(out)
    assert "point_rgb" in store.keys() and store.attrs["point_rgb"] is True
    rgb = np.asarray(store["point_rgb"][...])
    assert rgb.shape == store["point_cloud"].shape and rgb.dtype == np.float32
    assert 0.0 <= rgb.min() and rgb.max() <= 1.0 and len(np.unique(rgb.round(3), axis=0)) > 1


def test_start_noise_is_recorded_and_moves_the_first_observation(tmp_path: Path) -> None:
    out = tmp_path / "start.zarr"
    assert main(_args(out, episodes=1, start_noise=0.05)) == 0
    store = ReplayStore.open(out)
    assert store.attrs["start_noise"] == 0.05
    first = np.asarray(store["agent_pos"][0, :3])
    assert 0.005 < np.abs(first[:2]).max() <= 0.1 and abs(first[2] - 0.3) < 1e-3
    with pytest.raises(ValueError, match="start_noise"):
        main(_args(tmp_path / "bad.zarr", episodes=1, start_noise=-1.0))
    assert not (tmp_path / "bad.zarr").exists()


def test_failed_episodes_are_never_written(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(collect_mod, "collect_episode", _fake_episode)
    out = tmp_path / "f.zarr"
    assert main(_args(out, episodes=3, max_attempts_factor=2.0)) == 0
    st = ReplayStore.open(out)
    assert st.attrs["seeds"] == [0, 2, 4] and st.n_episodes == 3
    np.testing.assert_array_equal(np.unique(st["action"]), np.array([0, 2, 4], np.float32))
    # too few successes within the attempts: what succeeded is written, exit code 1
    out2 = tmp_path / "g.zarr"
    assert main(_args(out2, episodes=3, max_attempts_factor=1.0)) == 1
    assert ReplayStore.open(out2).attrs["seeds"] == [0, 2]


@pytest.mark.parametrize("where", ["collecting", "writing", "committing"])
def test_interrupted_append_keeps_every_committed_episode(
    tmp_path: Path, monkeypatch, where
) -> None:
    """The old episodes are never touched; new ones are kept iff they were committed."""
    from equimanip.data import store as store_mod

    monkeypatch.setattr(collect_mod, "collect_episode", _fake_episode)
    out = tmp_path / "s.zarr"
    assert main(_args(out, episodes=2)) == 0
    before = ReplayStore.open(out)
    old = {k: before[k].copy() for k in before.keys()}

    class Crash(Exception):
        pass

    if where == "collecting":  # seed 4 is committed, seed 6 crashes during its rollout

        def crash_episode(env, seed, *, noise=0.0, perturb=0.0):
            if seed >= 6:
                raise Crash("simulated crash during an episode")
            return _fake_episode(env, seed)

        monkeypatch.setattr(collect_mod, "collect_episode", crash_episode)
    elif where == "writing":  # the first new episode's data rows are half written
        real = zarr.Array.__setitem__

        def crash_write(self, *a):
            if self.path == "data/agent_pos":
                raise Crash("simulated crash while writing the new episode's rows")
            return real(self, *a)

        monkeypatch.setattr(zarr.Array, "__setitem__", crash_write)
    else:  # everything written, the commit rename not done

        def crash_commit(src, dst):
            if dst.parent.name == "episode_ends" and dst.name == ".zarray":
                raise Crash("simulated crash before the commit")
            return real_rename(src, dst)

        real_rename = store_mod._rename
        monkeypatch.setattr(store_mod, "_rename", crash_commit)
    with pytest.raises(Crash):
        main(_args(out, episodes=3, append=True))
    monkeypatch.undo()
    st = ReplayStore.open(out)
    n_new = 1 if where == "collecting" else 0
    assert st.n_episodes == 2 + n_new
    assert st.attrs["seeds"][: st.n_episodes] == [0, 2, 4][: st.n_episodes]
    for k, v in old.items():
        np.testing.assert_array_equal(st[k][: before.n_steps], v)
    if n_new:
        np.testing.assert_array_equal(st.episode(2)["action"], np.full((3, 10), 4, np.float32))
    # a later append goes on from what is committed (uncommitted seeds are tried again)
    monkeypatch.setattr(collect_mod, "collect_episode", _fake_episode)
    assert main(_args(out, episodes=1, append=True, max_attempts_factor=10)) == 0
    st = ReplayStore.open(out)
    assert st.n_episodes == 3 + n_new and len(st.attrs["seeds"]) == st.n_episodes
    assert st.attrs["seeds"] == [0, 2, 4, 6][: st.n_episodes]


def test_bad_inputs(tmp_path: Path, store2: Path) -> None:
    with pytest.raises(ValueError, match="task must be one of"):
        main(_args(tmp_path / "x.zarr", task="no_such_task"))
    with pytest.raises(ValueError, match="setting must be one of"):
        main(_args(tmp_path / "x.zarr", setting="se4"))
    with pytest.raises(ValueError, match=r"episodes must be in \[1, 1000000\], got episodes=0"):
        _args(tmp_path / "x.zarr", episodes=0)
    with pytest.raises(ValueError, match="noise"):
        _args(tmp_path / "x.zarr", noise=-1.0)
    with pytest.raises(ValueError, match="perturb"):
        _args(tmp_path / "x.zarr", perturb=-0.01)
    with pytest.raises(ValueError, match="exists and is not empty; nothing was changed"):
        main(_args(store2))
    assert not (tmp_path / "x.zarr").exists()


def test_a_store_of_several_tasks_is_collected_without_state(tmp_path: Path) -> None:
    """data/state is 7 wide per object, so tasks differ: appending another task with it is
    refused before any episode runs, naming --no-state; with --no-state the store holds both."""
    out = tmp_path / "multi.zarr"
    assert main(_args(out, episodes=1)) == 0
    with pytest.raises(ValueError, match="--no-state"):
        main(_args(out, task="stack_blocks", episodes=1, append=True))
    assert ReplayStore.open(out).n_episodes == 1

    multi = tmp_path / "multi_nostate.zarr"
    assert main(_args(multi, episodes=1, state=False)) == 0
    assert main(_args(multi, task="stack_blocks", episodes=1, append=True, state=False)) == 0
    store = ReplayStore.open(multi)
    assert store.n_episodes == 2 and "state" not in store.keys()
    assert store.attrs["task"] == "multi" and store.attrs["tasks"] == [TASK, "stack_blocks"]
    assert store.attrs["state"] is False
