"""EquAct configuration and its presets ("tiny", "cpu", "paper"; the field defaults are "paper")."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

from ...nn import FILMS
from ...reps import healpix_so3_grid_size
from .._validate import check_bool, check_choice, check_int, check_number
from ..components.keyframe_config import KeyframeConfig

__all__ = ["EquActConfig", "GRID_FRAMES"]

GRID_FRAMES = ("gripper", "world")
TRANS_LABELS = ("nearest", "soft")
_OBS_KEYS = ("point_cloud", "agent_pos", "gravity", "point_rgb")
_FFN = ("gate", "separable_s2")
# the EPTU's sizes of the "tiny" and "cpu" presets: lmax 2, |m| <= 1, 2 heads, 8 radial
# functions, gate activations
_SMALL: dict[str, Any] = dict(lmax=2, mmax=1, heads=2, n_rbf=8, ffn_activation="gate")
# one line per block: the EPTU, the translation field, the rotation field
# fmt: off
# tests: 24 points, the EPTU's first level only (each block costs ~10 ms of overhead at any size
# on this machine; tests/policies/test_equact.py covers the levels), a learned language table,
# 576 rotations
_TINY: dict[str, Any] = dict(
    _SMALL,
    obs_keys=("point_cloud", "agent_pos", "gravity"),
    n_points=24, virtual_points=1, samples=(), channels=(8,), knn_k=4, r_max=0.2,
    trans_candidates=(8, 3, 3), trans_half_widths=(0.15, 0.05), trans_channels=8, trans_k=4,
    rot_lmax=2, rot_mmax=1, rot_channels=8, rot_k=4, rot_grid_level=1, rot_label_deg=20.0,
    rot_refine_steps=1, rot_refine_top=2,
    language=dict(encoder="learned", learned_dim=16, dim=16, layers=1, heads=2, out_dim=16),
)
# 2 CPU cores: 256 points, three levels of 16-32-64 channels at lmax 2, gate activations, 4,608
# rotations at lmax 3, the best 4 refined 3 times
_CPU: dict[str, Any] = dict(
    _SMALL,
    input_points=512, n_points=256, samples=(64, 16), channels=(16, 32, 64), knn_k=8, r_max=0.15,
    trans_candidates=(48, 5, 5), trans_half_widths=(0.16, 0.04), trans_channels=16, trans_k=8,
    rot_lmax=3, rot_mmax=2, rot_channels=16, rot_k=8, rot_grid_level=2, rot_label_deg=10.0,
    language=dict(dim=64, layers=1, heads=4, out_dim=64),
)
# fmt: on


@dataclass(kw_only=True)
class EquActConfig(KeyframeConfig):
    """EquAct (ICLR 2026): language-conditioned SE(3)/SIM(3)-equivariant keyframe policy.

    Lengths are canonical metres: world metres divided by the scene's scale (the latest cloud's
    spread over the training clouds' mean spread, ``ref_spread``), i.e. metres at the size of
    the training scenes.

    Attributes:
        obs_keys: "point_cloud" and "agent_pos" (required); "gravity" (an l = 1 input on every
            point); "point_rgb" (each point's colour, three l = 0 inputs: the tasks name their
            targets by colour).
        input_points, random_input_points, language, max_keyframes: see
            :class:`KeyframeConfig` (``input_points`` bounds the cost of the crop and
            farthest-point sampling; ``random_input_points`` shows farthest-point sampling
            another cloud every time, so the network cannot memorise a frame's exact points).
        n_points: cloud points kept, by farthest-point sampling of the cropped cloud: the
            EPTU's first level (with the virtual gripper points in front).
        crop_radius: the cloud is cropped to a ball around its centroid of this radius in units
            of its spread (mean distance to the centroid); 0 keeps every point.
        virtual_points: virtual gripper points (>= 1): the TCP, then points up the approach
            axis every ``virtual_spacing``; l = 1 inputs are the gripper's three axes, l = 0 its
            opening.
        lmax, mmax: SH degree of the EPTU's features and the largest |m| of its convolutions.
        samples: farthest-point samples of each EPTU level below the first (strictly fewer;
            empty: the first level only, no pooling).
        channels: SH channels of the first level and of each level below (len(samples) + 1).
        knn_k: neighbours per point of every EPTU block and pool.
        heads: attention heads of every graph-attention block.
        n_rbf: Gaussian radial basis functions per edge length.
        r_max: the first level's radial-basis range (canonical m); it doubles at each level.
        ffn_activation: the blocks' feed-forward activation: "gate" (NormGate, exact) or
            "separable_s2" (EquiformerV2's; equivariant up to its S2 grid's aliasing).
        upsample_k: coarse neighbours of each fine point in the SH upsampling.
        trans_candidates: translation candidates per level: level 1 = this many points of the
            cloud (farthest-point samples of the first level, the TCP first); levels 2 and 3 =
            a cubic lattice of n x n x n points (n odd) around the previous level's winner.
        trans_half_widths: half-widths (canonical m) of the level 2 and level 3 lattices.
        trans_offset: the last level's winner moves by an offset, the block's l = 1 output at
            it (an equivariant vector; beyond the paper), trained with a smooth L1 loss in units
            of the level 3 spacing, so positions are not limited to the lattice.
        trans_channels, trans_k, trans_r_max: the translation field's block (lmax 1).
        rot_lmax, rot_mmax, rot_channels, rot_k, rot_r_max: the rotation / opening block at
            the chosen position and the S2 signal it gives the spherical convolution.
        rot_grid_level: HEALPix SO(3) grid level: 72 * 8**level rotations (3: 36,864).
        rot_label_deg: width (degrees) of the Gaussian soft label over geodesic distance.
        rot_refine_steps: at prediction, rounds of local refinement of the grid's best cells
            (each a 3 x 3 x 3 lattice of axis-angle offsets evaluated exactly through Wigner-D,
            half the previous width, from half the grid spacing; beyond the paper; 0: none).
        rot_refine_top: how many of the best grid cells are refined (the best refined one
            wins: two nearly equal peaks are both followed).
        grid_frame: the frame of the translation lattices and the rotation grid: "gripper"
            (the latest gripper rotation: moves with the scene, exact argmax equivariance) or
            "world" (the world axes: not equivariant; an ablation the tests show failing).
        colour_queries: K > 0 (needs "point_rgb"; beyond the paper): the instruction's
            condition gives K colours q_k and widths w_k (a linear map), and every cloud point
            gets K more l = 0 inputs exp(-|rgb - q_k|^2 / 2 w_k^2), so that "the red block"
            can mark the red points before the first layer instead of through the iFiLM
            modulations alone; invariant, like the colours and the instruction. 0: none.
        colour_swaps: in training (``policy.train()``), each sample's colour words and the
            cloud's points of those colours are permuted together (one random permutation of
            the benchmark's palette, ``equimanip.envs.COLORS``, per sample and step): "stack
            the red block on the blue block" with red and blue points becomes "... the green
            block on the yellow block" with green and yellow points, the same geometry and
            keyframe. Ten demonstrations per task show each scene with one instruction, which
            a network can memorise by its geometry; under swaps only the words tell the
            blocks apart. The dataset's vocabulary is closed under the swaps
            (``make_dataset``). Needs "point_rgb"; beyond the paper.

    The paper's ablations and the authors' recipe, as options (defaults: this project's):
        world_axes: the world's x, y, z axes as three more l = 1 inputs on every point, with
            ``grid_frame="world"`` the "no equ." ablation: the same layers, fed world-axis
            features, so the network may read world directions (not equivariant).
        film: how the instruction modulates the blocks' feed-forward: "ifilm" (every degree
            scaled, l = 0 shifted) or "film" (l = 0 only; the paper's "iFiLM -> FiLM").
        trans_label: the translation target at every level: "nearest" (one-hot at the
            candidate nearest the keyframe) or "soft" (the authors': a Boltzmann label
            ``softmax(-|c - target| / trans_label_temp)`` over the candidates).
        trans_label_temp: the soft label's temperature (canonical m; authors: 1 cm).
        rot_loss_weight: the rotation loss's weight (the authors': 10).
        augment_tilt_deg, augment_yaw_deg: in training, every sample's scene and keyframe are
            turned about the cloud's centroid by a random rotation: up to this tilt about x
            and y, and up to this yaw about z (the authors: small tilts, 45 degrees of yaw;
            0, 0: off).
    """

    presets: ClassVar[dict[str, dict[str, Any]]] = {"tiny": _TINY, "cpu": _CPU, "paper": {}}

    allowed_obs_keys: ClassVar[tuple[str, ...]] = _OBS_KEYS

    name: str = "equact"
    obs_keys: tuple[str, ...] = _OBS_KEYS
    n_points: int = 2048
    crop_radius: float = 3.0
    virtual_points: int = 3
    virtual_spacing: float = 0.04
    lmax: int = 3
    mmax: int = 2
    samples: tuple[int, ...] = (512, 128, 32)
    channels: tuple[int, ...] = (32, 64, 128, 256)
    knn_k: int = 16
    heads: int = 4
    n_rbf: int = 16
    r_max: float = 0.1
    ffn_activation: str = "separable_s2"
    upsample_k: int = 3
    trans_candidates: tuple[int, int, int] = (512, 9, 9)
    trans_half_widths: tuple[float, float] = (0.16, 0.03)
    trans_offset: bool = True
    trans_channels: int = 64
    trans_k: int = 16
    trans_r_max: float = 0.3
    rot_lmax: int = 4
    rot_mmax: int = 3
    rot_channels: int = 64
    rot_k: int = 16
    rot_r_max: float = 0.3
    rot_grid_level: int = 3
    rot_label_deg: float = 5.0
    rot_refine_steps: int = 3
    rot_refine_top: int = 4
    grid_frame: str = "gripper"
    colour_queries: int = 0
    colour_swaps: bool = False
    world_axes: bool = False
    film: str = "ifilm"
    trans_label: str = "nearest"
    trans_label_temp: float = 0.01
    rot_loss_weight: float = 1.0
    augment_tilt_deg: float = 0.0
    augment_yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self.samples = tuple(self.samples)
        self.channels = tuple(self.channels)
        self.trans_candidates = tuple(self.trans_candidates)
        self.trans_half_widths = tuple(float(h) for h in self.trans_half_widths)
        who = "EquActConfig"
        for f in ("virtual_points", "lmax", "knn_k", "heads", "n_rbf", "upsample_k",
                  "trans_channels", "trans_k", "rot_lmax", "rot_channels", "rot_k",
                  "rot_refine_top"):  # fmt: skip
            check_int(who, f, getattr(self, f))
        for f in ("mmax", "rot_mmax", "rot_refine_steps", "colour_queries"):
            check_int(who, f, getattr(self, f), 0)
        for f in ("virtual_spacing", "r_max", "trans_r_max", "rot_r_max", "rot_label_deg"):
            check_number(who, f, getattr(self, f))
        check_bool(who, "colour_swaps", self.colour_swaps)
        if self.colour_swaps and "point_rgb" not in self.obs_keys:
            raise ValueError(
                f"EquActConfig: {self.colour_swaps=} needs 'point_rgb' in {self.obs_keys=}"
            )
        if self.colour_queries and "point_rgb" not in self.obs_keys:
            raise ValueError(
                f"EquActConfig: {self.colour_queries=} needs 'point_rgb' in {self.obs_keys=}"
            )
        check_bool(who, "trans_offset", self.trans_offset)
        check_bool(who, "world_axes", self.world_axes)
        check_choice(who, "film", self.film, FILMS)
        check_choice(who, "trans_label", self.trans_label, TRANS_LABELS)
        check_number(who, "trans_label_temp", self.trans_label_temp)
        check_number(who, "rot_loss_weight", self.rot_loss_weight)
        for f in ("augment_tilt_deg", "augment_yaw_deg"):
            check_number(who, f, getattr(self, f), strict=False)
            if getattr(self, f) > 180:
                raise ValueError(f"EquActConfig.{f}={getattr(self, f)!r} must be <= 180")
        if not (math.isfinite(self.crop_radius) and self.crop_radius >= 0):
            raise ValueError(f"EquActConfig.{self.crop_radius=} must be >= 0 (0: no crop)")
        if self.mmax > self.lmax or self.rot_mmax > self.rot_lmax:
            raise ValueError(
                f"EquActConfig: {self.mmax=} <= {self.lmax=} and {self.rot_mmax=} <= "
                f"{self.rot_lmax=} are needed"
            )
        if len(self.channels) != len(self.samples) + 1:
            raise ValueError(
                f"EquActConfig: len({self.channels=}) must be len({self.samples=}) + 1"
            )
        for f in ("samples", "channels"):
            for v in getattr(self, f):
                check_int(who, f, v)
        levels = (self.n_points + self.virtual_points, *self.samples)
        if any(a <= b for a, b in zip(levels, levels[1:])):
            raise ValueError(
                f"EquActConfig: the levels {levels} (n_points + virtual_points, then samples) "
                "must strictly decrease"
            )
        if self.knn_k > levels[-1]:
            raise ValueError(
                f"EquActConfig: {self.knn_k=} must be <= the smallest level's {levels[-1]} points"
            )
        for c in (*self.channels, self.trans_channels, self.rot_channels):
            if c % self.heads:
                raise ValueError(
                    f"EquActConfig: every channel count ({self.channels}, {self.trans_channels=}"
                    f", {self.rot_channels=}) must divide by {self.heads=}"
                )
        check_choice(who, "ffn_activation", self.ffn_activation, _FFN)
        if len(self.trans_candidates) != 3 or len(self.trans_half_widths) != 2:
            raise ValueError(
                f"EquActConfig: {self.trans_candidates=} needs 3 entries (cloud points, lattice "
                f"n, lattice n) and {self.trans_half_widths=} 2"
            )
        for v in self.trans_candidates:
            check_int(who, "trans_candidates", v)
        for v in self.trans_half_widths:
            check_number(who, "trans_half_widths", v)
        if self.trans_candidates[0] > levels[0]:
            raise ValueError(
                f"EquActConfig: {self.trans_candidates[0]=} cloud candidates must be <= the "
                f"first level's {levels[0]} points"
            )
        if any(n % 2 == 0 for n in self.trans_candidates[1:]):
            raise ValueError(
                f"EquActConfig: the lattice sizes {self.trans_candidates[1:]} must be odd (the "
                "previous level's winner is then a candidate)"
            )
        if max(self.trans_k, self.rot_k) > levels[0]:
            raise ValueError(
                f"EquActConfig: {self.trans_k=} and {self.rot_k=} must be <= {levels[0]} points"
            )
        if self.rot_refine_top > healpix_so3_grid_size(self.rot_grid_level):  # level 0..5
            raise ValueError(
                f"EquActConfig: {self.rot_refine_top=} exceeds the grid's {self.rot_grid_size}"
            )
        check_choice(who, "grid_frame", self.grid_frame, GRID_FRAMES)

    @property
    def levels(self) -> tuple[int, ...]:
        """Points of every EPTU level: (n_points + virtual_points, *samples)."""
        return (self.n_points + self.virtual_points, *self.samples)

    @property
    def rot_grid_size(self) -> int:
        return healpix_so3_grid_size(self.rot_grid_level)


# the old names (the equact package exports them)
