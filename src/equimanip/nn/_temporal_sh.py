"""1-D temporal convolution of SH features, per degree, weights independent of m (E3Flow)."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from ..reps import SHLayout, degree_of_row
from ._linear import _check_pos_int, check_sh_features


class SHTemporalConv1d(nn.Module):
    """``y_l[t] = sum_k x_l[t + k - k//2] @ W_l[k] (+ b on l = 0)``; 'same' zero padding.

    Features ``(b, t, M, c)`` (time second; any leading dims before ``t`` are flattened), output
    ``(b, t, M, c_out)``. All rows of degree l share ``W_l (c_out, c_in, kernel_size)``, so the map
    commutes with Wigner-D rotations exactly. One grouped ``conv1d`` (groups = M) per call.
    """

    def __init__(
        self, lmax: int, c_in: int, c_out: int, kernel_size: int, bias: bool = True
    ) -> None:
        super().__init__()
        _check_pos_int("c_in", c_in)
        _check_pos_int("c_out", c_out)
        _check_pos_int("kernel_size", kernel_size)
        if kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd ('same' padding), got {kernel_size=}")
        self.lmax, self.c_in, self.c_out, self.kernel_size = lmax, c_in, c_out, kernel_size
        self.rep_in = SHLayout(lmax, c_in)
        self.rep_out = SHLayout(lmax, c_out)
        bound = 1.0 / math.sqrt(c_in * kernel_size)
        self.weight = nn.Parameter(
            torch.empty(lmax + 1, c_out, c_in, kernel_size).uniform_(-bound, bound)
        )
        self.bias = nn.Parameter(torch.zeros(c_out)) if bias else None
        self.register_buffer("degree_of_row", degree_of_row(lmax), persistent=False)

    def extra_repr(self) -> str:
        bias = self.bias is not None
        return f"{self.rep_in} -> {self.rep_out}, kernel_size={self.kernel_size}, bias={bias}"

    def forward(self, x: Tensor) -> Tensor:
        check_sh_features(x, self.lmax, self.c_in)
        if x.ndim < 3:
            raise ValueError(f"x must have shape (b, t, M, c), got {tuple(x.shape)}")
        lead, (t, m, c) = x.shape[:-3], x.shape[-3:]
        xb = x.reshape(-1, t, m, c).permute(0, 2, 3, 1).reshape(-1, m * c, t)  # (b, M c_in, t)
        w = self.weight[self.degree_of_row].reshape(m * self.c_out, c, self.kernel_size)
        y = nn.functional.conv1d(xb, w, padding=self.kernel_size // 2, groups=m)  # (b, M c_out, t)
        y = y.reshape(-1, m, self.c_out, t).permute(0, 3, 1, 2)  # (b, t, M, c_out)
        if self.bias is not None:
            y = torch.cat([y[..., :1, :] + self.bias, y[..., 1:, :]], dim=-2)
        return y.reshape(*lead, t, m, self.c_out)
