"""Diffusion Policy: observation encoder -> global condition -> conditional 1-D U-Net denoiser
of the normalized action chunk (DDPM, epsilon prediction).

==================== ============================== =========================================
input                shape                          frame / units
==================== ============================== =========================================
obs/agent_pos        (b, n_obs_steps, 13)           world, metres (+ rotation, opening)
obs/point_cloud      (b, n_obs_steps, n, 3[+3])     world, metres (only if in obs_keys)
action (training)    (b, horizon, 10)               world: position, 6-D rotation, finger
==================== ============================== =========================================

Output of ``predict_action``: (b, horizon, 10), world frame; the 6-D rotation is not
re-orthonormalized (use ``rotation_6d_to_matrix``).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from ..base import Policy
from ..components import DiffusionHead, ObservationEncoder
from .config import DPConfig

__all__ = ["DPPolicy"]


class DPPolicy(Policy):
    config_class = DPConfig
    dataset_kind = "sequence"

    def __init__(self, config: DPConfig) -> None:
        super().__init__(config)
        self.encoder = ObservationEncoder(
            config.obs_keys, config.n_obs_steps, config.encoder, point_dim=config.point_dim
        )
        self.head = DiffusionHead(
            config.action_dim, self.encoder.out_dim, config.unet, config.scheduler
        )

    def compute_loss(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        obs = self.prepare_obs(batch)
        action = self.prepare_action(batch)  # (b, h, 10) normalized
        cond = self.encoder(obs)  # (b, t * c)
        return self.head.loss(action, cond)

    @torch.no_grad()
    def predict_action(
        self, obs: Mapping[str, Tensor], generator: torch.Generator | None = None
    ) -> Tensor:
        cond = self.encoder(self.prepare_obs(obs))
        action = self.head.sample(cond, self.config.horizon, generator=generator)
        return self.normalizer.unnormalize("action", action)  # (b, h, 10) world
