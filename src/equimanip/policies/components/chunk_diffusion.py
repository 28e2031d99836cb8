"""The Diffusion Policy network, shared by ``dp`` and ``dp3``: observation encoder -> global
condition -> conditional 1-D U-Net denoiser of the normalized action chunk.

``ChunkDiffusionConfig`` holds its fields and checks (Diffusion Policy's defaults: DDPM 100,
epsilon); each family subclasses both with its own name and defaults (DP3: its point encoder,
sample prediction, DDIM 10, U-Net widths).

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
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..base import Policy, PolicyConfig
from .diffusion import SchedulerConfig
from .encoders import ObsEncoderConfig, ObservationEncoder
from .head import DiffusionHead
from .unet1d import UNetConfig

__all__ = ["ChunkDiffusionConfig", "ChunkDiffusionPolicy"]


def _dp_encoder() -> ObsEncoderConfig:
    # state: the normalized proprio is the condition as it is (DP's low-dim variant);
    # point cloud: a PointNet (no LayerNorm), as in DP3's "DP with point clouds" baseline
    return ObsEncoderConfig(point_layernorm=False, state_out_dim=0)


def _dp_scheduler() -> SchedulerConfig:
    return SchedulerConfig(
        kind="ddpm", num_train_timesteps=100, num_inference_steps=100, prediction_type="epsilon"
    )


@dataclass(kw_only=True)
class ChunkDiffusionConfig(PolicyConfig):
    """The fields of the Diffusion Policy network (Diffusion Policy's defaults: state, image or
    point-cloud observations, DDPM 100 steps, epsilon).

    Sub-configs: ``unet`` (paper widths 256/512/1024; :meth:`cpu` uses 64/128/256),
    ``encoder``, ``scheduler``.
    """

    obs_keys: tuple[str, ...] = ("agent_pos",)
    unet: UNetConfig = field(default_factory=UNetConfig)
    encoder: ObsEncoderConfig = field(default_factory=_dp_encoder)
    scheduler: SchedulerConfig = field(default_factory=_dp_scheduler)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.horizon % self.unet.time_divisor:
            raise ValueError(
                f"{self.horizon=} must be a multiple of {self.unet.time_divisor} "
                f"(2 ** (len(unet.down_dims) - 1), {self.unet.down_dims=})"
            )


class ChunkDiffusionPolicy(Policy):
    """Encoder + diffusion head over an action chunk (subclass it with ``config_class``)."""

    config_class = ChunkDiffusionConfig
    dataset_kind = "sequence"

    def __init__(self, config: ChunkDiffusionConfig) -> None:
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
