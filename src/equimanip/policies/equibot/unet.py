"""EquiBot's SO(3)-equivariant conditional U-Net over the action horizon.

Two streams run side by side at every level:

* vector channels ``v`` (b, c, 3, h): :class:`VecConv1d` (weights shared over xyz, no bias),
  vector FiLM, :class:`VNLeakyReLU`; no bias and no normalisation ever act on them;
* scalar channels ``s`` (b, c_s, h): ordinary Conv1d / GroupNorm / Mish (they are invariant).

They meet only through invariants: ``s += W <v, u(v)>`` (the projection of every vector channel
on a learned unit direction, an invariant) and ``v *= sigmoid(W' s)`` (invariant gating).
Conditioning: an invariant vector ``cond`` (b, d) (step embedding + invariant observation
features) gives per-channel FiLM scales for both streams and the scalar shift; an equivariant
vector set ``cond_vec`` (b, e, 3) gives the vector FiLM shift through a vector-neuron MLP whose
hidden channels ``cond`` scales.
So ``net(R v, s, R cond_vec, cond) = (R v', s')``: SO(3)-equivariant. Scale and translation are
removed before (canonicalisation), so non-homogeneous scalar layers are fine.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ...nn._vector_neurons import VecConv1d, VNLayout, VNLeakyReLU, VNLinear, vn_dot

__all__ = ["VecConditionalUnet1d", "default_scalar_widths"]

_EPS = 1e-12


def default_scalar_widths(widths: tuple[int, ...]) -> tuple[int, ...]:
    """Scalar channels per level when none are given: half the vector channels, at least 8."""
    return tuple(max(8, w // 2) for w in widths)


def _groups(c: int) -> int:
    """GroupNorm groups for c scalar channels: at most 8, at least 8 channels per group (a group
    of one channel over a short horizon has a tiny variance and amplifies rounding errors)."""
    for g in (8, 4, 2):
        if c % g == 0 and c // g >= 8:
            return g
    return 1


class _Fuse(nn.Module):
    """Invariant exchange between the streams (see the module docstring)."""

    def __init__(self, c: int, cs: int) -> None:
        super().__init__()
        self.direction = nn.Parameter(torch.randn(c, c) / c**0.5)
        self.to_scalar = nn.Conv1d(c, cs, 1)
        self.gate = nn.Conv1d(cs, c, 1)

    def forward(self, v: Tensor, s: Tensor) -> tuple[Tensor, Tensor]:
        k = torch.einsum("oc,bcdt->bodt", self.direction, v)  # (b, c, 3, h)
        k = k / (k * k).sum(2, keepdim=True).sqrt().clamp_min(_EPS)
        s = s + self.to_scalar(vn_dot(v, k, channel_dim=-3))  # (b, cs, h)
        v = v * torch.sigmoid(self.gate(s))[:, :, None]  # (b, c, 3, h)
        return v, s


class _ConvBlock(nn.Module):
    """VecConv1d + Conv1d, fuse, [FiLM], activations."""

    def __init__(self, c_in: int, cs_in: int, c: int, cs: int, kernel: int) -> None:
        super().__init__()
        self.vconv = VecConv1d(c_in, c, kernel)
        self.sconv = nn.Conv1d(cs_in, cs, kernel, padding=kernel // 2)
        self.fuse = _Fuse(c, cs)
        self.vact = VNLeakyReLU(c, 0.2, channel_dim=-3)
        self.snorm = nn.GroupNorm(_groups(cs), cs)

    def forward(self, v: Tensor, s: Tensor, film=None) -> tuple[Tensor, Tensor]:
        v, s = self.fuse(self.vconv(v), self.sconv(s))
        if film is not None:
            vscale, vbias, sscale, sbias = film
            v, s = v * (1 + vscale) + vbias, s * (1 + sscale) + sbias
        return self.vact(v), F.mish(self.snorm(s))


class _FiLM(nn.Module):
    """FiLM of both streams from the conditions.

    Vector shift: a one-hidden-layer vector-neuron MLP of ``cond_vec`` whose hidden channels are
    scaled by the invariant ``cond`` (step embedding included), so that the shift depends on the
    diffusion step and on the invariants as Diffusion Policy's FiLM does (a plain linear map of
    ``cond_vec`` would add the same shift at every step). Vector scale, scalar scale and shift:
    a linear map of ``Mish(cond)``. Invariant scalings of vector channels keep it equivariant.
    """

    def __init__(self, c: int, cs: int, cond_dim: int, cond_vec: int) -> None:
        super().__init__()
        self.c, self.cs = c, cs
        self.mlp = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c + 2 * cs))
        self.vin = VNLinear(cond_vec, c)
        self.vact = VNLeakyReLU(c, 0.2)
        self.vout = VNLinear(c, c)

    def forward(self, cond: Tensor, cond_vec: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """-> vector scale (b, c, 1, 1), vector shift (b, c, 3, 1), scalar scale and shift
        (b, cs, 1)."""
        c, cs = self.c, self.cs
        p = self.mlp(cond)  # (b, 2 c + 2 cs), invariant
        vscale = p[:, :c, None, None]
        sscale = p[:, c : c + cs, None]
        sbias = p[:, c + cs : c + 2 * cs, None]
        hidden = self.vin(cond_vec) * (1 + p[:, c + 2 * cs :, None])  # (b, c, 3)
        vbias = self.vout(self.vact(hidden))[..., None]  # equivariant
        return vscale, vbias, sscale, sbias


class _ResBlock(nn.Module):
    def __init__(
        self, c_in: int, cs_in: int, c: int, cs: int, cond_dim: int, cond_vec: int, kernel: int
    ) -> None:
        super().__init__()
        self.block1 = _ConvBlock(c_in, cs_in, c, cs, kernel)
        self.block2 = _ConvBlock(c, cs, c, cs, kernel)
        self.film = _FiLM(c, cs, cond_dim, cond_vec)
        self.vres = VecConv1d(c_in, c, 1) if c_in != c else nn.Identity()
        self.sres = nn.Conv1d(cs_in, cs, 1) if cs_in != cs else nn.Identity()

    def forward(self, v, s, cond, cond_vec):
        hv, hs = self.block1(v, s, self.film(cond, cond_vec))
        hv, hs = self.block2(hv, hs)
        return hv + self.vres(v), hs + self.sres(s)


class _Down(nn.Module):
    def __init__(self, c: int, cs: int) -> None:
        super().__init__()
        self.v = VecConv1d(c, c, 3, stride=2, padding=1)
        self.s = nn.Conv1d(cs, cs, 3, stride=2, padding=1)

    def forward(self, v, s):
        return self.v(v), self.s(s)


class _Up(nn.Module):
    """Nearest upsampling x2 then a kernel-3 convolution (equivariant: weights shared over xyz)."""

    def __init__(self, c: int, cs: int) -> None:
        super().__init__()
        self.v = VecConv1d(c, c, 3)
        self.s = nn.Conv1d(cs, cs, 3, padding=1)

    def forward(self, v, s):
        v = F.interpolate(v, scale_factor=(1, 2), mode="nearest")
        s = F.interpolate(s, scale_factor=2, mode="nearest")
        return self.v(v), self.s(s)


class VecConditionalUnet1d(nn.Module):
    """SO(3)-equivariant conditional U-Net (see the module docstring).

    forward(v (b, vec_in, 3, h), s (b, scalar_in, h), cond (b, cond_dim), cond_vec (b, e, 3))
      -> (v' (b, vec_in, 3, h), s' (b, scalar_in, h)); ``h`` divisible by 2**(levels - 1).

    Args:
        widths: vector channels per level (paper 256/512/1024).
        scalar_widths: scalar channels per level (default: widths // 2, at least 8).
    """

    def __init__(
        self,
        *,
        vec_in: int,
        scalar_in: int,
        cond_dim: int,
        cond_vec: int,
        widths: tuple[int, ...] = (64, 128, 256),
        scalar_widths: tuple[int, ...] | None = None,
        kernel: int = 5,
    ) -> None:
        super().__init__()
        widths = tuple(widths)
        if scalar_widths is None:
            scalar_widths = default_scalar_widths(widths)
        scalar_widths = tuple(scalar_widths)
        if not widths or len(scalar_widths) != len(widths) or min(widths + scalar_widths) < 1:
            raise ValueError(
                f"widths={widths} and scalar_widths={scalar_widths} must be "
                "non-empty positive tuples of the same length"
            )
        if kernel % 2 != 1:
            raise ValueError(f"kernel must be odd, got {kernel=}")
        self.vec_in, self.scalar_in, self.levels = vec_in, scalar_in, len(widths)
        self.rep_in, self.rep_out = VNLayout(vec_in), VNLayout(vec_in)
        args = dict(cond_dim=cond_dim, cond_vec=cond_vec, kernel=kernel)
        self.down = nn.ModuleList()
        c_prev, cs_prev = vec_in, scalar_in
        for i, (c, cs) in enumerate(zip(widths, scalar_widths)):
            last = i == len(widths) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        _ResBlock(c_prev, cs_prev, c, cs, **args),
                        _ResBlock(c, cs, c, cs, **args),
                        nn.Identity() if last else _Down(c, cs),
                    ]
                )
            )
            c_prev, cs_prev = c, cs
        self.mid = nn.ModuleList(
            [_ResBlock(c_prev, cs_prev, c_prev, cs_prev, **args) for _ in range(2)]
        )
        self.up = nn.ModuleList()
        rev = list(zip(widths, scalar_widths))[::-1]
        for i in range(len(rev) - 1):
            (c, cs), (c_out, cs_out) = rev[i], rev[i + 1]
            self.up.append(
                nn.ModuleList(
                    [
                        _ResBlock(2 * c, 2 * cs, c_out, cs_out, **args),
                        _ResBlock(c_out, cs_out, c_out, cs_out, **args),
                        _Up(c_out, cs_out),
                    ]
                )
            )
        c0, cs0 = widths[0], scalar_widths[0]
        self.final_block = _ConvBlock(c0, cs0, c0, cs0, kernel)
        self.final_v = VecConv1d(c0, vec_in, 1)
        self.final_s = nn.Conv1d(cs0, scalar_in, 1)

    def forward(
        self, v: Tensor, s: Tensor, cond: Tensor, cond_vec: Tensor
    ) -> tuple[Tensor, Tensor]:
        h = v.shape[-1]
        if h % 2 ** (self.levels - 1):
            raise ValueError(
                f"horizon h={h} must be divisible by 2**(levels-1)={2 ** (self.levels - 1)}"
            )
        skips = []
        for res1, res2, down in self.down:
            v, s = res1(v, s, cond, cond_vec)
            v, s = res2(v, s, cond, cond_vec)
            skips.append((v, s))
            if not isinstance(down, nn.Identity):
                v, s = down(v, s)
        for res in self.mid:
            v, s = res(v, s, cond, cond_vec)
        for res1, res2, up in self.up:  # skips of the deepest levels first (as Diffusion Policy)
            sv, ss = skips.pop()
            v, s = res1(torch.cat([v, sv], dim=1), torch.cat([s, ss], dim=1), cond, cond_vec)
            v, s = res2(v, s, cond, cond_vec)
            v, s = up(v, s)
        v, s = self.final_block(v, s)
        return self.final_v(v), self.final_s(s)

    def extra_repr(self) -> str:
        return f"{self.rep_in} + {self.scalar_in} scalars, levels={self.levels}"
