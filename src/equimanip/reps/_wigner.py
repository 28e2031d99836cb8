"""Wigner-D matrices of the real SH basis: ``Y(R x) = D(R) Y(x)``.

Method: for each degree ``l`` the harmonics at ``N = (lmax+1)**2`` fixed points ``x_k`` (a
Fibonacci lattice, condition number <= 3.5 for every ``l <= 6``) form a ``(2l+1, N)`` matrix
``A_l`` of full row rank. Since ``Y_l(R x_k) = D_l(R) Y_l(x_k)`` for all ``k``,
``D_l(R) = Y_l(R X) A_l^+`` with the pseudo-inverse ``A_l^+`` computed once (float64) and cached.
``Y_l`` is linear in the degree-l monomials ``mono_p`` (``Y_l = mono @ C_l``), so
``D_l(R)[a, b] = sum_kp mono_p(R x_k) C_l[p, a] A_l^+[k, b]``: a call computes the monomials at
the ``N`` rotated points and one ``(..., P_l N) @ (P_l N, (2l+1)^2)`` matmul per degree with a
precomputed kernel.
``D_0 = 1`` and ``D_1 = R`` exactly (the l = 1 rows are ``(x, y, z)``).

D is a polynomial of degree ``l`` in the entries of ``R``: it is smooth (autograd works) and for
a non-orthogonal ``R`` it is still defined (but is then not a representation).
"""

from __future__ import annotations

import math

import torch

from ._cache import tensor_cache
from ._layout import LMAX_SUPPORTED, _check_lmax
from ._sh import _coefficients, _monomial_columns, spherical_harmonics


def fibonacci_sphere(n: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """``(n, 3)`` unit vectors of the Fibonacci (golden-angle) lattice on S2."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n=}")
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = i * (math.pi * (3.0 - math.sqrt(5.0)))
    r = torch.sqrt(torch.clamp(1.0 - z * z, min=0.0))
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1).to(dtype)


@tensor_cache()
def _fit_plan(lmax: int) -> tuple[torch.Tensor, tuple[torch.Tensor | None, ...]]:
    """Fixed points ``(3, N)`` and per-degree kernels ``(P_l N, (2l+1)^2)`` (None for l < 2),
    float64 CPU."""
    n = max((lmax + 1) ** 2, 4)
    pts = fibonacci_sphere(n)
    y = spherical_harmonics(lmax, pts, normalize=False)  # (N, M)
    coeffs = _coefficients(lmax)  # (P, M)
    kernels: list[torch.Tensor | None] = [None, None]
    for l in range(2, lmax + 1):
        pinv = torch.linalg.pinv(y[:, l * l : (l + 1) ** 2].T)  # (N, 2l+1)
        off, p_l = l * (l + 1) * (l + 2) // 6, (l + 1) * (l + 2) // 2
        c_l = coeffs[off : off + p_l, l * l : (l + 1) ** 2]  # (P_l, 2l+1)
        kernels.append(torch.einsum("pa,kb->pkab", c_l, pinv).reshape(p_l * n, -1).contiguous())
    return pts.T.contiguous(), tuple(kernels)


_DEVICE_CACHE: dict[tuple[int, torch.dtype, torch.device], tuple] = {}


def _plan_on(lmax: int, dtype: torch.dtype, device: torch.device) -> tuple:
    key = (lmax, dtype, device)
    plan = _DEVICE_CACHE.get(key)
    if plan is None:
        with torch.inference_mode(False):  # normal tensors: they are cached (see tensor_cache)
            pts, kernels = _fit_plan(lmax)
            plan = (
                pts.to(device, dtype),
                tuple(None if k is None else k.to(device, dtype) for k in kernels),
            )
        _DEVICE_CACHE[key] = plan
    return plan


def _check_rotation_input(R: torch.Tensor) -> None:
    if not isinstance(R, torch.Tensor) or R.ndim < 2 or R.shape[-2:] != (3, 3):
        shape = tuple(R.shape) if isinstance(R, torch.Tensor) else type(R).__name__
        raise ValueError(f"R must be a (..., 3, 3) rotation-matrix tensor, got shape {shape}")
    if not R.is_floating_point():
        raise ValueError(f"R must be a floating-point tensor, got dtype {R.dtype}")


def _blocks(lmax: int, R: torch.Tensor, lmin: int = 0) -> list[torch.Tensor]:
    """Per-degree blocks ``D_l(R)``, ``l = lmin..lmax``, each ``(..., 2l+1, 2l+1)``."""
    blocks: list[torch.Tensor] = []
    if lmin <= 0:
        blocks.append(torch.ones(*R.shape[:-2], 1, 1, dtype=R.dtype, device=R.device))
    if lmin <= 1 <= lmax:
        blocks.append(R)
    if lmax >= 2:
        pts, kernels = _plan_on(lmax, R.dtype, R.device)
        rp = torch.matmul(R, pts).movedim(-2, 0).contiguous()  # (3, ..., N): columns R x_k
        cols = _monomial_columns(lmax, rp[0], rp[1], rp[2])  # P x (..., N)
        for l in range(max(2, lmin), lmax + 1):
            off, p_l = l * (l + 1) * (l + 2) // 6, (l + 1) * (l + 2) // 2
            mono = torch.stack(cols[off : off + p_l], dim=-2).flatten(-2)  # (..., P_l N)
            blocks.append(torch.matmul(mono, kernels[l]).unflatten(-1, (2 * l + 1, 2 * l + 1)))
    return blocks


def wigner_D_l(l: int, R: torch.Tensor) -> torch.Tensor:
    """Wigner-D block of degree ``l``: ``(..., 3, 3) -> (..., 2l+1, 2l+1)``.

    ``spherical_harmonics(l, R @ x)[l-block] == wigner_D_l(l, R) @ spherical_harmonics(l, x)``.
    Dtype and device follow ``R``.
    """
    _check_lmax(l, "l", LMAX_SUPPORTED)
    _check_rotation_input(R)
    return _blocks(l, R, lmin=l)[0]


def wigner_D(lmax: int, R: torch.Tensor) -> torch.Tensor:
    """Block-diagonal Wigner-D up to ``lmax``: ``(..., 3, 3) -> (..., M, M)``, ``M=(lmax+1)**2``.

    ``spherical_harmonics(lmax, R @ x) == wigner_D(lmax, R) @ spherical_harmonics(lmax, x)``;
    an SH feature ``f`` of shape ``(..., M, c)`` rotates as ``D @ f``. Equals e3nn 0.6's
    ``Irreps('0e+1o+2e+...').D_from_matrix(R)``. Dtype and device follow ``R``.
    """
    _check_lmax(lmax, "lmax", LMAX_SUPPORTED)
    _check_rotation_input(R)
    m = (lmax + 1) ** 2
    out = R.new_zeros(*R.shape[:-2], m, m)
    for l, block in enumerate(_blocks(lmax, R)):
        out[..., l * l : (l + 1) ** 2, l * l : (l + 1) ** 2] = block
    return out


def wigner_D_blocks(lmax: int, R: torch.Tensor) -> list[torch.Tensor]:
    """Per-degree blocks ``[D_0, ..., D_lmax]``, each ``(..., 2l+1, 2l+1)`` (no dense zeros)."""
    _check_lmax(lmax, "lmax", LMAX_SUPPORTED)
    _check_rotation_input(R)
    return _blocks(lmax, R)
