"""``KeyframeConfig``: the fields and checks every keyframe policy (EquAct, DDA3D) shares.

One observation -> the next keyframe (b, 1, 10) of a point cloud (xyz; colours through the
``point_rgb`` key) and an instruction; a :class:`~equimanip.policies.KeyframeController` runs
it for at most ``max_keyframes`` predictions per episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from .._validate import check_bool, check_int, check_obs_keys
from ..base import PolicyConfig
from .language import LanguageConfig, resolve_language_encoder

__all__ = ["KeyframeConfig"]


@dataclass(kw_only=True)
class KeyframeConfig(PolicyConfig):
    """Attributes:
        input_points: points of the observed cloud the network reads (0: all), at evenly
            spaced indices (a choice independent of the coordinates: the symmetry stays
            exact); in training with ``random_input_points`` a random subset instead.
        random_input_points: in training (``policy.train()``) the ``input_points`` are a
            random subset of the cloud (all points in a random order when ``input_points`` is
            0), a new draw per sample and step; evaluation keeps the evenly spaced indices.
        n_points: points kept of the input points, by farthest-point sampling.
        language: the instruction branch ("auto" is resolved when the config is built: the
            saved config names the encoder the weights were trained with).
        max_keyframes: predictions per evaluation episode (KeyframeController).

    Class attributes:
        allowed_obs_keys: the observation keys the policy may observe.
    """

    allowed_obs_keys: ClassVar[tuple[str, ...]] = ("point_cloud", "agent_pos", "point_rgb")

    n_obs_steps: int = 1
    horizon: int = 1
    n_action_steps: int = 1
    input_points: int = 0
    random_input_points: bool = True
    n_points: int = 1024
    language: LanguageConfig = field(default_factory=LanguageConfig)
    max_keyframes: int = 12

    def __post_init__(self) -> None:
        super().__post_init__()
        who = type(self).__name__
        if (self.n_obs_steps, self.horizon, self.n_action_steps) != (1, 1, 1):
            raise ValueError(
                f"{who}: {self.n_obs_steps=}, {self.horizon=}, {self.n_action_steps=} "
                "must all be 1 (one observation -> the next keyframe)"
            )
        if self.action_dim != 10:
            raise ValueError(f"{who}.{self.action_dim=} must be 10")
        if self.point_dim != 3:
            raise ValueError(
                f"{who}.{self.point_dim=} must be 3: colours enter through the "
                "'point_rgb' observation key (equimanip collect --point-rgb)"
            )
        check_obs_keys(who, self.obs_keys, self.allowed_obs_keys, self.name)
        for f in ("n_points", "max_keyframes"):
            check_int(who, f, getattr(self, f))
        check_int(who, "input_points", self.input_points, 0, "(0 = all)")
        if self.input_points and self.input_points < self.n_points:
            raise ValueError(f"{who}: {self.input_points=} must be 0 (all) or >= {self.n_points=}")
        check_bool(who, "random_input_points", self.random_input_points)
        if isinstance(self.language, dict):
            self.language = LanguageConfig(**self.language)
        if not isinstance(self.language, LanguageConfig):
            raise ValueError(f"{who}.language must be a LanguageConfig: {self.language!r}")
        self.language.encoder = resolve_language_encoder(self.language.encoder)
