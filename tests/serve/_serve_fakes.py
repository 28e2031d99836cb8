"""Tiny saved runs and a recording environment for the policy server's tests."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parents[1] / "eval"))

from _eval_fakes import LineEnv  # noqa: E402

from equimanip.policies import config_class, make_policy, save_policy  # noqa: E402


def make_tiny_run(root: Path, task: str = "line", **info) -> Path:
    """A run directory (policy/ + data.json) holding an untrained tiny ``dp`` that observes
    ``agent_pos`` only. Its action statistics span [-2.2, 2.2] (its actions: within about
    +-3.2), so its (random, seeded) actions reach LineEnv's goals at +-3 in some episodes and
    not in others."""
    torch.manual_seed(0)  # the same weights in every test run
    policy = make_policy(config_class("dp").tiny(obs_keys=("agent_pos",)))
    rng = np.random.default_rng(0)
    policy.fit_normalizer(
        {
            "agent_pos": rng.normal(size=(64, 13)).astype(np.float32),
            "action": rng.uniform(-2.2, 2.2, size=(64, 10)).astype(np.float32),
        }
    )
    save_policy(policy, root / "policy")
    (root / "data.json").write_text(json.dumps({"task": task, **info}))
    return root


def make_tiny_cloud_run(root: Path, n_points: int = 32) -> Path:
    """A run of an untrained tiny ``dp3`` (point_cloud + agent_pos) on the benchmark's
    ``pick_place``, its statistics from a synthetic store of ``n_points``-point clouds."""
    from equimanip.data import make_synthetic_store

    torch.manual_seed(0)
    policy = make_policy(config_class("dp3").tiny())
    policy.fit_normalizer(make_synthetic_store(None, n_episodes=2, episode_len=12,
                                               n_points=n_points))  # fmt: skip
    save_policy(policy, root / "policy")
    info = {"task": "pick_place", "n_points": n_points, "table_points": True,
            "gripper_points": True}  # fmt: skip
    (root / "data.json").write_text(json.dumps(info))
    return root


class RecordingLineEnv(LineEnv):
    """A LineEnv that appends ``(setting, seed, action)`` of every step to ``LOG``."""

    LOG: list[tuple[str, int, np.ndarray]] = []

    def reset(self, *, seed=None):
        self.seed = seed
        return super().reset(seed=seed)

    def step(self, action):
        self.LOG.append((self.setting, self.seed, np.array(action, copy=True)))
        return super().step(action)


class RecordingEnv:
    """The benchmark environment (``equimanip.envs.make``), its actions appended to ``LOG``
    as ``(setting, seed, action)``. Build with ``functools.partial(RecordingEnv, **make_kw)``."""

    LOG: list[tuple[str, int, np.ndarray]] = []

    def __init__(self, task: str, setting: str = "canonical", seed: int = 0, **kw) -> None:
        from equimanip.envs import make

        self.env, self.setting = make(task, setting=setting, seed=seed, **kw), setting
        self.unwrapped = self.env.unwrapped

    def reset(self, *, seed=None):
        self.seed = seed
        return self.env.reset(seed=seed)

    def step(self, action):
        self.LOG.append((self.setting, self.seed, np.array(action, copy=True)))
        return self.env.step(action)

    def close(self) -> None:
        self.env.close()
