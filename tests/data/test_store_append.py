"""In-place append: costs the new steps only, and a kill at any moment leaves a valid store of
whole episodes (the old ones, or old + new)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from equimanip.data import store as store_mod
from equimanip.data.store import ReplayStore, append_episodes, write_store


def _episode(i: int, T: int | None = None) -> dict[str, np.ndarray]:
    """Episode ``i``: every value derived from i, so a reader can check each one."""
    T = T or 5 + i % 7
    return {
        "action": np.full((T, 10), i, np.float32) + np.arange(T, dtype=np.float32)[:, None],
        "agent_pos": np.full((T, 13), -i, np.float32),
        "point_cloud": np.zeros((T, 8, 3), np.float32),  # all fill value: chunks still written
    }


def _meta(i: int) -> dict:
    return {"instructions": [f"episode {i}"], "keyframes": [[0]], "attrs": {"last": i}}


def _check_whole_episodes(s: ReplayStore) -> None:
    for i in range(s.n_episodes):
        ep = s.episode(i)
        for k, v in _episode(i).items():
            np.testing.assert_array_equal(ep[k], v, err_msg=f"episode {i} {k}")
    assert s.instructions == [f"episode {i}" for i in range(s.n_episodes)]
    np.testing.assert_array_equal(s.keyframes_global, s.episode_starts)


@pytest.fixture
def small_chunks(monkeypatch):
    monkeypatch.setattr(store_mod, "_CHUNK_BYTES", 8 * 8 * 3 * 4)  # 8 steps of point_cloud
    monkeypatch.setattr(store_mod, "_META_CHUNK", 4)


def test_append_rewrites_only_the_last_chunk(tmp_path, small_chunks, monkeypatch):
    path = write_store(
        tmp_path / "d.zarr",
        [_episode(i) for i in range(3)],
        _meta(0)
        | {"instructions": ["episode 0", "episode 1", "episode 2"], "keyframes": [[0]] * 3},
    )
    written = []  # every key zarr's local store writes from here on
    real_set = zarr.storage.LocalStore.set

    async def recording_set(self, key, value):
        written.append(key)
        return await real_set(self, key, value)

    monkeypatch.setattr(zarr.storage.LocalStore, "set", recording_set)
    assert ReplayStore.open(path).n_steps == 18  # 5 + 6 + 7: chunks 0, 1 full, 2 partial
    for i in range(3, 7):
        append_episodes(path, [_episode(i)], _meta(i))
    monkeypatch.undo()
    s = ReplayStore.open(path)
    assert s.n_episodes == 7 and s.attrs == {"last": 6}
    _check_whole_episodes(s)
    pc = [k for k in written if k.startswith("data/point_cloud/") and "/." not in k]
    assert "data/point_cloud/2.0.0" in pc  # the partial chunk, then the new ones
    assert not {"data/point_cloud/0.0.0", "data/point_cloud/1.0.0"} & set(pc)  # never rewritten
    files = sorted(p.name for p in (path / "data" / "point_cloud").iterdir())
    n_chunks = -(-s.n_steps // 8)  # every chunk on disk, all zeros as they are
    assert files == sorted([".zarray", ".zattrs"] + [f"{c}.0.0" for c in range(n_chunks)])
    # the layout stays diffusion_policy's: a plain zarr reader sees the same episodes
    root = zarr.open_group(str(path), mode="r")
    np.testing.assert_array_equal(root["meta/episode_ends"][:], s.episode_ends)
    np.testing.assert_array_equal(root["data/action"][:], s["action"])


def test_append_with_a_longer_instruction_widens_the_array(tmp_path):
    path = write_store(tmp_path / "d.zarr", [_episode(0)], _meta(0))
    long = "x" * 100  # wider than the stored <U64
    append_episodes(path, [_episode(1)], {"instructions": [long], "keyframes": [[0]]})
    s = ReplayStore.open(path)
    assert s.instructions == ["episode 0", long]
    # interrupted between the two renames of that swap: the old array is put back
    os.rename(path / "meta" / "instructions", path / "meta" / "instructions.old-deadbeef")
    assert ReplayStore.open(path).instructions == ["episode 0", long]


def test_append_to_a_store_written_by_another_tool(tmp_path):
    """diffusion_policy's zarr 2 writer: small meta chunks, its own data chunks."""
    root = zarr.open_group(str(tmp_path / "dp.zarr"), mode="w", zarr_format=2)
    every = {"write_empty_chunks": True}
    eps = [_episode(i) for i in range(2)]
    for k in eps[0]:
        data = np.concatenate([e[k] for e in eps])
        root.require_group("data").create_array(
            k, data=data, chunks=(3, *data.shape[1:]), config=every
        )
    ends = np.cumsum([len(e["action"]) for e in eps])
    root.require_group("meta").create_array("episode_ends", data=ends, chunks=(1,), config=every)
    append_episodes(tmp_path / "dp.zarr", [_episode(2), _episode(3)])
    s = ReplayStore.open(tmp_path / "dp.zarr")
    assert s.n_episodes == 4 and s.instructions is None
    for i in range(4):
        np.testing.assert_array_equal(s.episode(i)["action"], _episode(i)["action"])


