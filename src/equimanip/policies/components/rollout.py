"""What the rollout controllers (``ChunkedController``, ``KeyframeController``) share: one
observation frame as tensors on the policy's device, and a prediction in eval mode."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

__all__ = ["frame_tensors", "predict_in_eval_mode"]


def frame_tensors(
    obs: Mapping[str, Any], keys: tuple[str, ...], policy: Any, who: str
) -> dict[str, torch.Tensor]:
    """One unbatched observation frame ``{key: array (...)}`` -> ``{key: tensor (...)}`` for
    ``keys``, floating values as float32, on the policy's device (its buffers'); ValueError
    naming ``who`` if a key is missing. Extra keys are ignored."""
    device = next(policy.buffers(), torch.empty(0)).device
    frame = {}
    for k in keys:
        if k not in obs:
            raise ValueError(f"{who}: observation lacks key {k!r}; got {sorted(obs)}")
        x = torch.as_tensor(np.asarray(obs[k]) if not torch.is_tensor(obs[k]) else obs[k])
        if x.is_floating_point():
            x = x.to(torch.float32)
        frame[k] = x.to(device)
    return frame


def predict_in_eval_mode(
    policy: Any, batch: Mapping[str, Any], generator: torch.Generator | None
) -> torch.Tensor:
    """``policy.predict_action(batch, generator=generator)`` in eval mode without gradients;
    the policy's training flag is restored afterwards."""
    was_training = policy.training
    policy.eval()
    with torch.no_grad():
        out = policy.predict_action(batch, generator=generator)
    policy.train(was_training)
    return out
