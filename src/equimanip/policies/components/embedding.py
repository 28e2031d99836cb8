"""Sinusoidal embedding of diffusion steps / flow times: the ONE implementation in equimanip."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["SinusoidalEmbedding", "sinusoidal_embedding"]


def sinusoidal_embedding(t: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """Transformer-style embedding of (b,) steps or times -> (b, dim): ``[sin(t w_i), cos(t w_i)]``
    with ``w_i = max_period ** (-i / (dim/2 - 1))``, i = 0 .. dim/2 - 1 (Diffusion Policy's).

    ``t`` may be integer steps (0..T-1) or float times; ``dim`` must be even and >= 4.
    """
    if dim % 2 or dim < 4:
        raise ValueError(f"sinusoidal_embedding: dim={dim} must be even and >= 4")
    t = torch.as_tensor(t)
    if t.ndim == 0:
        t = t[None]
    if t.ndim != 1:
        raise ValueError(f"sinusoidal_embedding: t must be (b,); got shape {tuple(t.shape)}")
    half = dim // 2
    dtype = torch.float32 if not t.is_floating_point() else t.dtype
    freqs = torch.exp(
        torch.arange(half, device=t.device, dtype=dtype) * (-math.log(max_period) / (half - 1))
    )
    args = t.to(dtype)[:, None] * freqs[None]  # (b, half)
    return torch.cat([args.sin(), args.cos()], dim=-1)


class SinusoidalEmbedding(nn.Module):
    """Module form of :func:`sinusoidal_embedding`: (b,) -> (b, dim)."""

    def __init__(self, dim: int, max_period: float = 10000.0) -> None:
        super().__init__()
        if dim % 2 or dim < 4:
            raise ValueError(f"SinusoidalEmbedding: dim={dim} must be even and >= 4")
        self.dim, self.max_period = dim, max_period

    def forward(self, t: Tensor) -> Tensor:
        return sinusoidal_embedding(t, self.dim, self.max_period)

    def extra_repr(self) -> str:
        return f"dim={self.dim}"
