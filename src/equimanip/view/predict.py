"""A trained run's predictions along one store episode, for the viewer: computed when a step is
first asked for (a slider move), then cached.

At step t the policy sees the window the trainer and the rollout controllers give it: the
frames t - n_obs_steps + 1 .. t of ``config.obs_keys`` (the episode's first frame repeated
before its start), plus the episode's instruction for a keyframe policy. It answers an action
chunk (h, 10) whose index ``action_start`` is the action at step t, or one keyframe (1, 10),
world frame.
"""

from __future__ import annotations

import os
import threading
from typing import Any

import numpy as np
import torch

from equimanip.data import ReplayStore
from equimanip.eval import load_for_eval

from .scene import check_episode

__all__ = ["RunPredictions"]


class RunPredictions:
    """Predicted actions of ``run`` (a run directory, a saved policy directory or a policy
    object; loaded as the evaluator loads it) along episode ``episode`` of ``store``.

    Attributes:
        kind: ``"chunk"`` (action-chunk policies) or ``"keyframe"`` (EquAct).
        horizon: actions per prediction (1 for a keyframe policy).
        action_start: index in a chunk of the action at the observed step.
        n_action_steps: actions a rollout executes per chunk.
        n_predictions: predictions computed so far (the cache's misses).

    Raises ValueError naming the run and the key when the store lacks an observation key the
    policy needs.
    """

    def __init__(
        self, run: str | os.PathLike | Any, store: ReplayStore, episode: int, *, seed: int = 0
    ) -> None:
        self.name = str(run) if isinstance(run, (str, os.PathLike)) else type(run).__name__
        self.policy, self.info = load_for_eval(run)
        cfg = self.policy.config
        self.kind = (
            "keyframe" if getattr(self.policy, "dataset_kind", "") == "keyframe" else "chunk"
        )
        self.obs_keys = tuple(cfg.obs_keys)
        self.n_obs_steps = int(cfg.n_obs_steps)
        self.horizon = int(cfg.horizon)
        self.action_start = int(getattr(cfg, "action_start", self.n_obs_steps - 1))
        self.n_action_steps = int(cfg.n_action_steps)
        store.require(self.obs_keys, needed_by=f"run {self.name!r}")
        self.store, self.episode, self.seed = store, check_episode(store, episode), int(seed)
        self._slice = store.episode_slice(self.episode)
        self._instruction = store.instructions[self.episode] if store.instructions else None
        self._cache: dict[int, np.ndarray] = {}
        self._lock = threading.Lock()  # slider callbacks run on a thread pool
        self.n_predictions = 0

    @property
    def n_steps(self) -> int:
        return self._slice.stop - self._slice.start

    def observation(self, step: int) -> dict[str, Any]:
        """The policy's input at ``step``: ``{"obs/<key>": (1, n_obs_steps, ...)}`` tensors
        (floats as float32) and, for a keyframe policy with one, ``"instruction": [str]``."""
        if not 0 <= step < self.n_steps:
            raise ValueError(
                f"step={step} is out of range: episode {self.episode} has {self.n_steps} steps"
            )
        local = np.clip(np.arange(step - self.n_obs_steps + 1, step + 1), 0, self.n_steps - 1)
        idx = local + self._slice.start
        batch: dict[str, Any] = {}
        for k in self.obs_keys:
            x = np.asarray(self.store[k][idx])
            if x.dtype.kind == "f" and x.dtype != np.float32:
                x = x.astype(np.float32)
            batch[f"obs/{k}"] = torch.from_numpy(np.ascontiguousarray(x))[None]
        if self.kind == "keyframe" and self._instruction is not None:
            batch["instruction"] = [self._instruction]
        return batch

    def __call__(self, step: int) -> np.ndarray:
        """The prediction at ``step``: (horizon, 10) float64, world frame (a copy of the cached
        array). The sampling noise is seeded by ``seed + step``: the same answer every time."""
        with self._lock:
            if step not in self._cache:
                self._cache[step] = self._predict(step)
                self.n_predictions += 1
            return self._cache[step].copy()

    def _predict(self, step: int) -> np.ndarray:
        batch = self.observation(step)
        gen = torch.Generator().manual_seed(self.seed + step)
        try:
            with torch.no_grad():
                out = self.policy.predict_action(batch, generator=gen)
        except ValueError as err:
            raise ValueError(
                f"run {self.name!r} on episode {self.episode}, step {step}: {err}"
            ) from err
        want = (1, self.horizon, 10)
        if tuple(out.shape) != want:
            raise ValueError(
                f"run {self.name!r}: predict_action returned shape {tuple(out.shape)}, "
                f"expected {want}"
            )
        return out[0].detach().to("cpu", torch.float64).numpy()
