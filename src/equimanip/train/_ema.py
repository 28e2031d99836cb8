"""Exponential moving average of a model's weights, with Diffusion Policy's power schedule."""

from __future__ import annotations

import copy

import torch
from torch import nn

__all__ = ["EMA", "ema_decay"]


def ema_decay(
    updates: int,
    *,
    inv_gamma: float = 1.0,
    power: float = 0.75,
    min_value: float = 0.0,
    max_value: float = 0.9999,
) -> float:
    """Decay used for EMA update number ``updates`` (1-based).

    ``k = updates - 1``; decay = 1 - (1 + k / inv_gamma) ** -power, clamped to
    [min_value, max_value]; the first update (k = 0) has decay 0, i.e. copies the weights.
    With power 0.75 the decay reaches 0.999 after ~10k updates and 0.9999 after ~215k.
    """
    k = max(0, updates - 1)
    if k == 0:
        return 0.0
    value = 1.0 - (1.0 + k / inv_gamma) ** -power
    return max(min_value, min(value, max_value))


class EMA:
    """A frozen copy of ``model`` whose floating-point parameters track an EMA.

    Buffers (normalizer statistics, BatchNorm statistics) are copied, not averaged.
    """

    def __init__(
        self,
        model: nn.Module,
        *,
        inv_gamma: float = 1.0,
        power: float = 0.75,
        min_value: float = 0.0,
        max_value: float = 0.9999,
    ) -> None:
        self.model = copy.deepcopy(model).eval()
        self.model.requires_grad_(False)
        self.inv_gamma, self.power = inv_gamma, power
        self.min_value, self.max_value = min_value, max_value
        self.updates = 0
        self.decay = 0.0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """One EMA step towards ``model`` (same architecture as the copy)."""
        self.updates += 1
        self.decay = d = ema_decay(
            self.updates,
            inv_gamma=self.inv_gamma,
            power=self.power,
            min_value=self.min_value,
            max_value=self.max_value,
        )
        for p_ema, p in zip(self.model.parameters(), model.parameters(), strict=True):
            if p_ema.dtype.is_floating_point and p.requires_grad:
                p_ema.mul_(d).add_(p.detach(), alpha=1.0 - d)
            else:
                p_ema.copy_(p.detach())
        for b_ema, b in zip(self.model.buffers(), model.buffers(), strict=True):
            b_ema.copy_(b)

    def state(self) -> dict:
        """JSON-serialisable scalars (the weights are ``self.model.state_dict()``)."""
        return {"updates": self.updates, "decay": self.decay}

    def load_state(self, state: dict) -> None:
        self.updates = int(state["updates"])
        self.decay = float(state["decay"])
