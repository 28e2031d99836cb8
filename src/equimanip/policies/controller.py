"""ChunkedController: the one rollout controller of every action-chunk policy.

Keeps the last ``n_obs_steps`` observations (the first frame of an episode is repeated to fill
the history) and a queue of ``n_action_steps`` actions; predicts a new chunk when the queue is
empty::

    ctrl = ChunkedController(policy)
    ctrl.reset()
    while not done:
        action = ctrl.act(obs)      # obs: {key: (...)} one unbatched frame, world frame
        obs, ... = env.step(action) # action: (10,) numpy float32
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from .components.rollout import frame_tensors, predict_in_eval_mode

__all__ = ["ChunkedController"]


class ChunkedController:
    """Observation history + action queue around ``policy.predict_action``.

    Args:
        policy: a :class:`~equimanip.policies.Policy` (``config.n_obs_steps``,
            ``config.n_action_steps``, ``config.action_start``, ``config.obs_keys``).
        generator: optional ``torch.Generator`` passed to ``predict_action`` (reproducible
            rollouts); on the policy's device.
        n_action_steps: override of ``config.n_action_steps`` (actions executed per chunk).
    """

    def __init__(
        self,
        policy: Any,
        *,
        generator: torch.Generator | None = None,
        n_action_steps: int | None = None,
    ) -> None:
        cfg = policy.config
        self.policy = policy
        self.generator = generator
        self.n_obs_steps = int(cfg.n_obs_steps)
        start = int(getattr(cfg, "action_start", cfg.n_obs_steps - 1))
        n_act = int(cfg.n_action_steps if n_action_steps is None else n_action_steps)
        if n_act < 1 or start + n_act > cfg.horizon:
            raise ValueError(
                f"n_action_steps={n_act} must be in [1, horizon - action_start = "
                f"{cfg.horizon - start}]"
            )
        self.action_start, self.n_action_steps = start, n_act
        self.obs_keys = tuple(cfg.obs_keys)
        self._history: deque[dict[str, torch.Tensor]] = deque(maxlen=self.n_obs_steps)
        self._queue: deque[np.ndarray] = deque()
        self.n_predictions = 0

    def reset(self) -> None:
        """Start a new episode: clear history and queue, and reset the policy."""
        self._history.clear()
        self._queue.clear()
        self.policy.reset()

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """One unbatched observation frame ``{key: array (...)}`` -> action (action_dim,)
        float32, world frame. Extra keys are ignored; a missing key raises ValueError."""
        batch = self.begin_act(obs)
        return self.end_act(None if batch is None else self._predict(batch))

    # ``act`` in two halves, for a caller that runs the prediction itself (the policy server
    # predicts the chunks of several controllers in one batched forward): ``begin_act(obs)``
    # records the frame and returns the policy's input when a chunk is due, else None;
    # ``end_act(chunk)`` takes ``predict_action(batch, generator=self.generator)`` (or None)
    # and returns the action. ``act(obs)`` is ``end_act(predict(begin_act(obs)))``.
    def begin_act(self, obs: Mapping[str, Any]) -> dict[str, torch.Tensor] | None:
        """Record one frame; ``{key: (1, n_obs_steps, ...)}`` if the queue is empty."""
        frame = frame_tensors(obs, self.obs_keys, self.policy, "ChunkedController")
        if not self._history:
            for _ in range(self.n_obs_steps):
                self._history.append(frame)
        else:
            self._history.append(frame)
        if self._queue:
            return None
        return {k: torch.stack([f[k] for f in self._history])[None] for k in self.obs_keys}

    def end_act(self, chunk: torch.Tensor | None) -> np.ndarray:
        """The action to execute now; ``chunk`` (1, horizon, action_dim) is the prediction on
        :meth:`begin_act`'s batch (None when it returned None)."""
        if chunk is not None:
            chunk = chunk[0, self.action_start : self.action_start + self.n_action_steps]
            self._queue.extend(chunk.detach().to("cpu", torch.float32).numpy())
            self.n_predictions += 1
        return self._queue.popleft()

    def _predict(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return predict_in_eval_mode(self.policy, batch, self.generator)
