"""Spherical convolution S2 -> SO(3) with a learned filter, evaluated through Wigner-D.

Input: a signal on S2 per channel, as SH coefficients ``f (..., M, c_in)``. Filter: SH
coefficients ``psi (M, c_in, c_out)``. Output: the function on SO(3)

    g_o(R) = (1 / 4 pi) \\int_{S2} sum_i psi_io(R^-1 x) f_i(x) dx
           = sum_l sum_mn F^l_mn[o] D^l_mn(R),   F^l_mn[o] = sum_i f_lm[i] psi_ln[i, o],

as SO(3) Fourier coefficients ``(..., K, c_out)`` (flat (2l+1)x(2l+1) blocks, see
``equimanip.reps._fourier``). Equivariance: rotating the input, ``f'(x) = f(Q^-1 x)`` (i.e.
``f'_l = D_l(Q) f_l``), gives ``g'(R) = g(Q^-1 R)`` exactly, at any ``R``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from ..reps import (
    SHLayout,
    SO3FourierLayout,
    healpix_so3_grid,
    healpix_so3_grid_size,
    so3_num_coeffs,
    wigner_D_flat,
)
from ..reps._cache import tensor_cache
from ._linear import _check_pos_int, check_sh_features


@tensor_cache(maxsize=4)
def _grid_wigner(lmax: int, level: int) -> Tensor:
    """``(r, K)`` float64 flat Wigner-D of the HEALPix SO(3) grid (computed once)."""
    rot, _ = healpix_so3_grid(level, torch.float64)
    return wigner_D_flat(lmax, rot)


class SphericalConv(nn.Module):
    """S2 -> SO(3) spherical convolution (see module docstring).

    ``forward(f (..., M, c_in)) -> F (..., K, c_out)``; ``evaluate(F, rotations (r, 3, 3)) ->
    (..., r, c_out)`` exactly at any rotations; ``evaluate_grid(F) -> (..., 72 * 8**level,
    c_out)`` on the HEALPix grid (``grid_rotations``) in one matmul with a cached ``(r, K)``
    Wigner-D table. Rotations act in the same frame as the input signal (world).
    The float64 table holds ``72 * 8**grid_level * K`` numbers (K = 84 at lmax 3: 25 MB at
    level 3, 1.6 GB at level 5); it is built on the first ``evaluate_grid`` call.
    """

    def __init__(self, lmax: int, c_in: int, c_out: int, grid_level: int = 3) -> None:
        super().__init__()
        _check_pos_int("c_in", c_in)
        _check_pos_int("c_out", c_out)
        healpix_so3_grid_size(grid_level)  # validates grid_level (0..5)
        self.lmax, self.c_in, self.c_out, self.grid_level = lmax, c_in, c_out, grid_level
        self.rep_in = SHLayout(lmax, c_in)
        self.rep_out = SO3FourierLayout(lmax, c_out)
        self.num_coeffs = so3_num_coeffs(lmax)
        m = (lmax + 1) ** 2
        self.weight = nn.Parameter(torch.randn(m, c_in, c_out) / math.sqrt(c_in * m))
        self._grid_cache: dict[tuple[torch.dtype, torch.device], Tensor] = {}

    def extra_repr(self) -> str:
        return f"{self.rep_in} -> {self.rep_out}, grid_level={self.grid_level}"

    def forward(self, x: Tensor) -> Tensor:
        check_sh_features(x, self.lmax, self.c_in)
        blocks = []
        for l in range(self.lmax + 1):
            sl = slice(l * l, (l + 1) ** 2)
            # (..., m, i) x (n, i, o) -> (..., m, n, o)
            blk = torch.einsum("...mi,nio->...mno", x[..., sl, :], self.weight[sl])
            blocks.append(blk.flatten(-3, -2))
        return torch.cat(blocks, dim=-2)  # (..., K, c_out)

    def _check_coeffs(self, coeffs: Tensor) -> None:
        if coeffs.ndim < 2 or coeffs.shape[-2:] != (self.num_coeffs, self.c_out):
            raise ValueError(
                f"coeffs must have shape (..., {self.num_coeffs}, {self.c_out}), "
                f"got {tuple(coeffs.shape)}"
            )

    def evaluate(self, coeffs: Tensor, rotations: Tensor) -> Tensor:
        """``(..., K, c_out)`` at ``rotations (r, 3, 3)`` -> ``(..., r, c_out)``."""
        self._check_coeffs(coeffs)
        if rotations.ndim != 3 or rotations.shape[-2:] != (3, 3):
            raise ValueError(f"rotations must be (r, 3, 3), got {tuple(rotations.shape)}")
        d = wigner_D_flat(self.lmax, rotations.to(coeffs.dtype))  # (r, K)
        return torch.matmul(d, coeffs)

    @property
    def grid_rotations(self) -> Tensor:
        """``(72 * 8**grid_level, 3, 3)`` float64 HEALPix grid (see ``healpix_so3_grid``)."""
        return healpix_so3_grid(self.grid_level, torch.float64)[0]

    def grid_wigner(self, dtype: torch.dtype, device: torch.device) -> Tensor:
        """Cached ``(r, K)`` Wigner-D table of the grid in ``dtype`` on ``device``."""
        key = (dtype, torch.device(device))
        table = self._grid_cache.get(key)
        if table is None:
            table = _grid_wigner(self.lmax, self.grid_level).to(device, dtype)
            self._grid_cache[key] = table
        return table

    def evaluate_grid(self, coeffs: Tensor) -> Tensor:
        """``(..., K, c_out)`` -> ``(..., r, c_out)`` on the whole HEALPix grid (one matmul)."""
        self._check_coeffs(coeffs)
        return torch.matmul(self.grid_wigner(coeffs.dtype, coeffs.device), coeffs)
