"""Observation encoders: a low-dimensional state MLP, DP3's point MLP, the wrist-camera ResNet.

Each encodes every observation frame independently; :class:`ObservationEncoder` concatenates the
per-key features of every frame into the global condition of the denoiser.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from .image import ImageEncoder, ImageEncoderConfig

__all__ = ["ObsEncoderConfig", "ObservationEncoder", "PointMLPEncoder", "StateEncoder"]


@dataclass(kw_only=True)
class ObsEncoderConfig:
    """Encoder sizes.

    Attributes:
        point_channels: per-point MLP widths (DP3: 64, 128, 256).
        point_out_dim: projection after max-pool (DP3: 64).
        point_layernorm: LayerNorm after each point linear (DP3: yes; vanilla PointNet: no).
        state_hidden: hidden widths of the state MLP.
        state_out_dim: state feature size; 0 passes the normalized state through unchanged.
        image: the ``wrist_rgb`` encoder (Diffusion Policy: ResNet-18 with GroupNorm, spatial
            softmax, 64-d per camera), used when the policy observes ``wrist_rgb``.
    """

    point_channels: tuple[int, ...] = (64, 128, 256)
    point_out_dim: int = 64
    point_layernorm: bool = True
    state_hidden: tuple[int, ...] = (64,)
    state_out_dim: int = 64
    image: ImageEncoderConfig = field(default_factory=lambda: ImageEncoderConfig(out_dim=64))

    def __post_init__(self) -> None:
        self.point_channels, self.state_hidden = (
            tuple(self.point_channels),
            tuple(self.state_hidden),
        )
        if not self.point_channels or min(self.point_channels) < 1:
            raise ValueError(f"{self.point_channels=} must be non-empty positive widths")
        if self.point_out_dim < 1:
            raise ValueError(f"{self.point_out_dim=} must be >= 1")
        if self.state_out_dim < 0 or any(h < 1 for h in self.state_hidden):
            raise ValueError(f"{self.state_out_dim=} >= 0 and {self.state_hidden=} positive")


class PointMLPEncoder(nn.Module):
    """DP3's encoder: per-point MLP (Linear [+ LayerNorm] + ReLU per layer), max-pool over points,
    Linear projection (+ LayerNorm). ``(..., n, in_dim) -> (..., out_dim)``."""

    def __init__(
        self,
        in_dim: int,
        channels: Sequence[int] = (64, 128, 256),
        out_dim: int = 64,
        layernorm: bool = True,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c = in_dim
        for w in channels:
            layers += [
                nn.Linear(c, w),
                nn.LayerNorm(w) if layernorm else nn.Identity(),
                nn.ReLU(inplace=True),
            ]
            c = w
        self.mlp = nn.Sequential(*layers)
        self.proj = nn.Sequential(
            nn.Linear(c, out_dim), nn.LayerNorm(out_dim) if layernorm else nn.Identity()
        )
        self.in_dim, self.out_dim = in_dim, out_dim

    def forward(self, points: Tensor) -> Tensor:
        if points.shape[-1] != self.in_dim:
            raise ValueError(
                f"PointMLPEncoder: points must be (..., n, {self.in_dim}); got "
                f"{tuple(points.shape)}"
            )
        feat = self.mlp(points)  # (..., n, c)
        # max (not amax): its backward scatters to the argmax instead of a full-size mask
        return self.proj(feat.max(dim=-2).values)  # (..., out_dim)


class StateEncoder(nn.Module):
    """MLP with Mish ``(..., in_dim) -> (..., out_dim)``; identity when ``out_dim`` is 0."""

    def __init__(self, in_dim: int, hidden: Sequence[int] = (64,), out_dim: int = 64) -> None:
        super().__init__()
        self.in_dim = in_dim
        if out_dim == 0:
            self.net: nn.Module = nn.Identity()
            self.out_dim = in_dim
            return
        layers: list[nn.Module] = []
        c = in_dim
        for w in hidden:
            layers += [nn.Linear(c, w), nn.Mish()]
            c = w
        layers.append(nn.Linear(c, out_dim))
        self.net, self.out_dim = nn.Sequential(*layers), out_dim

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class ObservationEncoder(nn.Module):
    """Normalized observations ``{key: (b, t, ...)}`` -> global condition (b, t * feature_dim).

    ``point_cloud`` (b, t, n, point_dim) goes through :class:`PointMLPEncoder`, ``wrist_rgb``
    (b, t, H, W, 3) uint8 through :class:`ImageEncoder` (random crops in training mode), and
    ``agent_pos`` (and any other flat key, given in ``state_dims``) through
    :class:`StateEncoder`.
    Each frame is encoded once: frames are folded into the batch.
    """

    def __init__(
        self,
        obs_keys: Sequence[str],
        n_obs_steps: int,
        config: ObsEncoderConfig,
        *,
        point_dim: int = 3,
        state_dims: Mapping[str, int] | None = None,
    ) -> None:
        super().__init__()
        state_dims = {"agent_pos": 13, **(state_dims or {})}
        self.obs_keys, self.n_obs_steps = tuple(obs_keys), n_obs_steps
        self.encoders = nn.ModuleDict()
        for k in self.obs_keys:
            if k == "point_cloud":
                self.encoders[k] = PointMLPEncoder(
                    point_dim, config.point_channels, config.point_out_dim, config.point_layernorm
                )
            elif k == "wrist_rgb":
                self.encoders[k] = ImageEncoder(config.image, key=k)
            elif k in state_dims:
                self.encoders[k] = StateEncoder(
                    state_dims[k], config.state_hidden, config.state_out_dim
                )
            else:
                raise ValueError(
                    f"ObservationEncoder: no encoder for obs key {k!r} "
                    f"(point_cloud, wrist_rgb or {sorted(state_dims)})"
                )
        self.feature_dim = sum(e.out_dim for e in self.encoders.values())
        self.out_dim = self.feature_dim * n_obs_steps

    def forward(self, obs: Mapping[str, Tensor]) -> Tensor:
        feats = []
        for k in self.obs_keys:
            x = obs[k]
            b, t = x.shape[:2]
            y = self.encoders[k](x.reshape(b * t, *x.shape[2:]))  # (b*t, c)
            feats.append(y.reshape(b, t, -1))
        return _flat(feats)


def _flat(feats: list[Tensor]) -> Tensor:
    f = torch.cat(feats, dim=-1)  # (b, t, c)
    return f.reshape(f.shape[0], -1)  # (b, t * c)
