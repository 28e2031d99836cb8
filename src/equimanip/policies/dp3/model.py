"""3D Diffusion Policy: DP3 point encoder (+ state MLP) per frame -> global condition ->
conditional 1-D U-Net that predicts the clean normalized action chunk; DDIM sampling.

==================== ============================== =========================================
input                shape                          frame / units
==================== ============================== =========================================
obs/point_cloud      (b, n_obs_steps, n, 3[+3])     world, metres; sliced to point_dim
obs/agent_pos        (b, n_obs_steps, 13)           world
action (training)    (b, horizon, 10)               world: position, 6-D rotation, finger
==================== ============================== =========================================

Output of ``predict_action``: (b, horizon, 10), world frame.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from ..base import Policy
from ..components import DiffusionHead, ObservationEncoder
from .config import DP3Config

__all__ = ["DP3Policy"]


class DP3Policy(Policy):
    config_class = DP3Config
    dataset_kind = "sequence"

    def __init__(self, config: DP3Config) -> None:
        super().__init__(config)
        self.encoder = ObservationEncoder(
            config.obs_keys, config.n_obs_steps, config.encoder, point_dim=config.point_dim
        )
        self.head = DiffusionHead(
            config.action_dim, self.encoder.out_dim, config.unet, config.scheduler
        )

    def compute_loss(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        obs = self.prepare_obs(batch)  # point cloud (b, t, n, 3): centre + isotropic scale
        action = self.prepare_action(batch)
        cond = self.encoder(obs)  # (b, t * (64 + 64))
        return self.head.loss(action, cond)

    @torch.no_grad()
    def predict_action(
        self, obs: Mapping[str, Tensor], generator: torch.Generator | None = None
    ) -> Tensor:
        cond = self.encoder(self.prepare_obs(obs))
        action = self.head.sample(cond, self.config.horizon, generator=generator)
        return self.normalizer.unnormalize("action", action)  # (b, h, 10) world