def test_append_refusals_change_nothing(tmp_path):
    path = write_store(tmp_path / "d.zarr", [_episode(0)], _meta(0))
    files = {p: p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}
    bad = _episode(1)
    bad["action"] = bad["action"][:, :9]
    with pytest.raises(ValueError, match=r"data/action is float32\(9,\)"):
        append_episodes(path, [bad], _meta(1))
    with pytest.raises(ValueError, match="has meta/instructions but meta\\['instructions'\\]"):
        append_episodes(path, [_episode(1)])
    bad = _episode(1)
    bad["agent_pos"][2, 3] = np.nan  # a store never takes in a non-finite value
    with pytest.raises(ValueError, match=r"data/agent_pos holds NaN at episode 0, step 2"):
        append_episodes(path, [bad], _meta(1))
    assert {p: p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()} == files


_WRITER = """
import sys, types
from pathlib import Path
# the store alone, without the package's __init__ (torch): a kill can come sooner
for name in ("equimanip", "equimanip.data"):
    pkg = types.ModuleType(name)
    pkg.__path__ = [str(Path({src!r}).joinpath(*name.split(".")))]
    sys.modules[name] = pkg
sys.path.insert(0, {here!r})
from test_store_append import _episode, _meta
from equimanip.data.store import append_episodes, write_store
path = sys.argv[1]
write_store(path, [_episode(0)], _meta(0))
print("ready", flush=True)
for i in range(1, 100000):
    append_episodes(path, [_episode(i)], _meta(i))
"""


def test_kill_at_random_moments_leaves_whole_episodes(tmp_path):
    """SIGKILL a process that appends episodes as fast as it can, at several moments: the
    store is valid each time, holds only whole episodes, and takes further appends."""
    here = os.path.dirname(__file__)
    script = tmp_path / "writer.py"
    src = str(Path(store_mod.__file__).parents[2])
    script.write_text(textwrap.dedent(_WRITER.format(src=src, here=here)))
    path = tmp_path / "k.zarr"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    rng = np.random.default_rng(0)
    counts = []
    for _ in range(3):
        proc = subprocess.Popen(
            [sys.executable, str(script), str(path)], stdout=subprocess.PIPE, env=env
        )
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(float(rng.uniform(0.2, 0.6)))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        s = ReplayStore.open(path).verify()
        assert s.n_episodes >= 1
        _check_whole_episodes(s)
        counts.append(s.n_episodes)
    n = counts[-1]
    append_episodes(path, [_episode(n)], _meta(n))  # over whatever the kill left past the end
    s = ReplayStore.open(path)
    assert s.n_episodes == n + 1
    _check_whole_episodes(s)
