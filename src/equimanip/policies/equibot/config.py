"""EquiBot configuration and its presets ("tiny", "cpu", "paper")."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from .._validate import (
    check_bool,
    check_choice,
    check_instance,
    check_int,
    check_ints,
    check_number,
    check_obs_keys,
    check_unet,
)
from ..base import PolicyConfig
from ..components import SchedulerConfig
from .encoder import GROUPS, POOLINGS
from .unet import default_scalar_widths

__all__ = ["EquiBotConfig"]

_OBS_KEYS = ("point_cloud", "agent_pos", "gravity", "point_rgb")


@dataclass(kw_only=True)
class EquiBotConfig(PolicyConfig):
    """SIM(3)-equivariant diffusion policy (EquiBot, CoRL 2024). The field defaults are the
    "cpu" preset's sizes with every frame and point encoded; ``EquiBotConfig.preset("cpu")``
    / ``("paper")`` give the presets (see ``presets``).

    Attributes:
        obs_keys: "point_cloud" and "agent_pos", and "gravity" (the unit direction of gravity,
            a vector input that rotates with the scene) unless left out; "point_rgb" (each
            point's colour, invariant scalars; not in the paper) gates the encoder's point
            features and its keypoints' logits (see SIM3Encoder's point_features).
        encoder_hidden: vector channels of the point encoder (paper 128).
        encoder_latent: vector channels of the equivariant latent (invariant latent: 3x).
        encoder_layers: [feature, global mean] blocks of the encoder (paper 4).
        knn_k: neighbours per point for the encoder's edge features (paper 8).
        encoder_pooling: the encoder's pool over points: "mean" (paper) or "max" (VN max-pool).
        encoder_keypoints: attention keypoints added to the encoder's vector latent (0: none, the
            paper; see SIM3Encoder): softmax-weighted means of the points, one per learned
            weighting, that can single out a small object.
        encoder_context: the point encoder also sees the latest gripper position, its two axes
            and gravity (if observed) as vector channels of every point (not in the paper; see
            SIM3Encoder), so it can measure the points against the robot and "down".
        group: "sim3" (paper; scale from each cloud's spread) or "se3" (fixed scale: rigid
            motions only).
        encode_all_frames: encode every observed point cloud (else only the latest).
        input_points: encode at most this many points per cloud, taken at evenly spaced
            indices (a choice independent of the coordinates, so still exactly equivariant);
            0 = all points. The encoder's per-edge layer is the training cost on a CPU.
        widths: U-Net vector channels per level (paper 256/512/1024).
        scalar_widths: U-Net scalar channels per level (empty: widths // 2, at least 8).
        kernel_size: U-Net temporal kernel (odd).
        step_embed_dim: diffusion-step embedding width (even).
        scheduler: the shared diffusion sampler (diffusers DDPM / DDIM): the paper uses DDPM
            with 100 steps in simulation and DDIM with 8 on the real robot.
        position_margin: the normaliser's scale for canonical positions is the largest canonical
            norm seen when fitting times this margin (> 1 leaves room for chunks reaching
            further, at the price of resolution; the sampler clips to the unit cube).
    """

    presets: ClassVar[dict[str, dict[str, Any]]] = {
        # tests: horizon 8, encoder 8 x 1 layer, U-Net (8, 16), DDIM 8
        "tiny": dict(
            horizon=8,
            n_action_steps=4,
            encoder_hidden=8,
            encoder_latent=4,
            encoder_layers=1,
            widths=(8, 16),
            scalar_widths=(8, 8),
            step_embed_dim=8,
        ),
        # the field defaults' sizes, small enough to train on 2 CPU cores; latest cloud only, at
        # most 128 points (the encoder's per-edge layer costs 3.5x less than at 256 points); the
        # encoder sees the gripper and gravity and adds 8 keypoints (not in the paper)
        "cpu": dict(
            encoder_context=True,
            encoder_keypoints=8,
            encode_all_frames=False,
            input_points=128,
        ),
        # the paper: encoder 4 layers x 128, U-Net 256/512/1024, DDPM 100
        "paper": dict(
            encoder_hidden=128,
            encoder_latent=64,
            encoder_layers=4,
            widths=(256, 512, 1024),
            step_embed_dim=128,
            scheduler=dict(kind="ddpm", num_train_timesteps=100, num_inference_steps=100),
        ),
    }
    renamed_fields: ClassVar[dict[str, str]] = {"encoder_points": "input_points"}

    name: str = "equibot"
    obs_keys: tuple[str, ...] = ("point_cloud", "agent_pos", "gravity")
    encoder_hidden: int = 32
    encoder_latent: int = 16
    encoder_layers: int = 2
    knn_k: int = 8
    encoder_pooling: str = "mean"
    encoder_keypoints: int = 0
    encoder_context: bool = False
    group: str = "sim3"
    encode_all_frames: bool = True
    input_points: int = 0
    widths: tuple[int, ...] = (32, 64, 128)
    scalar_widths: tuple[int, ...] = ()
    kernel_size: int = 5
    step_embed_dim: int = 64
    scheduler: SchedulerConfig = field(
        default_factory=lambda: SchedulerConfig(
            kind="ddim", num_train_timesteps=100, num_inference_steps=8
        )
    )
    position_margin: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self.widths = tuple(self.widths)
        self.scalar_widths = tuple(self.scalar_widths)
        who = "EquiBotConfig"
        for f in (
            "encoder_hidden",
            "encoder_latent",
            "encoder_layers",
            "knn_k",
            "kernel_size",
            "step_embed_dim",
        ):
            check_int(who, f, getattr(self, f))
        check_choice(who, "group", self.group, GROUPS)
        check_choice(who, "encoder_pooling", self.encoder_pooling, POOLINGS)
        check_bool(who, "encoder_context", self.encoder_context)
        check_int(who, "encoder_keypoints", self.encoder_keypoints, 0, "(0 = none)")
        check_int(who, "input_points", self.input_points, 0, "(0 = all)")
        if self.input_points and self.input_points < self.knn_k + 1:
            raise ValueError(
                f"{who}.{self.input_points=} must be 0 (all) or >= knn_k + 1 = {self.knn_k + 1}"
            )
        check_obs_keys(who, self.obs_keys, _OBS_KEYS, self.name)
        if self.action_dim != 10:
            raise ValueError(f"{self.action_dim=} must be 10 (position + 6-D rotation + finger)")
        check_ints(who, "widths", self.widths)
        if self.scalar_widths:
            check_ints(who, "scalar_widths", self.scalar_widths)
            if len(self.scalar_widths) != len(self.widths):
                raise ValueError(f"{self.scalar_widths=} must be empty or match {self.widths=}")
        check_unet(who, self, "widths", "step_embed_dim")
        check_instance(who, "scheduler", self.scheduler, SchedulerConfig)
        check_number(who, "position_margin", self.position_margin, 1.0, strict=False)

    @property
    def unet_scalar_widths(self) -> tuple[int, ...]:
        return self.scalar_widths or default_scalar_widths(self.widths)

    @property
    def encoder_points(self) -> int:
        """Deprecated name of :attr:`input_points` (read-only)."""
        return self.input_points


# the old names (the equibot package exports them)
