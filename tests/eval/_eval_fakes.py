"""A scripted 'policy' and a fake environment for the evaluator's tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


@dataclass(kw_only=True)
class ScriptedConfig:
    name: str = "scripted"
    n_obs_steps: int = 2
    horizon: int = 4
    n_action_steps: int = 2
    obs_keys: tuple[str, ...] = ("agent_pos",)

    @property
    def action_start(self) -> int:
        return self.n_obs_steps - 1


class ScriptedPolicy(nn.Module):
    """Always moves +x: action[..., 0] = agent_pos x + 1."""

    def __init__(self) -> None:
        super().__init__()
        self.config = ScriptedConfig()
        self.register_buffer("dummy", torch.zeros(1))
        self.calls = 0

    def reset(self) -> None:
        pass

    def predict_action(self, obs, generator=None):
        x = obs["agent_pos"][:, -1]  # (b, 13)
        a = torch.zeros(x.shape[0], self.config.horizon, 10)
        a[..., 0] = x[:, None, 0] + 1.0
        return a


class LineEnv:
    """1-D world: the goal is at +3 for even seeds, at -3 for odd ones; success on reaching it."""

    max_steps = 6

    def __init__(self, task: str, setting: str = "canonical", seed: int = 0, **kw) -> None:
        self.task, self.setting = task, setting
        self.unwrapped = self

    def _obs(self):
        ap = np.zeros(13, np.float32)
        ap[0] = self.x
        return {"agent_pos": ap}

    def reset(self, *, seed=None):
        self.goal = 3.0 if seed % 2 == 0 else -3.0
        self.x, self.t, self._success = 0.0, 0, False
        return self._obs(), {}

    def step(self, action):
        self.x = float(action[0])
        self.t += 1
        self._success = self._success or self.x * np.sign(self.goal) >= abs(self.goal)
        return self._obs(), float(self._success), self._success, self.t >= self.max_steps, {}

    def is_success(self) -> bool:
        return self._success

    def render(self):
        img = np.zeros((16, 16, 3), np.uint8)
        img[:, int(np.clip(self.x + 8, 0, 15))] = 255
        return img


class FailingLineEnv(LineEnv):
    """A LineEnv whose episode ``fail_at = (setting, seed)`` fails on its first step:
    ``how="kill"`` SIGKILLs its own process (a segfault or an out-of-memory kill),
    ``"raise"`` raises RuntimeError, ``"hang"`` sleeps for an hour.
    Picklable through ``functools.partial(FailingLineEnv, fail_at=..., how=...)``."""

    def __init__(self, task, setting="canonical", seed=0, *, fail_at, how="kill", **kw) -> None:
        super().__init__(task, setting, seed)
        self.fail_at, self.how = tuple(fail_at), how

    def reset(self, *, seed=None):
        self.seed = seed
        return super().reset(seed=seed)

    def step(self, action):
        if (self.setting, self.seed) == self.fail_at:
            if self.how == "kill":
                import os
                import signal

                os.kill(os.getpid(), signal.SIGKILL)
            if self.how == "hang":
                import time

                time.sleep(3600)
            raise RuntimeError(f"simulated failure in {self.setting} seed {self.seed}")
        return super().step(action)


class BrokenInWorkerPolicy(ScriptedPolicy):
    """A ScriptedPolicy that cannot be set up in a worker process (its start-up fails there)."""

    def eval(self):
        import multiprocessing

        if multiprocessing.parent_process() is not None:
            raise RuntimeError("simulated start-up failure in a worker")
        return super().eval()
