"""E3Flow and SDP configurations and their presets ("tiny", "cpu", "paper").

Both families share one spherical-harmonic point encoder and one SH temporal U-Net (SDTU);
``E3FlowConfig`` adds the wrist-camera branch (``wrist_rgb`` in ``obs_keys``) and a rectified
flow, ``SDPConfig`` keeps the point branch only and trains as diffusion (DDPM 100 / DDIM 10).
"""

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
from ..components import FlowConfig, ImageEncoderConfig, SchedulerConfig
from ..components.presets import merge_presets

__all__ = [
    "ACTIVATIONS",
    "E3FlowConfig",
    "SDPConfig",
    "SHARED_PRESETS",
    "SphericalPolicyConfig",
]

ACTIVATIONS = ("gate", "s2")
# the gripper axes the network observes, and how many l = 1 vectors each gives
GRIPPER_AXES = {"xy": 2, "approach": 1}
_POINT_KEYS = ("point_cloud", "agent_pos", "gravity", "point_rgb")


# Shared sizes per preset of both families; each adds its image encoder or sampler.
SHARED_PRESETS: dict[str, dict[str, Any]] = {
    # tests: 32-point clouds (the synthetic store's), one level of 8 samples, U-Net (8, 16)
    "tiny": dict(
        horizon=8,
        n_action_steps=4,
        input_points=32,
        encoder_samples=(8,),
        encoder_channels=(4, 8),
        cond_channels=8,
        knn_k=4,
        heads=2,
        r_max=0.3,
        n_rbf=8,
        unet_widths=(8, 16),
        kernel_size=3,
        time_embed_dim=8,
    ),
    # 2 CPU cores, ~30 minutes: 256 points, levels 32 -> 8, U-Net 16/32/64 over 16 -> 8 -> 4
    "cpu": dict(
        input_points=256,
        encoder_samples=(32, 8),
        encoder_channels=(8, 16, 32),
        cond_channels=32,
        knn_k=8,
        unet_widths=(16, 32, 64),
        time_embed_dim=64,
    ),
    # Tables C.2 / C.3 (1024 points, 128-d point features and FEM output, horizon 16 / 8): the
    # field defaults
    "paper": dict(),
}


@dataclass(kw_only=True)
class SphericalPolicyConfig(PolicyConfig):
    """Fields shared by ``e3flow`` and ``sdp`` (the encoder, the U-Net, the canonical frame).

    Attributes:
        obs_keys: "point_cloud" and "agent_pos" (required); "gravity" (the unit "down", an
            l = 1 input that rotates with the scene); "point_rgb" (per-point colours, invariant
            l = 0 inputs; without them each point's l = 0 input is a constant); e3flow also
            "wrist_rgb" (the wrist image, type-0 only through FEM).
        lmax: SH degree of the encoder's and the U-Net's features (types 0..lmax; paper 2).
        input_points: points of the latest cloud encoded, taken at evenly spaced indices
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
        r_max: the first level's radial-basis range in canonical metres (lengths at the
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
            for the cost of a wider U-Net batch.
        random_input_points: in training (``policy.train()``) the ``input_points`` are a
            random subset of the latest cloud instead (all its points in a random order when
            it has no more), a new draw per sample and step, so the encoder never sees one
            fixed point set per frame (as EquAct's field of that name); evaluation and fitting
            keep the evenly spaced ones. The draw ignores the coordinates: the symmetry stays
            exact.
        encoder_gripper_axes: the gripper's observed axes (``gripper_axes``: x / y, or its
            approach axis) as l = 1 inputs of every point of the encoder (True), or only in
            the condition's proprio (False): without them the
            scene's encoding does not depend on the gripper's orientation, and a scene turned
            about the vertical through the gripper (a fixture at another azimuth) is encoded
            as the turned encoding, exactly.
        encoder_keypoints: K attention keypoints added to the condition (0: none, the
            paper): softmax-weighted means of the first level's sample positions, weights
            from their invariant features, as EquiBot's encoder has (``encoder_keypoints``
            there); each is an l = 1 vector that can single out a small part more finely
            than the one pooled gripper node.
        gripper_axes: which of the gripper's axes the network observes (in the encoder's
            points and in the condition's proprio): "xy" (its x and y axes: the whole
            orientation, the paper) or "approach" (its z axis only, x × y: the direction it
            points, not its roll about it). With "approach" a scene turned about the gripper's
            approach axis is the same input turned: a top-down gripper over a fixture at any
            azimuth sees one of the demonstrations' scenes turned, exactly (no wrist camera:
            the image sees the roll; pair it with ``image.rotation_deg`` turns of the wrist
            image in training). The sampler's frame still uses the whole orientation. A task
            whose expert's choice depends on the gripper's roll needs "xy".
    """

    renamed_fields: ClassVar[dict[str, str]] = {
        "encoder_points": "input_points",
        "edge_r_max": "r_max",
    }

    obs_keys: tuple[str, ...] = ("point_cloud", "agent_pos", "gravity")
    lmax: int = 2
    input_points: int = 1024
    encoder_samples: tuple[int, ...] = (256, 64, 16)
    encoder_channels: tuple[int, ...] = (32, 64, 64, 128)
    cond_channels: int = 128
    knn_k: int = 16
    heads: int = 4
    r_max: float = 0.15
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
            check_int(who, f, getattr(self, f))
        for f in ("random_input_points", "encoder_gripper_axes"):
            check_bool(who, f, getattr(self, f))
        check_choice(who, "gripper_axes", self.gripper_axes, sorted(GRIPPER_AXES))
        check_ints(who, "encoder_samples", self.encoder_samples)
        check_ints(who, "encoder_channels", self.encoder_channels, min_len=2)
        check_ints(who, "unet_widths", self.unet_widths)
        if len(self.encoder_channels) != len(self.encoder_samples) + 1:
            raise ValueError(
                f"{who}: len({self.encoder_channels=}) must be len({self.encoder_samples=}) + 1"
                " (the embedding's channels, then one per level)"
            )
        if list(self.encoder_samples) != sorted(self.encoder_samples, reverse=True):
            raise ValueError(f"{who}.{self.encoder_samples=} must not increase")
        check_int(who, "encoder_keypoints", self.encoder_keypoints, 0, "(0 = none)")
        check_int(who, "input_points", self.input_points, 0, "(0 = all)")
        if self.input_points and self.input_points < self.encoder_samples[0]:
            raise ValueError(
                f"{who}: {self.input_points=} must be 0 (all) or >= encoder_samples[0] = "
                f"{self.encoder_samples[0]}"
            )
        check_number(who, "r_max", self.r_max)
        check_choice(who, "activation", self.activation, ACTIVATIONS)
        # every graph-attention block splits its output channels over the heads
        bad = [ch for ch in (*self.encoder_channels[1:], self.cond_channels) if ch % self.heads]
        if bad:
            raise ValueError(
                f"{who}: encoder_channels[1:] and cond_channels must divide by {self.heads=}; "
                f"{bad} do not"
            )
        check_unet(who, self, "unet_widths", "time_embed_dim")
        check_number(who, "position_margin", self.position_margin, 1.0, strict=False)
        if self.action_dim != 10:
            raise ValueError(
                f"{who}.{self.action_dim=} must be 10 (position, 6-D rotation, finger)"
            )
        if self.point_dim != 3:
            raise ValueError(
                f"{who}.{self.point_dim=} must be 3: per-point colours enter through the "
                "'point_rgb' observation key (equimanip collect --point-rgb)"
            )
        check_obs_keys(who, self.obs_keys, _POINT_KEYS + self.extra_obs_keys(), self.name)

    @classmethod
    def extra_obs_keys(cls) -> tuple[str, ...]:
        """Observation keys a subclass adds to the point branch's."""
        return ()

    @property
    def observes_image(self) -> bool:
        return "wrist_rgb" in self.obs_keys

    @property
    def encoder_points(self) -> int:
        """Deprecated name of :attr:`input_points` (read-only)."""
        return self.input_points

    @property
    def edge_r_max(self) -> float:
        """Deprecated name of :attr:`r_max` (read-only)."""
        return self.r_max


