"""Conditional diffusion head over action chunks: :class:`ConditionalUnet1D` + sampler.

Shared by dp and dp3 (and any family whose trunk is Diffusion Policy's U-Net).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .diffusion import DiffusionSampler, SchedulerConfig
from .unet1d import ConditionalUnet1D, UNetConfig

__all__ = ["DiffusionHead"]


class DiffusionHead(nn.Module):
    """Denoise normalized action chunks (b, h, action_dim) given a global condition (b, d)."""

    def __init__(
        self, action_dim: int, cond_dim: int, unet: UNetConfig, scheduler: SchedulerConfig
    ) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.unet = ConditionalUnet1D(action_dim, cond_dim, unet)
        self.sampler = DiffusionSampler(scheduler)

    def loss(self, action: Tensor, cond: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Normalized action (b, h, a), cond (b, d) -> (MSE loss, metrics)."""
        noisy, target, t = self.sampler.noise(action)
        pred = self.unet(noisy, t, cond)
        loss = F.mse_loss(pred, target)
        return loss, {"loss": loss.detach()}

    def sample(
        self,
        cond: Tensor,
        horizon: int,
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        """cond (b, d) -> normalized action chunk (b, horizon, a)."""
        shape = (cond.shape[0], horizon, self.action_dim)
        return self.sampler.sample(
            lambda x, t: self.unet(x, t, cond),
            shape,
            generator=generator,
            noise=noise,
            device=cond.device,
            dtype=cond.dtype,
        )
