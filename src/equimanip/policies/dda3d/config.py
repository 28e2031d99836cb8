"""DDA3D configuration: the non-equivariant keyframe baseline (3D Diffuser Actor's design)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from .._validate import check_bool, check_int, check_number
from ..base import PolicyConfig
from ..components.flow import FlowConfig
from ..components.language import LanguageConfig, resolve_language_encoder

__all__ = ["DDA3DConfig"]

_OBS_KEYS = ("point_cloud", "agent_pos", "point_rgb")


@dataclass(kw_only=True)
class DDA3DConfig(PolicyConfig):
    """One observation -> the next keyframe (b, 1, 10), denoised by rectified flow.

    Attributes:
        obs_keys: "point_cloud" and "agent_pos" (required), "point_rgb" (the points' colours:
            the tasks name their targets by colour). No "gravity": the network works on world
            axes, where gravity is always -z.
        input_points: points of the store's cloud the network reads (0: all), evenly spaced
            at evaluation; in training with ``random_input_points`` a random subset per sample.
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
        max_keyframes: predictions per evaluation episode (KeyframeController).
    """

    name: str = "dda3d"
    n_obs_steps: int = 1
    horizon: int = 1
    n_action_steps: int = 1
    obs_keys: tuple[str, ...] = _OBS_KEYS
    input_points: int = 0
    random_input_points: bool = True
    n_points: int = 1024
    dim: int = 120
    heads: int = 4
    context_layers: int = 2
    denoiser_layers: int = 4
    min_wavelength: float = 0.01
    max_wavelength: float = 2.0
    pos_scale: float = 0.0
    rot_loss_weight: float = 1.0
    flow: FlowConfig = field(default_factory=FlowConfig)
    language: LanguageConfig = field(default_factory=LanguageConfig)
    max_keyframes: int = 12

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
        if (self.n_obs_steps, self.horizon, self.n_action_steps) != (1, 1, 1):
            raise ValueError(
                f"DDA3DConfig: {self.n_obs_steps=}, {self.horizon=}, {self.n_action_steps=} "
                "must all be 1 (one observation -> the next keyframe)"
            )
        if self.action_dim != 10 or self.point_dim != 3:
            raise ValueError(
                f"DDA3DConfig: {self.action_dim=} must be 10 and {self.point_dim=} 3 (colours "
                "enter through the 'point_rgb' key)"
            )
        if "point_cloud" not in self.obs_keys or "agent_pos" not in self.obs_keys:
            raise ValueError(f"DDA3DConfig.{self.obs_keys=} must contain point_cloud, agent_pos")
        extra = sorted(set(self.obs_keys) - set(_OBS_KEYS))
        if extra:
            raise ValueError(f"DDA3DConfig.obs_keys: {extra} not observed; dda3d reads {_OBS_KEYS}")
        for f in ("n_points", "dim", "heads", "context_layers", "denoiser_layers",
                  "max_keyframes"):  # fmt: skip
            check_int("DDA3DConfig", f, getattr(self, f))
        check_int("DDA3DConfig", "input_points", self.input_points, 0)
        if self.input_points and self.input_points < self.n_points:
            raise ValueError(
                f"DDA3DConfig: {self.input_points=} must be 0 (all) or >= {self.n_points=}"
            )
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
        check_bool("DDA3DConfig", "random_input_points", self.random_input_points)
        if isinstance(self.flow, dict):
            self.flow = FlowConfig(**self.flow)
        if isinstance(self.language, dict):
            self.language = LanguageConfig(**self.language)
        if not isinstance(self.flow, FlowConfig) or not isinstance(self.language, LanguageConfig):
            raise ValueError("DDA3DConfig: flow and language must be FlowConfig, LanguageConfig")
        # the saved config names the encoder the weights were trained with
        self.language.encoder = resolve_language_encoder(self.language.encoder)
