"""Per-degree linear map of SH features, and the SH input check shared by the SH layers."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from ..reps import SHLayout, num_sh
from ._points import check_finite


def check_sh_features(x: Tensor, lmax: int, channels: int | None, name: str = "x") -> None:
    """ValueError naming ``name`` unless ``x`` is a finite float ``(..., (lmax+1)**2, channels)``.

    Cheap (shape checks and one reduction); skipped while ``torch.compile`` traces.
    """
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a tensor, got {type(x).__name__}")
    m = num_sh(lmax)
    if x.ndim < 2 or x.shape[-2] != m or (channels is not None and x.shape[-1] != channels):
        rows = x.shape[-2] if x.ndim >= 2 else None
        hint = ""
        if rows is not None and rows != m and math.isqrt(rows) ** 2 == rows:
            hint = f" (it has {rows} SH rows: lmax={math.isqrt(rows) - 1}, expected lmax={lmax})"
        c = "c" if channels is None else channels
        raise ValueError(
            f"{name} must have shape (..., {m}, {c}) for lmax={lmax}, got {tuple(x.shape)}{hint}"
        )
    if not x.is_floating_point():
        raise ValueError(f"{name} must be floating point, got dtype {x.dtype}")
    if not torch.compiler.is_compiling():
        check_finite(name, x)


def _check_pos_int(name: str, v: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"{name} must be a positive int, got {name}={v!r}")


class EquivariantLinear(nn.Module):
    """Channel mixing per degree: ``y_l = x_l @ W_l (+ b on l = 0)``, ``W_l`` shared over ``m``.

    Input ``(..., M, c_in)``, output ``(..., M, c_out)``, ``M = (lmax+1)**2`` (any frame; the
    map commutes with rotations exactly).
    """

    def __init__(self, lmax: int, c_in: int, c_out: int, bias: bool = True) -> None:
        super().__init__()
        _check_pos_int("c_in", c_in)
        _check_pos_int("c_out", c_out)
        self.lmax, self.c_in, self.c_out = lmax, c_in, c_out
        self.rep_in = SHLayout(lmax, c_in)
        self.rep_out = SHLayout(lmax, c_out)
        self.weight = nn.Parameter(torch.randn(lmax + 1, c_in, c_out) / math.sqrt(c_in))
        self.bias = nn.Parameter(torch.zeros(c_out)) if bias else None

    def extra_repr(self) -> str:
        return f"{self.rep_in} -> {self.rep_out}, bias={self.bias is not None}"

    def forward(self, x: Tensor) -> Tensor:
        check_sh_features(x, self.lmax, self.c_in)
        out = torch.cat(
            [
                torch.matmul(x[..., l * l : (l + 1) ** 2, :], self.weight[l])
                for l in range(self.lmax + 1)
            ],
            dim=-2,
        )
        if self.bias is not None:
            out = torch.cat([out[..., :1, :] + self.bias, out[..., 1:, :]], dim=-2)
        return out
