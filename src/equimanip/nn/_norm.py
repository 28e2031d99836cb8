"""Equivariant RMS / layer norms of SH features (EquiformerV2 style, degree-balanced)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..reps import SHLayout, degree_of_row
from ._linear import _check_pos_int, check_sh_features


class _SHNorm(nn.Module):
    centering: bool = False

    def __init__(self, lmax: int, channels: int, eps: float = 1e-5, affine: bool = True) -> None:
        super().__init__()
        _check_pos_int("channels", channels)
        if not eps > 0:
            raise ValueError(f"eps must be > 0, got {eps=}")
        self.lmax, self.channels, self.eps = lmax, channels, eps
        self.rep_in = self.rep_out = SHLayout(lmax, channels)
        deg = degree_of_row(lmax)
        self.register_buffer("degree_of_row", deg, persistent=False)
        # each degree weighs 1/(lmax+1) overall, spread over its 2l+1 rows
        balance = 1.0 / ((2 * deg + 1).to(torch.get_default_dtype()) * (lmax + 1))
        self.register_buffer("balance", balance[:, None], persistent=False)  # (M, 1)
        self.weight = nn.Parameter(torch.ones(lmax + 1, channels)) if affine else None
        self.bias = nn.Parameter(torch.zeros(channels)) if affine and self.centering else None

    def extra_repr(self) -> str:
        return f"{self.rep_in}, eps={self.eps}, affine={self.weight is not None}"

    def forward(self, x: Tensor) -> Tensor:
        check_sh_features(x, self.lmax, self.channels)
        if self.centering:
            x0 = x[..., :1, :]
            x = torch.cat([x0 - x0.mean(dim=-1, keepdim=True), x[..., 1:, :]], dim=-2)
        # mean over channels of the degree-balanced mean square: (..., 1, 1)
        ms = (x.pow(2) * self.balance).sum(dim=-2, keepdim=True).mean(dim=-1, keepdim=True)
        out = x * torch.rsqrt(ms + self.eps)
        if self.weight is not None:
            out = out * self.weight[self.degree_of_row]
        if self.bias is not None:
            out = torch.cat([out[..., :1, :] + self.bias, out[..., 1:, :]], dim=-2)
        return out


class EquivariantRMSNorm(_SHNorm):
    """``x / sqrt(mean_c sum_l mean_m x_lm^2 / (lmax+1) + eps) * w[l, c]``; no centering, no bias.

    Features ``(..., M, c)``; the normalizer is rotation invariant, so the norm is exact.
    """

    centering = False


class EquivariantLayerNorm(_SHNorm):
    """As ``EquivariantRMSNorm`` after centering the l = 0 channels (mean over c), with a bias
    on l = 0 only. Features ``(..., M, c)``."""

    centering = True
