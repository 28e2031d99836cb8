"""``equimanip.envs.render.record_rollout``: frames of an episode driven by any action source
(the demo's GIFs), here a stub that holds the gripper where it is."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from equimanip.envs import make
from equimanip.envs.render import record_rollout, save_gif


class _Hold:
    """Stub action source: the gripper's current pose as its target, fingers open."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, obs: dict) -> np.ndarray:
        self.calls += 1
        pos = obs["agent_pos"]  # (13,) position, rotation row-major, opening
        rot = np.asarray(pos[3:12]).reshape(3, 3)
        return np.concatenate([pos[:3], rot[:, 0], rot[:, 1], [-1.0]]).astype(np.float32)


@pytest.fixture
def env():
    e = make("pick_place", setting="se3", seed=3, obs_mode="state")
    yield e
    e.close()


def test_two_step_rollout_to_a_gif(env, tmp_path):
    act = _Hold()
    # wide enough for the caption's step counter: GIF frames that are identical are merged
    frames, ok = record_rollout(env, 3, act, width=160, height=48, max_steps=2, label="stub")
    assert act.calls == 2 and ok is False
    assert len(frames) == 3  # the reset frame + one per control step
    assert all(f.shape == (48, 160, 3) and f.dtype == np.uint8 for f in frames)
    out = save_gif(frames, tmp_path / "stub_se3.gif")
    im = Image.open(out)
    assert (im.n_frames, im.size) == (3, (160, 48))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stub_se3.gif"]  # no temp file left


def test_label_is_written_above_the_caption(env):
    plain, _ = record_rollout(env, 3, _Hold(), width=64, height=64, max_steps=1, caption=False)
    labelled, _ = record_rollout(env, 3, _Hold(), width=64, height=64, max_steps=1, label="x")
    np.testing.assert_array_equal(plain[0][40:], labelled[0][40:])  # same scene below the text
    assert np.abs(plain[0][:12].astype(int) - labelled[0][:12]).sum() > 0  # text at the top


def test_the_episode_ends_at_the_env_time_limit(tmp_path):
    e = make("pick_place", setting="canonical", seed=0, obs_mode="state", max_steps=3)
    try:
        act = _Hold()
        frames, _ = record_rollout(e, 0, act, width=16, height=16, caption=False)
    finally:
        e.close()
    assert act.calls == 3 and len(frames) == 4


def test_bad_arguments(env):
    with pytest.raises(ValueError, match="camera must be one of"):
        record_rollout(env, 0, _Hold(), camera="top")
    with pytest.raises(ValueError, match="max_steps=0"):
        record_rollout(env, 0, _Hold(), max_steps=0)


def test_an_action_source_that_fails_propagates(env):
    def broken(obs):
        raise RuntimeError("policy crashed")

    with pytest.raises(RuntimeError, match="policy crashed"):
        record_rollout(env, 0, broken, width=16, height=16)
