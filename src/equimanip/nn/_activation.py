"""Nonlinearities of SH features: norm gate, S2 (grid) activation, separable S2 activation."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from ..reps import S2Grid, SHLayout, degree_of_row
from ._linear import _check_pos_int, check_sh_features


def default_s2_resolution(lmax: int) -> tuple[int, int]:
    """Default Gauss-Legendre grid ``(n_beta, n_alpha)`` of ``S2Activation`` for ``lmax``.

    Chosen from the measured equivariance error (docs/s2_activation.md): ``(9 lmax + 2,
    18 lmax + 4)``, i.e. 29 x 58 at lmax 3, which keeps both the Frobenius ratio and the max-abs
    ratio of a SiLU (plain and separable) below 4e-4 for unit-variance coefficients at every
    lmax <= 6, within the "grid" tolerance (1e-3) with a 2.5x margin. The earlier 20 x 40 met
    1e-3 on the Frobenius ratio only (max-abs 1.1-1.5e-3) at 0.55x the cost.
    """
    return 9 * lmax + 2, 18 * lmax + 4


def s2_activation_equivariance_error(
    lmax: int,
    resolution: tuple[int, int] | None = None,
    act: Callable[[Tensor], Tensor] | None = None,
    n_rotations: int = 20,
    batch: int = 32,
    channels: int = 8,
    seed: int = 0,
) -> tuple[float, float]:
    """(median, worst) relative error ``|f(D x) - D f(x)| / |D f(x)|`` of ``S2Activation`` in
    float64 over random rotations, for standard-normal coefficients ``x (batch, M, channels)``."""
    from ..geometry import random_rotation_matrix
    from ..reps import wigner_D

    gen = torch.Generator().manual_seed(seed)
    m = (lmax + 1) ** 2
    x = torch.randn(batch, m, channels, generator=gen, dtype=torch.float64)
    rot = random_rotation_matrix(n_rotations, dtype=torch.float64, generator=gen)
    d = wigner_D(lmax, rot)  # (r, M, M)
    layer = S2Activation(lmax, channels, act=act, resolution=resolution).double()
    rhs = torch.einsum("rij,bjc->rbic", d, layer(x))
    lhs = layer(torch.einsum("rij,bjc->rbic", d, x))
    err = (lhs - rhs).flatten(1).norm(dim=1) / rhs.flatten(1).norm(dim=1)
    return float(err.median()), float(err.max())


class NormGate(nn.Module):
    """Gated nonlinearity: ``y_0 = SiLU(x_0)``, ``y_l = x_l * sigmoid(g_l)`` for ``l > 0``.

    The gates ``g (..., lmax, c)`` are a linear map of invariants only: the l = 0 channels and
    the norms ``|x_l|`` of every degree and channel. Features ``(..., M, c)``; exact.
    """

    def __init__(self, lmax: int, channels: int, eps: float = 1e-12) -> None:
        super().__init__()
        _check_pos_int("channels", channels)
        if lmax < 1:
            raise ValueError(f"lmax must be >= 1 for a gate, got {lmax=}")
        self.lmax, self.channels, self.eps = lmax, channels, eps
        self.rep_in = self.rep_out = SHLayout(lmax, channels)
        self.gate = nn.Linear((lmax + 1) * channels, lmax * channels)
        deg = degree_of_row(lmax)
        self.register_buffer("gate_row", (deg[1:] - 1), persistent=False)  # (M-1,) in 0..lmax-1

    def extra_repr(self) -> str:
        return f"{self.rep_in}"

    def forward(self, x: Tensor) -> Tensor:
        check_sh_features(x, self.lmax, self.channels)
        x0 = x[..., 0, :]  # (..., c)
        norms = [
            torch.sqrt(x[..., l * l : (l + 1) ** 2, :].pow(2).sum(-2) + self.eps)
            for l in range(1, self.lmax + 1)
        ]
        inv = torch.cat([x0, *norms], dim=-1)  # (..., (lmax+1) c)
        g = torch.sigmoid(self.gate(inv)).unflatten(-1, (self.lmax, self.channels))
        return torch.cat(
            [nn.functional.silu(x0)[..., None, :], x[..., 1:, :] * g[..., self.gate_row, :]], -2
        )


class S2Activation(nn.Module):
    """Pointwise activation on an S2 grid: ``coeffs -> grid values -> act -> coeffs``.

    Features ``(..., M, c)``; grid: Gauss-Legendre ``resolution = (n_beta, n_alpha)`` (default
    ``default_s2_resolution(lmax)``), back-projection by quadrature onto degrees ``<= lmax``.
    Equivariant up to aliasing of the activation's high frequencies (measured:
    docs/s2_activation.md).
    """

    def __init__(
        self,
        lmax: int,
        channels: int,
        act: Callable[[Tensor], Tensor] | None = None,
        resolution: tuple[int, int] | None = None,
    ) -> None:
        super().__init__()
        _check_pos_int("channels", channels)
        self.lmax, self.channels = lmax, channels
        self.act = act if act is not None else nn.SiLU()
        self.resolution = (
            tuple(resolution) if resolution is not None else default_s2_resolution(lmax)
        )
        if len(self.resolution) != 2:
            raise ValueError(f"resolution must be (n_beta, n_alpha), got {resolution=!r}")
        self.rep_in = self.rep_out = SHLayout(lmax, channels)
        grid = S2Grid(lmax, "gauss_legendre", n_beta=self.resolution[0], n_alpha=self.resolution[1])
        self._grid = grid  # float64 masters: casting the module re-derives the buffers from them
        dt = torch.get_default_dtype()
        self.register_buffer("to_grid", grid.to_grid.to(dt), persistent=False)  # (G, M)
        self.register_buffer("from_grid", grid.from_grid.to(dt), persistent=False)  # (M, G)

    def _apply(self, fn, recurse=True):  # keep float64 precision across .to(float64)
        super()._apply(fn, recurse)
        for name in ("to_grid", "from_grid"):
            buf = getattr(self, name)
            setattr(self, name, getattr(self._grid, name).to(buf.device, buf.dtype))
        return self

    def extra_repr(self) -> str:
        return f"{self.rep_in}, grid=GL{self.resolution[0]}x{self.resolution[1]}"

    def forward(self, x: Tensor) -> Tensor:
        check_sh_features(x, self.lmax, self.channels)
        return self.act_on_grid(x)

    def act_on_grid(self, x: Tensor) -> Tensor:
        """``forward`` without the input check."""
        values = torch.matmul(self.to_grid, x)  # (..., G, c)
        return torch.matmul(self.from_grid, self.act(values))  # (..., M, c)


class SeparableS2Activation(S2Activation):
    """EquiformerV2's FFN activation: ``y_0 = SiLU(x_0)``; ``y_{l>0}`` from ``S2Activation(x)``.

    Features ``(..., M, c)``; the constructor and the grid are ``S2Activation``'s.
    """

    def forward(self, x: Tensor) -> Tensor:
        check_sh_features(x, self.lmax, self.channels)
        y = self.act_on_grid(x)
        return torch.cat([nn.functional.silu(x[..., :1, :]), y[..., 1:, :]], dim=-2)
