"""E3Flow and SDP configurations and their presets ("tiny", "cpu", "paper").

Both families share one spherical-harmonic point encoder and one SH temporal U-Net (SDTU);
``E3FlowConfig`` adds the wrist-camera branch (``wrist_rgb`` in ``obs_keys``) and a rectified
flow, ``SDPConfig`` keeps the point branch only and trains as diffusion (DDPM 100 / DDIM 10).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from ..base import PolicyConfig
from ..components import FlowConfig, ImageEncoderConfig, SchedulerConfig

__all__ = [
    "ACTIVATIONS",
    "E3FlowConfig",
    "PRESETS",
    "SDPConfig",
    "SphericalPolicyConfig",
    "e3flow_preset",
    "sdp_preset",
]

ACTIVATIONS = ("gate", "s2")
# the gripper axes the network observes, and how many l = 1 vectors each gives
GRIPPER_AXES = {"xy": 2, "approach": 1}
_POINT_KEYS = ("point_cloud", "agent_pos", "gravity", "point_rgb")


def _pos_int(owner: str, name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"{owner}.{name}={v!r} must be a positive int")


def _pos_ints(owner: str, name: str, v: tuple, min_len: int = 1) -> None:
    if len(v) < min_len or any(isinstance(i, bool) or not isinstance(i, int) or i < 1 for i in v):
        raise ValueError(f"{owner}.{name}={v!r} must hold >= {min_len} positive ints")


@dataclass(kw_only=True)
class SphericalPolicyConfig(PolicyConfig):
    """Fields shared by ``e3flow`` and ``sdp`` (the encoder, the U-Net, the canonical frame).

    Attributes:
        obs_keys: "point_cloud" and "agent_pos" (required); "gravity" (the unit "down", an
            l = 1 input that rotates with the scene); "point_rgb" (per-point colours, invariant
            l = 0 inputs; without them each point's l = 0 input is a constant); e3flow also
            "wrist_rgb" (the wrist image, type-0 only through FEM).
        lmax: SH degree of the encoder's and the U-Net's features (types 0..lmax; paper 2).
        encoder_points: points of the latest cloud encoded, taken at evenly spaced indices
            (a choice independent of the coordinates: the symmetry stays exact; a random
            subset in training with ``random_input_points``); 0 = all.
        encoder_samples: points kept by farthest-point sampling at each level (each level
            max-pools and attends from the previous level's points to its samples); the last
            level then pools to ONE node at the gripper, the condition.
        encoder_channels: SH channels of the point embedding and of each level (len =
            len(encoder_samples) + 1); the gripper node has ``cond_channels``.
        cond_channels: channels of the condition (the gripper node + proprio, after FEM).
        knn_k: neighbours of every sampled point among the previous level's points.
        heads: attention heads of every graph-attention block.
        edge_r_max: the first level's radial-basis range in canonical metres (lengths at the
            reference scene size); it doubles at each level (the samples thin out by about
            2x in spacing), and the gripper node's block uses the last level's range x 2.
        n_rbf: Gaussian radial basis functions per edge length.
        activation: "gate" (NormGate: exact, the default) or "s2" (EquiformerV2's separable
            S2 activation, equivariant up to its grid's aliasing) in the encoder's
            feed-forward blocks and the U-Net.
        unet_widths: SH channels per U-Net level; the chunk halves in time between levels
            (16 -> 8 -> 4 for three levels), so horizon must divide by 2**(levels - 1).
        kernel_size: the U-Net's temporal kernel (odd).
        time_embed_dim: width of the invariant flow-time / diffusion-step embedding.
        position_margin: the normaliser's isotropic scale of the canonical positions is the
            largest one seen at fit times this margin (>= 1).
        noise_draws: (noise, time) pairs drawn per observation in training: the condition
            (point encoder, image) is computed once and the U-Net runs on ``noise_draws``
            copies of the batch, so a step sees that many denoising targets per observation
            for the cost of a wider U-Net batch (on a CPU the small layers cost per call more
            than per sample: 2 draws cost ~1.2x a step of 1 at the `cpu` sizes, batch 16).
        random_input_points: in training (``policy.train()``) the ``encoder_points`` are a
            random subset of the latest cloud instead (all its points in a random order when
            it has no more), a new draw per sample and step, so the encoder never sees one
            fixed point set per frame (as EquAct's field of that name); evaluation and fitting
            keep the evenly spaced ones. The draw ignores the coordinates: the symmetry stays
            exact. 128 of 256 points scored lower on `open_drawer` (40 against 65%) and no
            higher on `pick_place` (75%; docs/e3flow.md), so it is off by default.
        encoder_gripper_axes: the gripper's observed axes (``gripper_axes``: x / y, or its
            approach axis) as l = 1 inputs of every point of the encoder (True), or only in
            the condition's proprio (False): without them the
            scene's encoding does not depend on the gripper's orientation, and a scene turned
            about the vertical through the gripper (a fixture at another azimuth) is encoded
            as the turned encoding, exactly. On `open_drawer` False scored lower (52 against
            65%, docs/e3flow.md), so True stays.
        encoder_keypoints: K attention keypoints added to the condition (0: none, the
            paper): softmax-weighted means of the first level's sample positions, weights
            from their invariant features, as EquiBot's encoder has (``encoder_keypoints``
            there); each is an l = 1 vector that can single out a small part more finely
            than the one pooled gripper node. 8 scored 60% on `open_drawer` (65% without;
            docs/e3flow.md), so the default stays 0.
        gripper_axes: which of the gripper's axes the network observes (in the encoder's
            points and in the condition's proprio): "xy" (its x and y axes: the whole
            orientation, the paper) or "approach" (its z axis only, x × y: the direction it
            points, not its roll about it). With "approach" a scene turned about the gripper's
            approach axis is the same input turned: a top-down gripper over a fixture at any
            azimuth sees one of the demonstrations' scenes turned, exactly (no wrist camera:
            the image sees the roll). The sampler's frame still uses the whole orientation.
            On `open_drawer` E3Flow with "approach" scored 53% (65 with "xy"; its failures no
            longer follow the drawer's azimuth), with "approach" and its wrist image turned at
            random in training (``image.rotation_deg=180``) 89% (16% on `slope_store`, 4 with
            "xy"), and SDP, whose input then is blind to the roll, 77% (65 with "xy"). On
            `pick_place` "approach" scored 49–50% with
            or without the turns (85 with "xy"): its expert grasps the cube at the one of four
            yaws nearest the gripper's, a choice the roll decides (docs/e3flow.md). A per-task
            choice, so "xy" stays.
    """

    obs_keys: tuple[str, ...] = ("point_cloud", "agent_pos", "gravity")
    lmax: int = 2
    encoder_points: int = 1024
    encoder_samples: tuple[int, ...] = (256, 64, 16)
    encoder_channels: tuple[int, ...] = (32, 64, 64, 128)
    cond_channels: int = 128
    knn_k: int = 16
    heads: int = 4
    edge_r_max: float = 0.15
    n_rbf: int = 16
    activation: str = "gate"
    unet_widths: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    time_embed_dim: int = 128
    position_margin: float = 1.0
    noise_draws: int = 1
    random_input_points: bool = False
    encoder_gripper_axes: bool = True
    encoder_keypoints: int = 0
    gripper_axes: str = "xy"

    def __post_init__(self) -> None:
        super().__post_init__()
        who = type(self).__name__
        self.encoder_samples = tuple(self.encoder_samples)
        self.encoder_channels = tuple(self.encoder_channels)
        self.unet_widths = tuple(self.unet_widths)
        for f in ("lmax", "cond_channels", "knn_k", "heads", "n_rbf", "kernel_size", "noise_draws"):
            _pos_int(who, f, getattr(self, f))
        for f in ("random_input_points", "encoder_gripper_axes"):
            if not isinstance(getattr(self, f), bool):
                raise ValueError(f"{who}.{f}={getattr(self, f)!r} must be a bool")
        if self.gripper_axes not in GRIPPER_AXES:
            raise ValueError(
                f"{who}.gripper_axes={self.gripper_axes!r} must be one of {sorted(GRIPPER_AXES)}"
            )
        _pos_ints(who, "encoder_samples", self.encoder_samples)
        _pos_ints(who, "encoder_channels", self.encoder_channels, 2)
        _pos_ints(who, "unet_widths", self.unet_widths)
        if len(self.encoder_channels) != len(self.encoder_samples) + 1:
            raise ValueError(
                f"{who}: len({self.encoder_channels=}) must be len({self.encoder_samples=}) + 1"
                " (the embedding's channels, then one per level)"
            )
        if list(self.encoder_samples) != sorted(self.encoder_samples, reverse=True):
            raise ValueError(f"{who}.{self.encoder_samples=} must not increase")
        k = self.encoder_keypoints
        if isinstance(k, bool) or not isinstance(k, int) or k < 0:
            raise ValueError(f"{who}.{self.encoder_keypoints=} must be an int >= 0 (0 = none)")
        p = self.encoder_points
        if isinstance(p, bool) or not isinstance(p, int) or p < 0:
            raise ValueError(f"{who}.{self.encoder_points=} must be an int >= 0 (0 = all)")
        if p and p < self.encoder_samples[0]:
            raise ValueError(
                f"{who}: {self.encoder_points=} must be 0 (all) or >= encoder_samples[0] = "
                f"{self.encoder_samples[0]}"
            )
        if not self.edge_r_max > 0:
            raise ValueError(f"{who}.{self.edge_r_max=} must be > 0")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"{who}.{self.activation=} must be one of {ACTIVATIONS}")
        # every graph-attention block splits its output channels over the heads
        bad = [ch for ch in (*self.encoder_channels[1:], self.cond_channels) if ch % self.heads]
        if bad:
            raise ValueError(
                f"{who}: encoder_channels[1:] and cond_channels must divide by {self.heads=}; "
                f"{bad} do not"
            )
        if self.horizon % 2 ** (len(self.unet_widths) - 1):
            raise ValueError(
                f"{who}: {self.horizon=} must be divisible by 2**(len(unet_widths)-1) = "
                f"{2 ** (len(self.unet_widths) - 1)}"
            )
        if self.kernel_size % 2 != 1:
            raise ValueError(f"{who}.{self.kernel_size=} must be odd")
        if self.time_embed_dim % 2 or self.time_embed_dim < 4:
            raise ValueError(f"{who}.{self.time_embed_dim=} must be even and >= 4")
        if not self.position_margin >= 1.0:
            raise ValueError(f"{who}.{self.position_margin=} must be >= 1")
        if self.action_dim != 10:
            raise ValueError(
                f"{who}.{self.action_dim=} must be 10 (position, 6-D rotation, finger)"
            )
        if self.point_dim != 3:
            raise ValueError(
                f"{who}.{self.point_dim=} must be 3: per-point colours enter through the "
                "'point_rgb' observation key (equimanip collect --point-rgb)"
            )
        if "point_cloud" not in self.obs_keys or "agent_pos" not in self.obs_keys:
            raise ValueError(f"{who}.{self.obs_keys=} must contain 'point_cloud' and 'agent_pos'")
        allowed = _POINT_KEYS + self.extra_obs_keys()
        extra = sorted(set(self.obs_keys) - set(allowed))
        if extra:
            raise ValueError(f"{who}.{self.obs_keys=}: {self.name} observes only {allowed}")

    @classmethod
    def extra_obs_keys(cls) -> tuple[str, ...]:
        """Observation keys a subclass adds to the point branch's."""
        return ()

    @property
    def observes_image(self) -> bool:
        return "wrist_rgb" in self.obs_keys


@dataclass(kw_only=True)
class E3FlowConfig(SphericalPolicyConfig):
    """E3Flow (CVPR 2026): SH point encoder + wrist image through FEM + SDTU + rectified flow.
    The field defaults are the "paper" preset (Tables C.2 / C.3); ``.cpu()`` / ``.tiny()``.

    Attributes:
        image: the wrist-camera ResNet-18 (GroupNorm, 84 px, 128-d), used when "wrist_rgb" is
            in ``obs_keys`` (every observed frame is encoded; FEM sees them concatenated).
        fem_hidden: hidden width of FEM's gated MLP (0: max(cond_channels, image features)).
        flow: the rectified flow (10 Euler steps; midpoint and the tau distribution there).
    """

    name: str = "e3flow"
    obs_keys: tuple[str, ...] = ("point_cloud", "agent_pos", "gravity", "wrist_rgb")
    image: ImageEncoderConfig = field(default_factory=ImageEncoderConfig.paper)
    fem_hidden: int = 0
    flow: FlowConfig = field(default_factory=FlowConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.image, ImageEncoderConfig):
            raise ValueError(
                f"E3FlowConfig.image must be an ImageEncoderConfig, got {self.image!r}"
            )
        if not isinstance(self.flow, FlowConfig):
            raise ValueError(f"E3FlowConfig.flow must be a FlowConfig, got {self.flow!r}")
        h = self.fem_hidden
        if isinstance(h, bool) or not isinstance(h, int) or h < 0:
            raise ValueError(f"E3FlowConfig.{self.fem_hidden=} must be an int >= 0")

    @classmethod
    def extra_obs_keys(cls) -> tuple[str, ...]:
        return ("wrist_rgb",)

    @classmethod
    def tiny(cls, **kwargs) -> E3FlowConfig:
        """Test sizes (see PRESETS["tiny"]): 32 points, one level of 8, U-Net (8, 16)."""
        return e3flow_preset("tiny", **kwargs)

    @classmethod
    def cpu(cls, **kwargs) -> E3FlowConfig:
        """The "cpu" preset (see PRESETS), with field overrides."""
        return e3flow_preset("cpu", **kwargs)

    @classmethod
    def paper(cls, **kwargs) -> E3FlowConfig:
        """The "paper" preset (see PRESETS), with field overrides."""
        return e3flow_preset("paper", **kwargs)


def _sdp_scheduler() -> SchedulerConfig:
    return SchedulerConfig(kind="ddpm", num_train_timesteps=100, num_inference_steps=100)


@dataclass(kw_only=True)
class SDPConfig(SphericalPolicyConfig):
    """SDP, E3Flow's baseline (its Table C.2): the same encoder and U-Net, no image branch,
    trained as diffusion through the shared ``DiffusionSampler`` (DDPM 100 by default; DDIM 10
    with ``scheduler=SchedulerConfig(kind="ddim", num_inference_steps=10)``)."""

    name: str = "sdp"
    scheduler: SchedulerConfig = field(default_factory=_sdp_scheduler)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.scheduler, SchedulerConfig):
            raise ValueError(
                f"SDPConfig.scheduler must be a SchedulerConfig, got {self.scheduler!r}"
            )

    @classmethod
    def tiny(cls, **kwargs) -> SDPConfig:
        return sdp_preset("tiny", **kwargs)

    @classmethod
    def cpu(cls, **kwargs) -> SDPConfig:
        return sdp_preset("cpu", **kwargs)

    @classmethod
    def paper(cls, **kwargs) -> SDPConfig:
        return sdp_preset("paper", **kwargs)


