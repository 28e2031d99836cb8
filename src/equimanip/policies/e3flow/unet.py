"""SDTU: the spherical denoising temporal U-Net of SDP / E3Flow, in the SH domain.

Features are ``(b, h, M, c)``: h action steps, M = (lmax+1)**2 SH rows, c channels. Every map
acts per degree l with weights independent of m (E3Flow eq. 12), so it commutes with the
block-diagonal Wigner-D action of a rotation::

    x (b, h, M, c_in)
      level i (widths w_0 .. w_{L-1}): 2 x SHResidualBlock -> skip_i; stride-2 SHTemporalConv1d
                                        (h -> h/2) below the last level     16 -> 8 -> 4
      middle: 2 x SHResidualBlock at w_{L-1}
      up, i = L-2 .. 0: SHTemporalConvTranspose1d (h -> 2h), concat skip_i,
                        2 x SHResidualBlock -> w_i                          4 -> 8 -> 16
      head: SHTemporalConv1d -> EquivariantRMSNorm -> activation -> EquivariantLinear -> c_out

SHResidualBlock (Diffusion Policy's conditional residual block in the SH domain)::

    h = act(RMSNorm(SHTemporalConv1d(x)))
    h = h + EFiLM(h | cond_sh, cond)      E3Flow eq. 13, gamma/beta from the SH condition,
                                          the invariant cond (flow time) on l = 0
    h = act(RMSNorm(SHTemporalConv1d(h)))
    out = h + EquivariantLinear(x)        (identity when c_in == c_out)

The activation is NormGate ("gate": exact) or the separable S2 activation ("s2": up to its
grid's aliasing). Biases sit on l = 0 only; the RMS norm's statistic is invariant.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ...nn import (
    EFiLM,
    EquivariantLinear,
    EquivariantRMSNorm,
    NormGate,
    SeparableS2Activation,
    SHTemporalConv1d,
    SHTemporalConvTranspose1d,
)

__all__ = ["SHConditionalUnet1d", "SHResidualBlock", "activation"]


def activation(kind: str, lmax: int, channels: int) -> nn.Module:
    """NormGate ("gate", exact) or SeparableS2Activation ("s2") on (..., M, channels)."""
    if kind == "gate":
        return NormGate(lmax, channels)
    if kind == "s2":
        return SeparableS2Activation(lmax, channels)
    raise ValueError(f"activation={kind!r} must be 'gate' or 's2'")


class SHResidualBlock(nn.Module):
    """See the module docstring. forward(x (b, h, M, c_in), cond_sh (b, 1, M', c_cond),
    cond (b, 1, cond_dim)) -> (b, h, M, c_out)."""

    def __init__(
        self,
        lmax: int,
        c_in: int,
        c_out: int,
        *,
        cond_channels: int,
        cond_dim: int,
        kernel_size: int,
        act: str,
        cond_lmax: int | None = None,
    ) -> None:
        super().__init__()
        self.conv1 = SHTemporalConv1d(lmax, c_in, c_out, kernel_size)
        self.norm1 = EquivariantRMSNorm(lmax, c_out)
        self.act1 = activation(act, lmax, c_out)
        self.film = EFiLM(lmax, c_out, cond_lmax or lmax, cond_channels, cond_dim)
        self.conv2 = SHTemporalConv1d(lmax, c_out, c_out, kernel_size)
        self.norm2 = EquivariantRMSNorm(lmax, c_out)
        self.act2 = activation(act, lmax, c_out)
        self.skip = EquivariantLinear(lmax, c_in, c_out, bias=False) if c_in != c_out else None

    def forward(self, x: Tensor, cond_sh: Tensor, cond: Tensor) -> Tensor:
        h = self.act1(self.norm1(self.conv1(x)))
        h = h + self.film(h, cond_sh, cond)
        h = self.act2(self.norm2(self.conv2(h)))
        return h + (x if self.skip is None else self.skip(x))


class SHConditionalUnet1d(nn.Module):
    """SDTU over an action chunk; see the module docstring.

    Args:
        lmax: SH degree of the hidden features (the input / output may use l <= 1 only).
        c_in, c_out: channels of the input and output SH features.
        widths: channels per level; the horizon must divide by 2**(len(widths) - 1).
        cond_channels: channels of the SH condition ``cond_sh``, of degree ``cond_lmax``
            (default lmax; >= lmax, its degrees above lmax are not used).
        cond_dim: size of the invariant condition ``cond`` (the time embedding).
        kernel_size: odd temporal kernel of the residual blocks.
        act: "gate" or "s2".

    forward(x (b, h, M, c_in), cond_sh (b, M', cond_channels), cond (b, cond_dim))
        -> (b, h, M, c_out).
    """

    def __init__(
        self,
        lmax: int,
        c_in: int,
        c_out: int,
        widths: tuple[int, ...],
        *,
        cond_channels: int,
        cond_dim: int,
        kernel_size: int = 5,
        act: str = "gate",
        cond_lmax: int | None = None,
    ) -> None:
        super().__init__()
        self.lmax, self.widths = lmax, tuple(widths)
        res = dict(
            cond_channels=cond_channels,
            cond_dim=cond_dim,
            kernel_size=kernel_size,
            act=act,
            cond_lmax=cond_lmax or lmax,
        )
        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        c = c_in
        for i, w in enumerate(widths):
            self.down.append(
                nn.ModuleList(
                    [SHResidualBlock(lmax, c, w, **res), SHResidualBlock(lmax, w, w, **res)]
                )
            )
            if i < len(widths) - 1:  # kernel 3, stride 2, as Diffusion Policy's Downsample1d
                self.downsample.append(SHTemporalConv1d(lmax, w, w, 3, stride=2))
            c = w
        self.mid = nn.ModuleList([SHResidualBlock(lmax, c, c, **res) for _ in range(2)])
        self.upsample = nn.ModuleList()
        self.up = nn.ModuleList()
        for i in reversed(range(len(widths) - 1)):
            self.upsample.append(SHTemporalConvTranspose1d(lmax, c, c, 4, stride=2))
            self.up.append(
                nn.ModuleList(
                    [
                        SHResidualBlock(lmax, c + widths[i], widths[i], **res),
                        SHResidualBlock(lmax, widths[i], widths[i], **res),
                    ]
                )
            )
            c = widths[i]
        self.head_conv = SHTemporalConv1d(lmax, c, c, kernel_size)
        self.head_norm = EquivariantRMSNorm(lmax, c)
        self.head_act = activation(act, lmax, c)
        self.head = EquivariantLinear(lmax, c, c_out)

    def forward(self, x: Tensor, cond_sh: Tensor, cond: Tensor) -> Tensor:
        cond_sh, cond = cond_sh.unsqueeze(1), cond.unsqueeze(1)  # broadcast over the h steps
        skips = []
        for i, blocks in enumerate(self.down):
            for block in blocks:
                x = block(x, cond_sh, cond)
            skips.append(x)
            if i < len(self.downsample):
                x = self.downsample[i](x)  # (b, h / 2, M, w_i)
        for block in self.mid:
            x = block(x, cond_sh, cond)
        for up, blocks, skip in zip(self.upsample, self.up, reversed(skips[:-1])):
            x = up(x, length=skip.shape[1])  # (b, 2 h, M, c)
            x = torch.cat([x, skip], dim=-1)  # (b, 2 h, M, c + w_i)
            for block in blocks:
                x = block(x, cond_sh, cond)
        x = self.head_act(self.head_norm(self.head_conv(x)))
        return self.head(x)
