"""Fourier transforms on S2 (SH coefficients <-> grid values) and SO(3) (Wigner-D coefficients).

S2: ``f(x) = sum_lm f_lm Y_lm(x)`` with the 'component' harmonics of ``spherical_harmonics``;
``f_lm = (1 / 4 pi) \\int f Y_lm dx``, computed by the grid's quadrature.

SO(3): ``f(R) = sum_l sum_mn F^l_mn D^l_mn(R)``; coefficients are laid out flat, degree-major,
each block ``(2l+1) x (2l+1)`` row-major (``so3_num_coeffs(lmax) = sum (2l+1)^2``), channels
last: ``(..., K, c)``. ``F^l = (2l+1) \\int f(R) D^l(R) dR`` (normalized Haar measure).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from ._grids import s2_product_grid, so3_product_grid
from ._layout import LMAX_SUPPORTED, _check_lmax
from ._sh import spherical_harmonics
from ._wigner import _check_rotation_input, wigner_D_blocks


def so3_num_coeffs(lmax: int) -> int:
    """``K = sum_{l<=lmax} (2l+1)^2`` SO(3) Fourier coefficients."""
    _check_lmax(lmax, "lmax")
    return (lmax + 1) * (2 * lmax + 1) * (2 * lmax + 3) // 3


def so3_degree_of_coeff(lmax: int) -> torch.Tensor:
    """``(K,)`` long tensor: the degree of every flat SO(3) coefficient."""
    _check_lmax(lmax, "lmax")
    sizes = torch.tensor([(2 * l + 1) ** 2 for l in range(lmax + 1)])
    return torch.repeat_interleave(torch.arange(lmax + 1), sizes)


def wigner_D_flat(lmax: int, R: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3) -> (..., K)``: the blocks ``D^l(R)`` flattened row-major, degree-major."""
    blocks = wigner_D_blocks(lmax, R)
    return torch.cat([b.flatten(-2) for b in blocks], dim=-1)


def so3_evaluate(coeffs: torch.Tensor, lmax: int, R: torch.Tensor) -> torch.Tensor:
    """Evaluate ``f(R) = sum F^l_mn D^l_mn(R)``: coeffs ``(..., K, c)``, R ``(r, 3, 3)`` ->
    ``(..., r, c)``. Exact at any rotations (no grid)."""
    _check_lmax(lmax, "lmax", LMAX_SUPPORTED)
    _check_rotation_input(R)
    k = so3_num_coeffs(lmax)
    if coeffs.ndim < 2 or coeffs.shape[-2] != k:
        raise ValueError(f"coeffs must be (..., {k}, c) for lmax={lmax}, got {tuple(coeffs.shape)}")
    d = wigner_D_flat(lmax, R.to(coeffs.dtype)).reshape(-1, k)  # (r, K)
    return torch.matmul(d, coeffs)


