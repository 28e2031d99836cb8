"""Store: round trip, diffusion_policy layout, clear errors, atomic writes."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import zarr

from equimanip.data import ReplayStore, make_synthetic_episodes, write_store
from equimanip.data import store as store_mod


def _episodes(n=3, T=6, seed=0):
    rng = np.random.default_rng(seed)
    return [
        {
            "action": rng.standard_normal((T + i, 10)).astype(np.float32),
            "agent_pos": rng.standard_normal((T + i, 13)).astype(np.float32),
        }
        for i in range(n)
    ]


def test_round_trip(tmp_path):
    eps, meta = make_synthetic_episodes(3, 10, 16, seed=1)
    path = write_store(tmp_path / "d.zarr", eps, meta)
    s = ReplayStore.open(path)
    assert s.keys() == ["action", "agent_pos", "gravity", "point_cloud"]
    np.testing.assert_array_equal(s.episode_ends, [10, 20, 30])
    assert s.n_episodes == 3 and s.n_steps == 30
    for i, ep in enumerate(eps):
        got = s.episode(i)
        for k in ep:
            np.testing.assert_array_equal(got[k], ep[k])
            assert got[k].dtype == ep[k].dtype
        np.testing.assert_array_equal(s.keyframes(i), meta["keyframes"][i])
    assert s.instructions == meta["instructions"]
    assert s.attrs == meta["attrs"]


def test_layout_is_diffusion_policy_zarr_v2(tmp_path):
    path = write_store(tmp_path / "d.zarr", _episodes(), {"task": "t"})
    assert (path / ".zgroup").exists() and (path / "data" / "action" / ".zarray").exists()
    root = zarr.open_group(str(path), mode="r")
    assert root.metadata.zarr_format == 2
    np.testing.assert_array_equal(root["meta/episode_ends"][:], [6, 13, 21])
    assert root["data/action"].shape == (21, 10)
    assert json.loads((path / "meta" / "attrs.json").read_text()) == {"task": "t"}


def test_foreign_store_without_optional_meta(tmp_path):
    # a store as diffusion_policy writes it: only data/* and meta/episode_ends, every chunk
    # written (zarr 2's default; zarr 3 needs write_empty_chunks=True for the zeros)
    root = zarr.open_group(str(tmp_path / "dp.zarr"), mode="w", zarr_format=2)
    every = {"write_empty_chunks": True}
    root.require_group("data").create_array(
        "action", data=np.zeros((5, 10), np.float32), config=every
    )
    root.require_group("meta").create_array("episode_ends", data=np.array([2, 5]), config=every)
    s = ReplayStore.open(tmp_path / "dp.zarr")
    assert s.n_episodes == 2 and s.instructions is None and s.attrs == {}
    np.testing.assert_array_equal(s.episode_lengths, [2, 3])
    with pytest.raises(ValueError, match="no meta/keyframes"):
        s.keyframes(0)


def test_missing_key_names_key_and_path(tmp_path):
    path = write_store(tmp_path / "d.zarr", _episodes())
    s = ReplayStore.open(path)
    with pytest.raises(ValueError, match=r"no key 'point_cloud'.*d\.zarr|d\.zarr.*'point_cloud'"):
        s["point_cloud"]
    with pytest.raises(ValueError, match=r"'point_cloud' \(needed by policy 'dp3'\)"):
        s.require(["agent_pos", "point_cloud"], needed_by="policy 'dp3'")


def test_missing_episode_ends(tmp_path):
    root = zarr.open_group(str(tmp_path / "bad.zarr"), mode="w", zarr_format=2)
    root.require_group("data").create_array("action", data=np.zeros((5, 10), np.float32))
    with pytest.raises(ValueError, match=r"bad\.zarr.*meta/episode_ends"):
        ReplayStore.open(tmp_path / "bad.zarr")
    with pytest.raises(ValueError, match="does not exist"):
        ReplayStore.open(tmp_path / "nothing.zarr")


def test_bad_episodes_rejected(tmp_path):
    eps = _episodes()
    eps[1] = {"action": eps[1]["action"]}
    with pytest.raises(ValueError, match=r"episodes\[1\] has keys"):
        write_store(tmp_path / "d.zarr", eps)
    eps = _episodes()
    eps[2]["agent_pos"] = eps[2]["agent_pos"][:-1]
    with pytest.raises(ValueError, match="one length"):
        write_store(tmp_path / "d.zarr", eps)
    with pytest.raises(ValueError, match="instructions"):
        write_store(tmp_path / "d.zarr", _episodes(), {"instructions": ["only one"]})
    assert not (tmp_path / "d.zarr").exists()


def test_append(tmp_path):
    path = tmp_path / "d.zarr"
    a, b = _episodes(2, seed=0), _episodes(2, seed=1)
    write_store(path, a, {"instructions": ["a0", "a1"], "keyframes": [[1], [2]], "task": "x"})
    write_store(
        path, b, {"instructions": ["b0", "b1"], "keyframes": [[0], [3]], "seed": 3}, append=True
    )
    s = ReplayStore.open(path)
    assert s.n_episodes == 4 and s.instructions == ["a0", "a1", "b0", "b1"]
    np.testing.assert_array_equal(s.episode(3)["action"], b[1]["action"])
    np.testing.assert_array_equal(s.keyframes(3), [3])
    assert s.attrs == {"task": "x", "seed": 3}
    # append to a missing store creates it
    write_store(tmp_path / "new.zarr", a, append=True)
    assert ReplayStore.open(tmp_path / "new.zarr").n_episodes == 2


def test_append_mismatch_leaves_store_intact(tmp_path):
    path = write_store(tmp_path / "d.zarr", _episodes(2))
    before = ReplayStore.open(path)["action"].copy()
    bad = [{"action": np.zeros((4, 9), np.float32), "agent_pos": np.zeros((4, 13), np.float32)}]
    with pytest.raises(ValueError, match=r"data/action"):
        write_store(path, bad, append=True)
    np.testing.assert_array_equal(ReplayStore.open(path)["action"], before)


@pytest.mark.parametrize("where", ["data", "attrs", "meta chunks", "commit"])
def test_interrupted_append_never_damages_existing(tmp_path, monkeypatch, where):
    """An append interrupted at each of its steps leaves exactly the old episodes readable."""
    path = write_store(tmp_path / "d.zarr", _episodes(2), {"instructions": ["a", "b"]})
    before = ReplayStore.open(path)
    old = {k: before[k].copy() for k in before.keys()}
    real_rename = store_mod._rename

    def crash(*args, **kwargs):
        raise KeyboardInterrupt("simulated interruption during the write")

    if where == "data":  # after the first array's new rows
        real = zarr.Array.__setitem__
        calls = []

        def crash_second(self, *a):
            calls.append(1)
            if len(calls) > 1:
                crash()
            return real(self, *a)

        monkeypatch.setattr(zarr.Array, "__setitem__", crash_second)
    elif where == "attrs":
        monkeypatch.setattr(store_mod, "write_text_atomic", crash)
    else:  # "meta chunks": after moving the first chunk file; "commit": before the last rename

        def crash_at(src, dst):
            if where == "meta chunks" and dst.name != ".zarray":
                real_rename(src, dst)
                crash()
            if where == "commit" and dst.parent.name == "episode_ends" and dst.name == ".zarray":
                crash()
            real_rename(src, dst)

        monkeypatch.setattr(store_mod, "_rename", crash_at)
    new = _episodes(1, seed=5)
    with pytest.raises(KeyboardInterrupt):
        write_store(path, new, {"instructions": ["a longer instruction"], "x": 1}, append=True)
    monkeypatch.undo()
    s = ReplayStore.open(path)
    assert s.n_episodes == 2 and s.instructions == ["a", "b"]
    for k, v in old.items():
        np.testing.assert_array_equal(s[k], v)
    # the next append overwrites what the interrupted one left past the end
    write_store(path, new, {"instructions": ["c"]}, append=True)
    s = ReplayStore.open(path)
    assert s.n_episodes == 3 and s.instructions == ["a", "b", "c"]
    np.testing.assert_array_equal(s.episode(2)["action"], new[0]["action"])
    np.testing.assert_array_equal(s["agent_pos"][: before.n_steps], old["agent_pos"])
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        ".d.zarr.lock",
        "d.zarr",
    ]  # temporaries removed


def test_crash_between_renames_is_recovered(tmp_path):
    path = write_store(tmp_path / "d.zarr", _episodes(2))
    before = ReplayStore.open(path)["action"].copy()
    # state after "rename dst -> dst.old-*" and before "rename tmp -> dst"
    os.rename(path, tmp_path / "d.zarr.old-deadbeef")
    s = ReplayStore.open(path)
    np.testing.assert_array_equal(s["action"], before)
    write_store(path, _episodes(1, seed=3), append=True)
    assert ReplayStore.open(path).n_episodes == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == [".d.zarr.lock", "d.zarr"]


def test_write_without_append_replaces(tmp_path):
    path = write_store(tmp_path / "d.zarr", _episodes(3))
    write_store(path, _episodes(1, seed=9))
    s = ReplayStore.open(path)
    assert s.n_episodes == 1
    np.testing.assert_array_equal(s["action"], _episodes(1, seed=9)[0]["action"])
