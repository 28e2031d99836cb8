"""3D Diffusion Policy (Ze et al., RSS 2024) configuration."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from ..components import ObsEncoderConfig, SchedulerConfig, UNetConfig
from ..components.chunk_diffusion import ChunkDiffusionConfig
from ..components.presets import CHUNK_DIFFUSION_PRESETS, merge_presets

__all__ = ["DP3Config"]


def _dp3_unet() -> UNetConfig:
    return UNetConfig(down_dims=(512, 1024, 2048), step_embed_dim=128)


def _dp3_encoder() -> ObsEncoderConfig:
    # DP3 encoder: point MLP 3->64->128->256 (LayerNorm + ReLU), max-pool, -> 64;
    # state MLP 13 -> 64 -> 64
    return ObsEncoderConfig(
        point_channels=(64, 128, 256),
        point_out_dim=64,
        point_layernorm=True,
        state_hidden=(64,),
        state_out_dim=64,
    )


def _dp3_scheduler() -> SchedulerConfig:
    return SchedulerConfig(
        kind="ddim", num_train_timesteps=100, num_inference_steps=10, prediction_type="sample"
    )


@dataclass(kw_only=True)
class DP3Config(ChunkDiffusionConfig):
    """``dp3``: point cloud + proprio, DDIM 10 steps, predicts the clean sample. Diffusion
    Policy's config with DP3's defaults, window 2 / 4 / 3 included (the horizon check is
    inherited).

    Sub-configs: ``unet`` (DP3's widths 512/1024/2048; the "cpu" preset 64/128/256),
    ``encoder``, ``scheduler``. Presets: "tiny" (tests), "cpu" (Diffusion Policy's).
    """

    # the tests' state MLP is 16 wide (DP's state goes unencoded)
    presets: ClassVar[dict[str, dict[str, Any]]] = merge_presets(
        CHUNK_DIFFUSION_PRESETS, {"tiny": dict(encoder=dict(state_out_dim=16))}
    )

    name: str = "dp3"
    # DP3's own window (its released config): 2 observed steps, a 4-step chunk, 3 executed,
    # so the policy re-plans every 0.3 s; Diffusion Policy's 16 / 8 is DPConfig's default
    horizon: int = 4
    n_action_steps: int = 3
    obs_keys: tuple[str, ...] = ("point_cloud", "agent_pos")
    unet: UNetConfig = field(default_factory=_dp3_unet)
    encoder: ObsEncoderConfig = field(default_factory=_dp3_encoder)
    scheduler: SchedulerConfig = field(default_factory=_dp3_scheduler)

    def __post_init__(self) -> None:
        super().__post_init__()
        if "point_cloud" not in self.obs_keys:
            raise ValueError(
                f"{self.obs_keys=} must contain 'point_cloud' (dp3 is a point-cloud "
                "policy; use dp for state-only)"
            )
