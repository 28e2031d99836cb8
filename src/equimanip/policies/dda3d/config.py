"""DDA3D configuration: the non-equivariant keyframe baseline (3D Diffuser Actor's design)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from .._validate import check_int, check_number
from ..components.flow import FlowConfig
from ..components.keyframe_config import KeyframeConfig

__all__ = ["DDA3DConfig"]

_OBS_KEYS = ("point_cloud", "agent_pos", "point_rgb")


@dataclass(kw_only=True)
class DDA3DConfig(KeyframeConfig):
    """One observation -> the next keyframe (b, 1, 10), denoised by rectified flow.

    Attributes:
        obs_keys: "point_cloud" and "agent_pos" (required), "point_rgb" (the points' colours:
            the tasks name their targets by colour). No "gravity": the network works on world
            axes, where gravity is always -z.
        input_points, random_input_points, max_keyframes: see :class:`KeyframeConfig`.
        n_points: context tokens: farthest-point samples of the input points.
        dim, heads: token width and attention heads (``dim / heads`` divisible by 6: the 3-D
            rotary code gives each axis a third of every head's channels, in pairs).
        context_layers: relative self-attention layers over the scene and the gripper token,
            each followed by cross-attention to the instruction's tokens.
        denoiser_layers: layers of the keyframe token: relative cross-attention to the
            context, cross-attention to the instruction, adaLN on the flow time.
        min_wavelength, max_wavelength: the rotary code's shortest and longest wavelength
            (metres; geometric in between).
        pos_scale: the noise's scale of the keyframe position about the gripper (metres);
            0 = fitted: the RMS distance of the training keyframes from the gripper.
        rot_loss_weight: the rotation velocity's weight in the loss (position's is 1).
        flow: the rectified-flow times and integrator (components/flow.py).
        language: the instruction's token table; only its ``encoder``, ``max_tokens`` and
            ``learned_dim`` are used (the tokens are attended to directly, as in 3DDA).
    """

    name: str = "dda3d"
    obs_keys: tuple[str, ...] = _OBS_KEYS
    dim: int = 120
    heads: int = 4
    context_layers: int = 2
    denoiser_layers: int = 4
    min_wavelength: float = 0.01
    max_wavelength: float = 2.0
    pos_scale: float = 0.0
    rot_loss_weight: float = 1.0
    flow: FlowConfig = field(default_factory=FlowConfig)

    presets: ClassVar[dict[str, dict[str, Any]]] = {
        # tests: 32 context points, one layer each, a learned language table, no colours
        "tiny": dict(
            obs_keys=("point_cloud", "agent_pos"),
            n_points=32,
            dim=24,
            heads=2,
            context_layers=1,
            denoiser_layers=1,
            flow=dict(num_inference_steps=3),
            language=dict(encoder="learned", learned_dim=16),
        ),
        # 2 CPU cores: 256 of 512 input points, width 96
        "cpu": dict(
            input_points=512,
            n_points=256,
            dim=96,
            denoiser_layers=3,
        ),
        "paper": dict(),
    }

    def __post_init__(self) -> None:
        super().__post_init__()
        for f in ("dim", "heads", "context_layers", "denoiser_layers"):
            check_int("DDA3DConfig", f, getattr(self, f))
        if self.dim % self.heads or (self.dim // self.heads) % 6:
            raise ValueError(
                f"DDA3DConfig: {self.dim=} / {self.heads=} must be a whole multiple of 6 (the "
                "rotary code's channel pairs, a third per axis)"
            )
        for f in ("min_wavelength", "max_wavelength", "rot_loss_weight"):
            check_number("DDA3DConfig", f, getattr(self, f))
        check_number("DDA3DConfig", "pos_scale", self.pos_scale, strict=False)
        if self.min_wavelength > self.max_wavelength:
            raise ValueError(
                f"DDA3DConfig: {self.min_wavelength=} must be <= {self.max_wavelength=}"
            )
        if isinstance(self.flow, dict):
            self.flow = FlowConfig(**self.flow)
        if not isinstance(self.flow, FlowConfig):
            raise ValueError(f"DDA3DConfig.flow must be a FlowConfig: {self.flow!r}")