class S2Grid:
    """A quadrature grid on S2 with the SH transform matrices for degrees ``<= lmax``.

    Defaults: Gauss-Legendre ``(lmax+1) x (2 lmax + 1)`` (exact round trip of band-limited
    functions); equiangular ``(2 lmax + 1) x (2 lmax + 1)``. Larger grids (as the S2 activation
    needs) are given by ``n_beta`` / ``n_alpha``. Tensors are float64 on CPU; ``matrices(dtype,
    device)`` returns cast copies (cached).

    Attributes: ``xyz (G, 3)``, ``angles (G, 2)`` (beta, alpha), ``weights (G,)`` (sum 4 pi),
    ``to_grid (G, M)`` (= Y), ``from_grid (M, G)`` (= Y^T diag(w) / 4 pi).
    """

    def __init__(
        self,
        lmax: int,
        kind: str = "gauss_legendre",
        n_beta: int | None = None,
        n_alpha: int | None = None,
    ) -> None:
        _check_lmax(lmax, "lmax", LMAX_SUPPORTED)
        if n_beta is None:
            n_beta = lmax + 1 if kind == "gauss_legendre" else 2 * lmax + 1
        if n_alpha is None:
            n_alpha = 2 * lmax + 1
        self.lmax, self.kind, self.n_beta, self.n_alpha = lmax, kind, n_beta, n_alpha
        self.xyz, self.angles, self.weights = s2_product_grid(n_beta, n_alpha, kind)
        y = spherical_harmonics(lmax, self.xyz)  # (G, M)
        self.to_grid = y
        self.from_grid = (y * self.weights[:, None]).T.contiguous() / (4 * math.pi)
        self._cache: dict[tuple[torch.dtype, torch.device], tuple[torch.Tensor, torch.Tensor]] = {}

    def __repr__(self) -> str:
        return f"S2Grid(lmax={self.lmax}, kind={self.kind!r}, {self.n_beta}x{self.n_alpha})"

    @property
    def size(self) -> int:
        return self.n_beta * self.n_alpha

    def matrices(
        self, dtype: torch.dtype, device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor]:
        key = (dtype, torch.device(device))
        if key not in self._cache:
            self._cache[key] = (self.to_grid.to(device, dtype), self.from_grid.to(device, dtype))
        return self._cache[key]

    def to_values(self, coeffs: torch.Tensor) -> torch.Tensor:
        """SH coefficients ``(..., M, c)`` -> grid values ``(..., G, c)``."""
        to_grid, _ = self.matrices(coeffs.dtype, coeffs.device)
        return _transform(to_grid, coeffs, "coeffs", lambda: f"lmax={self.lmax}")

    def to_coeffs(self, values: torch.Tensor) -> torch.Tensor:
        """Grid values ``(..., G, c)`` -> SH coefficients ``(..., M, c)`` (quadrature)."""
        _, from_grid = self.matrices(values.dtype, values.device)
        return _transform(from_grid, values, "values", self.__repr__)


def _transform(
    matrix: torch.Tensor, x: torch.Tensor, name: str, what: Callable[[], str]
) -> torch.Tensor:
    """``matrix @ x`` for ``x`` of shape ``(..., matrix.shape[1], c)``; ValueError naming ``name``
    and the grid (``what()``, built only for the message) otherwise."""
    if x.ndim < 2 or x.shape[-2] != matrix.shape[1]:
        raise ValueError(
            f"{name} must be (..., {matrix.shape[1]}, c) for {what()}, got {tuple(x.shape)}"
        )
    return torch.matmul(matrix, x)


class SO3Grid:
    """Product quadrature grid on SO(3) with the Wigner-D transform for degrees ``<= lmax``.

    ``(2 lmax + 1) x (lmax + 1) x (2 lmax + 1)`` ZYZ Euler angles (see ``so3_product_grid``);
    the round trip ``to_coeffs(to_values(F)) == F`` is exact for band-limited ``F``.
    Attributes (float64, CPU): ``rotations (G, 3, 3)``, ``weights (G,)`` (sum 1),
    ``to_grid (G, K)``, ``from_grid (K, G)``.
    """

    def __init__(self, lmax: int) -> None:
        _check_lmax(lmax, "lmax", LMAX_SUPPORTED)
        self.lmax = lmax
        self.rotations, self.euler, self.weights = so3_product_grid(lmax)
        d = wigner_D_flat(lmax, self.rotations)  # (G, K)
        dim = so3_degree_of_coeff(lmax).to(torch.float64) * 2 + 1  # (K,)
        self.to_grid = d
        self.from_grid = (d * self.weights[:, None]).T.contiguous() * dim[:, None]

    def __repr__(self) -> str:
        return f"SO3Grid(lmax={self.lmax}, size={self.size})"

    @property
    def size(self) -> int:
        return self.rotations.shape[0]

    def to_values(self, coeffs: torch.Tensor) -> torch.Tensor:
        """``(..., K, c)`` -> ``(..., G, c)``."""
        return torch.matmul(self.to_grid.to(coeffs), coeffs)

    def to_coeffs(self, values: torch.Tensor) -> torch.Tensor:
        """``(..., G, c)`` -> ``(..., K, c)``."""
        return torch.matmul(self.from_grid.to(values), values)
