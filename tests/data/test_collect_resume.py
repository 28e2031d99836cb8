"""`equimanip collect` writes each episode as it ends: a kill keeps every completed episode,
`--resume` continues with the next seed and the same settings, an existing store is never
overwritten, and every numeric argument is range-checked."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from equimanip.commands.collect import Args, main
from equimanip.data import collect as collect_mod
from equimanip.data.collect import collect_episode
from equimanip.data.store import ReplayStore

FAST = "press_button"  # ~26 steps, every seed succeeds


def _args(out: Path, **kw) -> Args:
    base = dict(task=FAST, episodes=2, out=out, n_points=32, wrist_rgb=False, progress=False)
    base.update(kw)
    return Args(**base)


def _fake_episode(env, seed, *, noise=0.0, perturb=0.0):
    """A stand-in for the expert rollout: 3 steps of values equal to the seed; fails on odd
    seeds."""
    if seed % 2:
        return None
    t = 3
    arrays = {
        "point_cloud": np.full((t, 32, 3), seed, np.float32),
        "agent_pos": np.full((t, 13), seed, np.float32),
        "gravity": np.tile(np.float32([0, 0, -1]), (t, 1)),
        "action": np.full((t, 10), seed, np.float32),
        "state": np.full((t, 7), seed, np.float32),
    }
    info = {
        "instruction": f"fake {seed}",
        "keyframes": np.array([1], np.int64),
        "keyframe_names": ["press"],
        "transform": np.eye(4).tolist(),
    }
    return arrays, info


def _committed(out: Path) -> int:
    """Episodes committed so far, read as another tool would (no recovery, no side effect)."""
    try:
        return json.loads((out / "meta" / "episode_ends" / ".zarray").read_text())["shape"][0]
    except (OSError, ValueError, KeyError):
        return 0


@pytest.mark.slow  # a real process: ~4 s of imports before its first episode
def test_killed_collect_keeps_completed_episodes_and_resumes(tmp_path: Path) -> None:
    """SIGKILL a real `collect` of 7 episodes after 3: they are all there, whole; `--resume`
    then continues with the next seed to 7, as if never interrupted."""
    out = tmp_path / "k.zarr"
    code = (
        "import sys; from equimanip.commands.collect import Args, main; "
        f"sys.exit(main(Args(task={FAST!r}, episodes=7, out={str(out)!r}, n_points=32, "
        "wrist_rgb=False, progress=False)))"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while _committed(out) < 3 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-2000:]
    st = ReplayStore.open(out).verify()
    n = st.n_episodes
    assert 3 <= n < 7
    assert st.attrs["seeds"][:n] == list(range(n)) and len(st.instructions) == n
    with pytest.raises(ValueError, match="exists and is not empty; nothing was changed"):
        main(_args(out, episodes=7))
    assert main(_args(out, episodes=7, resume=True)) == 0
    st = ReplayStore.open(out).verify()
    assert st.n_episodes == 7 and st.attrs["seeds"] == list(range(7))
    assert len(st.attrs["keyframe_names"]) == 7 and len(st.instructions) == 7
    # the first resumed episode is the one an uninterrupted collect would have recorded
    from equimanip.envs import make

    e = make(FAST, seed=0, obs_mode="pc", n_points=32)
    arrays, info = collect_episode(e, n)
    e.close()
    for k, v in arrays.items():
        np.testing.assert_array_equal(st.episode(n)[k], v, err_msg=k)
    np.testing.assert_array_equal(st.keyframes(n), info["keyframes"])


def test_crash_then_resume_equals_an_uninterrupted_collect(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(collect_mod, "collect_episode", _fake_episode)
    ref = tmp_path / "ref.zarr"
    assert main(_args(ref, episodes=6)) == 0

    class Crash(Exception):
        pass

    def crash_at_7(env, seed, **kw):
        if seed == 7:
            raise Crash("simulated crash (a kill) during the rollout of seed 7")
        return _fake_episode(env, seed)

    out = tmp_path / "r.zarr"
    monkeypatch.setattr(collect_mod, "collect_episode", crash_at_7)
    with pytest.raises(Crash):
        main(_args(out, episodes=6))
    assert ReplayStore.open(out).attrs["seeds"] == [0, 2, 4, 6]
    monkeypatch.setattr(collect_mod, "collect_episode", _fake_episode)
    assert main(_args(out, episodes=6, resume=True)) == 0
    a, b = ReplayStore.open(ref), ReplayStore.open(out)
    assert a.keys() == b.keys() and a.instructions == b.instructions
    for k in a.keys():
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    np.testing.assert_array_equal(a.episode_ends, b.episode_ends)
    np.testing.assert_array_equal(a.keyframes_global, b.keyframes_global)
    assert a.attrs == b.attrs
    # the attempt budget is the uninterrupted run's: ceil(6 * 1.5) = 9 attempts, seeds 0..8
    out2 = tmp_path / "budget.zarr"
    monkeypatch.setattr(collect_mod, "collect_episode", crash_at_7)
    with pytest.raises(Crash):
        main(_args(out2, episodes=6, max_attempts_factor=1.5))
    monkeypatch.setattr(collect_mod, "collect_episode", _fake_episode)
    assert main(_args(out2, episodes=6, max_attempts_factor=1.5, resume=True)) == 1
    assert ReplayStore.open(out2).attrs["seeds"] == [0, 2, 4, 6, 8]


@pytest.mark.parametrize(
    "field, value",
    [
        ("seed", 3),
        ("noise", 0.01),
        ("perturb", 0.01),
        ("start_noise", 0.02),
        ("n_points", 16),
        ("table_points", False),
        ("gripper_points", False),
        ("point_rgb", True),
        ("wrist_rgb", True),
        ("setting", "se3"),
        ("task", "pick_place"),
    ],
)
def test_resume_with_other_settings_is_refused_naming_the_field(
    tmp_path: Path, monkeypatch, field, value
) -> None:
    monkeypatch.setattr(collect_mod, "collect_episode", _fake_episode)
    out = tmp_path / "s.zarr"
    assert main(_args(out, episodes=1)) == 0
    files = {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    calls = []
    monkeypatch.setattr(collect_mod, "collect_episode", lambda *a, **k: calls.append(1))
    with pytest.raises(ValueError, match=rf"resume: {field}={value!r} but .*s\.zarr"):
        main(_args(out, episodes=3, resume=True, **{field: value}))
    assert calls == []
    assert {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()} == files


def test_resume_of_a_complete_or_missing_store(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(collect_mod, "collect_episode", _fake_episode)
    out = tmp_path / "c.zarr"
    assert main(_args(out, episodes=2, resume=True)) == 0  # nothing there yet: a fresh collect
    assert ReplayStore.open(out).attrs["seeds"] == [0, 2]
    assert main(_args(out, episodes=2, resume=True)) == 0  # already complete: nothing to do
    assert main(_args(out, episodes=3, resume=True)) == 0  # a larger total: one more
    assert ReplayStore.open(out).attrs["seeds"] == [0, 2, 4]
    with pytest.raises(ValueError, match="append=True and resume=True"):
        _args(out, append=True, resume=True)


def test_existing_out_is_never_overwritten(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(collect_mod, "collect_episode", _fake_episode)
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("precious")
    for kw in ({}, {"resume": True}, {"append": True}):
        with pytest.raises(ValueError, match="mine"):
            main(_args(out, **kw))
    assert (out / "notes.txt").read_text() == "precious" and len(list(out.iterdir())) == 1
    empty = tmp_path / "empty.zarr"
    empty.mkdir()
    assert main(_args(empty, episodes=1)) == 0  # an empty directory holds nothing to lose
    assert ReplayStore.open(empty).n_episodes == 1


def test_an_episode_with_nan_is_not_kept(tmp_path: Path, monkeypatch) -> None:
    def nan_on_2(env, seed, **kw):
        res = _fake_episode(env, seed)
        if res is not None and seed == 2:
            res[0]["point_cloud"][1, 0, 0] = np.nan
        return res

    monkeypatch.setattr(collect_mod, "collect_episode", nan_on_2)
    out = tmp_path / "n.zarr"
    assert main(_args(out, episodes=2, max_attempts_factor=3)) == 0
    assert ReplayStore.open(out).verify().attrs["seeds"] == [0, 4]


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("episodes", 0, r"episodes must be in \[1, 1000000\], got episodes=0"),
        ("episodes", 2.5, r"episodes must be an integer, got episodes=2.5"),
        ("episodes", True, r"episodes must be an integer, got episodes=True"),
        ("seed", -1, r"seed must be in \[0, 2147483647\], got seed=-1"),
        ("seed", 2**40, r"seed must be in \[0, 2147483647\], got seed=1099511627776"),
        ("n_points", 0, r"n_points must be >= 1, got n_points=0"),
        ("noise", math.nan, r"noise must be in \[0.0, 1.0\], got noise=nan"),
        ("noise", -0.1, r"noise must be in \[0.0, 1.0\], got noise=-0.1"),
        ("perturb", math.inf, r"perturb must be in \[0.0, 1.0\], got perturb=inf"),
        ("start_noise", math.nan, r"start_noise must be finite and >= 0.0, got start_noise=nan"),
        ("max_attempts_factor", math.inf, r"max_attempts_factor must be in \[1.0, 1000.0\]"),
        ("max_attempts_factor", 0.5, r"max_attempts_factor must be in \[1.0, 1000.0\]"),
    ],
)
def test_numeric_args_are_range_checked(tmp_path: Path, field, value, message) -> None:
    with pytest.raises(ValueError, match=message):
        _args(tmp_path / "x.zarr", **{field: value})
    assert not (tmp_path / "x.zarr").exists()


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("n_points", 5000, r"n_points must be in \[1, 2048\], got n_points=5000"),
        (
            "start_noise",
            0.5,
            r"start_noise must be in \[0, 0.1\] \(canonical m\), got start_noise=0.5",
        ),
    ],
)
def test_simulator_limits_are_checked_before_collecting(
    tmp_path: Path, monkeypatch, field, value, message
) -> None:
    calls = []
    monkeypatch.setattr(collect_mod, "collect_episode", lambda *a, **k: calls.append(1))
    with pytest.raises(ValueError, match=message):
        main(_args(tmp_path / "x.zarr", **{field: value}))
    assert calls == [] and not (tmp_path / "x.zarr").exists()