# Shared sizes per preset; the image encoder and the sampler are added per family below.
PRESETS: dict[str, dict[str, Any]] = {
    # tests: 32-point clouds (the synthetic store's), one level of 8 samples, U-Net (8, 16)
    "tiny": dict(
        horizon=8,
        n_action_steps=4,
        encoder_points=32,
        encoder_samples=(8,),
        encoder_channels=(4, 8),
        cond_channels=8,
        knn_k=4,
        heads=2,
        edge_r_max=0.3,
        n_rbf=8,
        unet_widths=(8, 16),
        kernel_size=3,
        time_embed_dim=8,
    ),
    # 2 CPU cores, ~30 minutes: 256 points, levels 64 -> 16, U-Net 16/32/64 over 16 -> 8 -> 4
    "cpu": dict(
        horizon=16,
        n_action_steps=8,
        encoder_points=256,
        encoder_samples=(32, 8),
        encoder_channels=(8, 16, 32),
        cond_channels=32,
        knn_k=8,
        heads=4,
        edge_r_max=0.15,
        unet_widths=(16, 32, 64),
        time_embed_dim=64,
    ),
    # Tables C.2 / C.3: 1024 points, 128-d point features and FEM output, horizon 16 / 8
    "paper": dict(
        horizon=16,
        n_action_steps=8,
        encoder_points=1024,
        encoder_samples=(256, 64, 16),
        encoder_channels=(32, 64, 64, 128),
        cond_channels=128,
        knn_k=16,
        heads=4,
        edge_r_max=0.15,
        unet_widths=(64, 128, 256),
        time_embed_dim=128,
    ),
}
# tests: the store's 84 px frames cropped to 40 px (a quarter of the pixels of 76)
_IMAGES = {
    "tiny": lambda: ImageEncoderConfig.tiny(crop_shape=(40, 40)),
    "cpu": ImageEncoderConfig.cpu,
}
_SDP_STEPS = {"tiny": ("ddim", 4)}  # tests sample in 4 steps; cpu / paper: DDPM 100


