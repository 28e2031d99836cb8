"""Relative 3-D attention: rotary position codes on queries and keys (3D Diffuser Actor's),
and the attended points' mean displacement in the output.

Each head's channels are split in three, one third per axis; within a third, channel pairs are
rotated by ``2π x / λ_i`` for wavelengths ``λ_i`` geometric in [min_wavelength,
max_wavelength]. A query at p and a key at q then score ``q_h · R(q - p) k_h``: attention
depends on positions only through differences, so a layer whose features carry no absolute
position is translation-equivariant (not rotation-equivariant: the axes are the world's).

Rotary codes alone leave the values without position: a token can choose *which* points to
attend to but cannot write *where* they are, and a denoiser that must output a displacement
learns slowly (a memorised batch of 4 keyframes kept ~0.2 m of error after 600 steps). Each
head therefore also returns the attention-weighted mean of the keys' positions minus the
query's (positions relative to a reference, the gripper, in units of a scale), mapped into the
output: a difference of positions, so the layer stays translation-equivariant.

The angles are formed in float64 from float64 positions and cast to the features' dtype, so a
translated scene's codes differ from the original's only by that cast.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["Positions", "RelativeAttention", "RotaryCode3D", "TokenBlock"]


@dataclass(frozen=True)
class Positions:
    """Where tokens are, as attention uses it: ``code`` (cos, sin), each (b, 1, n, head_dim),
    and ``rel`` (b, n, 3): positions relative to the reference over the scale, features'
    dtype."""

    code: tuple[Tensor, Tensor]
    rel: Tensor


class RotaryCode3D(nn.Module):
    """Positions (b, n, 3) -> (cos, sin), each (b, 1, n, head_dim), for :func:`rotate_pairs`."""

    def __init__(self, head_dim: int, min_wavelength: float, max_wavelength: float) -> None:
        super().__init__()
        if head_dim % 6:
            raise ValueError(f"RotaryCode3D: head_dim={head_dim} must be a multiple of 6")
        k = head_dim // 6  # frequencies per axis
        wavelengths = torch.logspace(
            math.log10(min_wavelength), math.log10(max_wavelength), k, dtype=torch.float64
        )
        self.register_buffer("freqs", 2 * math.pi / wavelengths, persistent=False)

    def forward(self, xyz: Tensor, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        angles = xyz.to(torch.float64)[..., :, None] * self.freqs  # (b, n, 3, k)
        angles = angles.flatten(-2).repeat_interleave(2, dim=-1)  # (b, n, 6k): pairs share one
        return angles.cos().to(dtype)[:, None], angles.sin().to(dtype)[:, None]


def rotate_pairs(x: Tensor, code: tuple[Tensor, Tensor]) -> Tensor:
    """Rotate channel pairs (2i, 2i + 1) of ``x`` (b, h, n, d) by the code's angles."""
    cos, sin = code
    pair = torch.stack([-x[..., 1::2], x[..., ::2]], dim=-1).flatten(-2)
    return x * cos + pair * sin


class RelativeAttention(nn.Module):
    """Multi-head attention of queries (b, n, dim) on keys (b, m, dim). With positions on both
    sides, scores depend on relative positions only and each head adds its mean displacement
    (module docstring). ``mask`` (b, m) bool: keys to attend to."""

    def __init__(self, dim: int, heads: int, *, positional: bool = True) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)
        self.displacement = nn.Linear(3 * heads, dim) if positional else None

    def forward(
        self,
        x: Tensor,
        context: Tensor,
        x_pos: Positions | None = None,
        context_pos: Positions | None = None,
        mask: Tensor | None = None,
    ) -> Tensor:
        b, n, dim = x.shape
        h, m = self.heads, context.shape[1]
        q = self.q(x).view(b, n, h, -1).transpose(1, 2)  # (b, h, n, d)
        k, v = self.kv(context).view(b, m, 2, h, -1).permute(2, 0, 3, 1, 4)
        attn_mask = None if mask is None else mask[:, None, None, :]
        if x_pos is None or self.displacement is None:
            o = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
            return self.out(o.transpose(1, 2).reshape(b, n, dim))
        q, k = rotate_pairs(q, x_pos.code), rotate_pairs(k, context_pos.code)
        v = torch.cat([v, context_pos.rel[:, None].expand(b, h, m, 3)], dim=-1)
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        shift = (o[..., -3:] - x_pos.rel[:, None]).transpose(1, 2).reshape(b, n, 3 * h)
        return self.out(o[..., :-3].transpose(1, 2).reshape(b, n, dim)) + self.displacement(shift)


class TokenBlock(nn.Module):
    """Pre-norm: relative attention on ``context`` (itself for self-attention), cross-attention
    to the instruction's tokens, MLP; with ``cond_dim`` each sub-layer's input is modulated by
    the condition (adaLN: scale and shift from (b, cond_dim)), as a diffusion transformer's."""

    def __init__(self, dim: int, heads: int, cond_dim: int = 0) -> None:
        super().__init__()
        self.attn = RelativeAttention(dim, heads)
        self.lang = RelativeAttention(dim, heads, positional=False)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))
        self.norms = nn.ModuleList(
            nn.LayerNorm(dim, elementwise_affine=not cond_dim) for _ in range(3)
        )
        self.modulation = nn.Linear(cond_dim, 6 * dim) if cond_dim else None
        if self.modulation is not None:  # start as the identity modulation
            nn.init.zeros_(self.modulation.weight)
            nn.init.zeros_(self.modulation.bias)

    def forward(
        self,
        x: Tensor,
        pos: Positions,
        context: Tensor | None,
        context_pos: Positions | None,
        lang: Tensor,
        lang_mask: Tensor,
        cond: Tensor | None = None,
    ) -> Tensor:
        """x (b, n, dim) at ``pos``; ``context`` (b, m, dim) (None:
        self-attention); lang (b, L, dim) with lang_mask (b, L); cond (b, cond_dim)."""
        mods = [(None, None)] * 3
        if self.modulation is not None:
            scale_shift = self.modulation(cond)[:, None].chunk(6, dim=-1)
            mods = list(zip(scale_shift[::2], scale_shift[1::2]))

        def norm(i: int, y: Tensor) -> Tensor:
            y = self.norms[i](y)
            scale, shift = mods[i]
            return y if scale is None else y * (1 + scale) + shift

        y = norm(0, x)
        if context is None:
            x = x + self.attn(y, y, pos, pos)
        else:
            x = x + self.attn(y, context, pos, context_pos)
        x = x + self.lang(norm(1, x), lang, mask=lang_mask)
        return x + self.mlp(norm(2, x))
