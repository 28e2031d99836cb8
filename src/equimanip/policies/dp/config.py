"""Diffusion Policy (Chi et al., RSS 2023) configuration."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ..base import PolicyConfig
from ..components import ObsEncoderConfig, SchedulerConfig, UNetConfig
from ..components.image import ImageEncoderConfig

__all__ = ["DPConfig"]


def _dp_encoder() -> ObsEncoderConfig:
    # state: the normalized proprio is the condition as it is (DP's low-dim variant);
    # point cloud: a PointNet (no LayerNorm), as in DP3's "DP with point clouds" baseline
    return ObsEncoderConfig(point_layernorm=False, state_out_dim=0)


def _dp_scheduler() -> SchedulerConfig:
    return SchedulerConfig(
        kind="ddpm", num_train_timesteps=100, num_inference_steps=100, prediction_type="epsilon"
    )


@dataclass(kw_only=True)
class DPConfig(PolicyConfig):
    """``dp``: state (``agent_pos``), wrist-camera (``wrist_rgb``, Diffusion Policy's standard
    image input) or point-cloud observations, DDPM 100 steps, epsilon.

    Sub-configs: ``unet`` (paper widths 256/512/1024; :meth:`cpu` uses 64/128/256),
    ``encoder``, ``scheduler``.
    """

    name: str = "dp"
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

    @classmethod
    def tiny(cls, **kwargs) -> DPConfig:
        """Test sizes: U-Net (16, 32), step embedding 16, small encoders, 4 sampling steps
        (the family's own encoder and scheduler choices otherwise kept)."""
        defaults = {f.name: f for f in dataclasses.fields(cls)}
        sched = dataclasses.replace(defaults["scheduler"].default_factory(), num_inference_steps=4)
        enc = defaults["encoder"].default_factory()
        kwargs.setdefault("scheduler", sched)
        kwargs.setdefault("unet", UNetConfig(down_dims=(16, 32), step_embed_dim=16))
        kwargs.setdefault(
            "encoder",
            dataclasses.replace(
                enc,
                point_channels=(16, 32),
                point_out_dim=16,
                state_hidden=(16,),
                state_out_dim=min(enc.state_out_dim, 16),
                image=ImageEncoderConfig.tiny(),
            ),
        )
        return cls(**kwargs)

    @classmethod
    def cpu(cls, **kwargs) -> DPConfig:
        """The small CPU preset (U-Net 64/128/256; a width-16 ResNet-18 for ``wrist_rgb``)."""
        kwargs.setdefault("unet", UNetConfig.cpu())
        defaults = {f.name: f for f in dataclasses.fields(cls)}
        enc = defaults["encoder"].default_factory()
        kwargs.setdefault(
            "encoder", dataclasses.replace(enc, image=ImageEncoderConfig.cpu(out_dim=64))
        )
        return cls(**kwargs)