@dataclass(kw_only=True)
class E3FlowConfig(SphericalPolicyConfig):
    """E3Flow (CVPR 2026): SH point encoder + wrist image through FEM + SDTU + rectified flow.
    The field defaults are the "paper" preset (Tables C.2 / C.3); ``.preset("cpu")``, ``("tiny")``.

    Attributes:
        image: the wrist-camera ResNet-18 (GroupNorm, 84 px, 128-d), used when "wrist_rgb" is
            in ``obs_keys`` (every observed frame is encoded; FEM sees them concatenated).
        fem_hidden: hidden width of FEM's gated MLP (0: max(cond_channels, image features)).
        flow: the rectified flow (10 Euler steps; midpoint and the tau distribution there).
    """

    # tests: the store's 84 px frames cropped to 40 px (a quarter of the pixels of 76);
    # cpu: a width-16 ResNet-18; paper: the field default (ResNet-18)
    presets: ClassVar[dict[str, dict[str, Any]]] = merge_presets(
        SHARED_PRESETS,
        {
            "tiny": dict(image=dict(width=8, num_keypoints=8, out_dim=32, crop_shape=(40, 40))),
            "cpu": dict(image=dict(width=16)),
        },
    )

    name: str = "e3flow"
    obs_keys: tuple[str, ...] = ("point_cloud", "agent_pos", "gravity", "wrist_rgb")
    image: ImageEncoderConfig = field(default_factory=ImageEncoderConfig.paper)
    fem_hidden: int = 0
    flow: FlowConfig = field(default_factory=FlowConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_instance("E3FlowConfig", "image", self.image, ImageEncoderConfig)
        check_instance("E3FlowConfig", "flow", self.flow, FlowConfig)
        check_int("E3FlowConfig", "fem_hidden", self.fem_hidden, 0)

    @classmethod
    def extra_obs_keys(cls) -> tuple[str, ...]:
        return ("wrist_rgb",)


def _sdp_scheduler() -> SchedulerConfig:
    return SchedulerConfig(kind="ddpm", num_train_timesteps=100, num_inference_steps=100)


@dataclass(kw_only=True)
class SDPConfig(SphericalPolicyConfig):
    """SDP, E3Flow's baseline (its Table C.2): the same encoder and U-Net, no image branch,
    trained as diffusion through the shared ``DiffusionSampler`` (DDPM 100 by default; DDIM 10
    with ``scheduler=SchedulerConfig(kind="ddim", num_inference_steps=10)``)."""

    # tests sample in 4 DDIM steps; cpu / paper: DDPM 100 (the field default)
    presets: ClassVar[dict[str, dict[str, Any]]] = merge_presets(
        SHARED_PRESETS, {"tiny": dict(scheduler=dict(kind="ddim", num_inference_steps=4))}
    )

    name: str = "sdp"
    scheduler: SchedulerConfig = field(default_factory=_sdp_scheduler)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_instance("SDPConfig", "scheduler", self.scheduler, SchedulerConfig)


# the old names (the e3flow package exports them)
