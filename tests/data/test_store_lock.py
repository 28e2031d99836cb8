"""One writer per store: concurrent appends wait for each other and lose nothing; a collect
into a store another process is writing is refused, naming the holder."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from equimanip.commands import collect as collect_cmd
from equimanip.data import store as store_mod
from equimanip.data.store import ReplayStore, write_store

_APPENDER = """
import sys, time
from pathlib import Path
import numpy as np
sys.path.insert(0, {src!r})
from equimanip.data.store import append_episodes
path, who, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
go = Path(path + ".go")
while not go.exists():
    time.sleep(0.001)
for i in range(n):
    mark = who * 1000 + i
    ep = {{"action": np.full((3 + i % 4, 2), mark, np.float32),
           "agent_pos": np.full((3 + i % 4, 5), mark, np.float32)}}
    append_episodes(path, [ep], {{"instructions": [f"ep {{mark}}"]}})
"""


def test_concurrent_appends_lose_no_episode(tmp_path):
    """Two processes appending to one store at once (before: episodes of one overwrote the
    other's, e.g. 16, 14 and 11 of 16 kept): every episode is there, whole, once."""
    path = tmp_path / "s.zarr"
    first = {"action": np.zeros((2, 2), np.float32), "agent_pos": np.zeros((2, 5), np.float32)}
    write_store(path, [first], {"instructions": ["first"]})
    script = tmp_path / "appender.py"
    script.write_text(_APPENDER.format(src=str(Path(store_mod.__file__).parents[2])))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    n = 12
    procs = [
        subprocess.Popen([sys.executable, str(script), str(path), str(w), str(n)], env=env)
        for w in (1, 2)
    ]
    import time

    time.sleep(1.5)  # both imported and waiting
    Path(str(path) + ".go").touch()
    for p in procs:
        assert p.wait(timeout=120) == 0
    s = ReplayStore.open(path).verify()
    assert s.n_episodes == 1 + 2 * n
    marks = []
    for e in range(1, s.n_episodes):
        ep = s.episode(e)
        mark = float(ep["action"][0, 0])
        assert np.all(ep["action"] == mark) and np.all(ep["agent_pos"] == mark), e
        assert len(ep["action"]) == 3 + int(mark) % 1000 % 4
        assert s.instructions[e] == f"ep {int(mark)}"
        marks.append(int(mark))
    assert sorted(marks) == sorted(w * 1000 + i for w in (1, 2) for i in range(n))


def test_collect_into_a_store_being_written_is_refused_naming_the_holder(tmp_path):
    from equimanip.data._lock import StoreLock, StoreLockedError

    path = tmp_path / "s.zarr"
    write_store(path, [{"action": np.zeros((2, 10), np.float32)}], {"instructions": ["a"]})
    before = sorted((p.relative_to(path), p.stat().st_mtime_ns) for p in path.rglob("*"))
    code = textwrap.dedent(
        f"""
        import sys, time
        sys.path.insert(0, {str(Path(store_mod.__file__).parents[2])!r})
        from equimanip.data._lock import StoreLock
        with StoreLock({str(path)!r}):
            print("held", flush=True)
            time.sleep(60)
        """
    )
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    try:
        assert holder.stdout.readline().strip() == b"held"
        args = collect_cmd.Args(
            task="pick_place", episodes=1, out=path, append=True, progress=False, n_points=64
        )
        with pytest.raises(StoreLockedError, match=rf"being written by pid {holder.pid} on "):
            collect_cmd.main(args)
        with pytest.raises(StoreLockedError, match=r"s\.zarr"):
            StoreLock(path).acquire()
    finally:
        holder.kill()
        holder.wait()
    after = sorted((p.relative_to(path), p.stat().st_mtime_ns) for p in path.rglob("*"))
    assert after == before
    with StoreLock(path):  # a killed holder's lock is free (the kernel dropped the flock)
        with StoreLock(path):  # re-entrant in one process: collect holds it, appends take it
            pass
