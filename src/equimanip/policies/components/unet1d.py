"""Diffusion Policy's conditional 1-D temporal U-Net (Chi et al., RSS 2023).

Residual blocks of two (Conv1d kernel 5 -> GroupNorm 8 -> Mish) with FiLM (per-channel scale and
bias predicted from the diffusion-step embedding concatenated with the global condition)
after the first convolution; strided-conv downsampling, transposed-conv upsampling, skip
connections. Input and output ``(b, h, c)`` (time-major, channels last).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .embedding import SinusoidalEmbedding

__all__ = ["ConditionalUnet1D", "UNetConfig"]


@dataclass(kw_only=True)
class UNetConfig:
    """Widths and blocks of :class:`ConditionalUnet1D`.

    Defaults are the paper's; :meth:`cpu` is a small preset for 2-core CPU training.
    """

    down_dims: tuple[int, ...] = (256, 512, 1024)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128
    cond_predict_scale: bool = True

    def __post_init__(self) -> None:
        self.down_dims = tuple(self.down_dims)
        if not self.down_dims or min(self.down_dims) < 1:
            raise ValueError(f"{self.down_dims=} must be non-empty positive widths")
        if any(d % self.n_groups for d in self.down_dims):
            raise ValueError(f"{self.down_dims=} must be divisible by {self.n_groups=}")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"{self.kernel_size=} must be odd")
        if self.step_embed_dim % 2 or self.step_embed_dim < 4:
            raise ValueError(f"{self.step_embed_dim=} must be even and >= 4")

    @classmethod
    def cpu(cls) -> UNetConfig:
        """Small preset: widths (64, 128, 256), step embedding 64."""
        return cls(down_dims=(64, 128, 256), step_embed_dim=64)

    @property
    def time_divisor(self) -> int:
        """The horizon must be a multiple of this (one halving per level but the last)."""
        return 2 ** (len(self.down_dims) - 1)


class _ConvBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, k: int, groups: int) -> None:
        super().__init__(
            nn.Conv1d(c_in, c_out, k, padding=k // 2), nn.GroupNorm(groups, c_out), nn.Mish()
        )


class _ResBlock(nn.Module):
    """(b, c_in, h), cond (b, d) -> (b, c_out, h)."""

    def __init__(
        self, c_in: int, c_out: int, cond_dim: int, k: int, groups: int, predict_scale: bool
    ) -> None:
        super().__init__()
        self.block1 = _ConvBlock(c_in, c_out, k, groups)
        self.block2 = _ConvBlock(c_out, c_out, k, groups)
        self.predict_scale = predict_scale
        self.film = nn.Sequential(
            nn.Mish(), nn.Linear(cond_dim, c_out * (2 if predict_scale else 1))
        )
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        out = self.block1(x)
        film = self.film(cond)[:, :, None]  # (b, c_out * (1|2), 1)
        if self.predict_scale:
            scale, bias = film.chunk(2, dim=1)
            out = scale * out + bias
        else:
            out = out + film
        return self.block2(out) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Denoiser ``(x (b, h, input_dim), t (b,), global_cond (b, cond_dim)) -> (b, h, input_dim)``.

    Args:
        input_dim: channels of the denoised sequence (the action dimension).
        global_cond_dim: size of the observation feature (0 for none).
        config: widths and blocks.
    """

    def __init__(self, input_dim: int, global_cond_dim: int, config: UNetConfig) -> None:
        super().__init__()
        if input_dim < 1 or global_cond_dim < 0:
            raise ValueError(f"ConditionalUnet1D: {input_dim=} >= 1, {global_cond_dim=} >= 0")
        self.config = config
        self.input_dim, self.global_cond_dim = input_dim, global_cond_dim
        e, k, g, ps = (
            config.step_embed_dim,
            config.kernel_size,
            config.n_groups,
            config.cond_predict_scale,
        )
        self.step_encoder = nn.Sequential(
            SinusoidalEmbedding(e), nn.Linear(e, 4 * e), nn.Mish(), nn.Linear(4 * e, e)
        )
        cond_dim = e + global_cond_dim
        dims = (input_dim, *config.down_dims)
        pairs = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        _ResBlock(c_in, c_out, cond_dim, k, g, ps),
                        _ResBlock(c_out, c_out, cond_dim, k, g, ps),
                        nn.Conv1d(c_out, c_out, 3, stride=2, padding=1)
                        if not last
                        else nn.Identity(),
                    ]
                )
            )
        mid = config.down_dims[-1]
        self.mid = nn.ModuleList(
            [_ResBlock(mid, mid, cond_dim, k, g, ps), _ResBlock(mid, mid, cond_dim, k, g, ps)]
        )
        self.up = nn.ModuleList()
        for c_in, c_out in reversed(pairs[1:]):  # c_out: skip width, c_in: target width
            self.up.append(
                nn.ModuleList(
                    [
                        _ResBlock(2 * c_out, c_in, cond_dim, k, g, ps),
                        _ResBlock(c_in, c_in, cond_dim, k, g, ps),
                        nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1),
                    ]
                )
            )
        start = config.down_dims[0]
        self.final = nn.Sequential(_ConvBlock(start, start, k, g), nn.Conv1d(start, input_dim, 1))

    def forward(self, x: Tensor, t: Tensor, global_cond: Tensor | None = None) -> Tensor:
        b, h, c = x.shape
        if c != self.input_dim:
            raise ValueError(
                f"ConditionalUnet1D: x must be (b, h, {self.input_dim}); got {tuple(x.shape)}"
            )
        if h % self.config.time_divisor:
            raise ValueError(
                f"ConditionalUnet1D: horizon h={h} must be a multiple of "
                f"{self.config.time_divisor} (len(down_dims)={len(self.config.down_dims)})"
            )
        t = torch.as_tensor(t, device=x.device)
        if t.ndim == 0:
            t = t.expand(b)
        cond = self.step_encoder(t)  # (b, e)
        if self.global_cond_dim:
            if global_cond is None or global_cond.shape != (b, self.global_cond_dim):
                raise ValueError(
                    f"ConditionalUnet1D: global_cond must be (b={b}, {self.global_cond_dim})"
                    f"; got {None if global_cond is None else tuple(global_cond.shape)}"
                )
            cond = torch.cat([cond, global_cond.to(cond.dtype)], dim=-1)
        y = x.transpose(1, 2)  # (b, c, h)
        skips = []
        for res1, res2, down in self.down:
            y = res2(res1(y, cond), cond)
            skips.append(y)
            y = down(y)
        for res in self.mid:
            y = res(y, cond)
        for res1, res2, up in self.up:
            y = torch.cat([y, skips.pop()], dim=1)
            y = up(res2(res1(y, cond), cond))
        return self.final(y).transpose(1, 2)  # (b, h, c)