def _preset(cls: type, preset: str, overrides: dict[str, Any]) -> dict[str, Any]:
    if preset not in PRESETS:
        raise ValueError(f"unknown {cls.__name__} preset={preset!r}; presets: {sorted(PRESETS)}")
    fields = {f.name for f in dataclasses.fields(cls)}
    bad = sorted(set(overrides) - fields)
    if bad:
        raise ValueError(f"{cls.__name__} has no field(s) {bad}")
    return {**PRESETS[preset], **overrides}


def e3flow_preset(preset: str = "cpu", **overrides) -> E3FlowConfig:
    """``E3FlowConfig`` of a named preset ("tiny", "cpu" or "paper"), with field overrides."""
    kw = _preset(E3FlowConfig, preset, overrides)
    kw.setdefault("image", _IMAGES.get(preset, ImageEncoderConfig.paper)())
    return E3FlowConfig(**kw)


def sdp_preset(preset: str = "cpu", **overrides) -> SDPConfig:
    """``SDPConfig`` of a named preset ("tiny", "cpu" or "paper"), with field overrides."""
    kw = _preset(SDPConfig, preset, overrides)
    if preset in _SDP_STEPS:
        kind, steps = _SDP_STEPS[preset]
        kw.setdefault(
            "scheduler",
            SchedulerConfig(kind=kind, num_train_timesteps=100, num_inference_steps=steps),
        )
    return SDPConfig(**kw)
