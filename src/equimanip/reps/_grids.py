"""Sample grids on S2 and SO(3): HEALPix, Gauss-Legendre and equiangular product grids.

Angles (everywhere in this module): ZYZ Euler angles ``(alpha, beta, gamma)``,
``R = Rz(alpha) @ Ry(beta) @ Rz(gamma)``; a direction ``(beta, alpha)`` is the unit vector
``(sin b cos a, sin b sin a, cos b) = R e_z`` (polar angle ``beta`` from ``+z``, azimuth
``alpha`` from ``+x`` towards ``+y``). Frames: whatever frame the rotations act in (world).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ._cache import tensor_cache

LEVEL_MAX = 5


def euler_zyz_to_matrix(
    alpha: torch.Tensor, beta: torch.Tensor, gamma: torch.Tensor
) -> torch.Tensor:
    """``(...)`` ZYZ Euler angles -> ``(..., 3, 3)`` rotation ``Rz(alpha) Ry(beta) Rz(gamma)``."""
    alpha, beta, gamma = torch.broadcast_tensors(alpha, beta, gamma)
    ca, sa = torch.cos(alpha), torch.sin(alpha)
    cb, sb = torch.cos(beta), torch.sin(beta)
    cg, sg = torch.cos(gamma), torch.sin(gamma)
    rows = [
        ca * cb * cg - sa * sg, -ca * cb * sg - sa * cg, ca * sb,
        sa * cb * cg + ca * sg, -sa * cb * sg + ca * cg, sa * sb,
        -sb * cg, sb * sg, cb,
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*alpha.shape, 3, 3)


def s2_direction(beta: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """``(...)`` polar ``beta`` and azimuth ``alpha`` -> ``(..., 3)`` unit vectors."""
    sb = torch.sin(beta)
    return torch.stack([sb * torch.cos(alpha), sb * torch.sin(alpha), torch.cos(beta)], dim=-1)


# ---------------------------------------------------------------- HEALPix


def healpix_s2_grid(
    nside: int, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor]:
    """HEALPix pixel centres in RING order (Gorski et al. 2005), ``12 * nside**2`` of them.

    Returns ``(beta, alpha)``, each ``(12 nside^2,)``. Rings ``i = 1 .. 4 nside - 1`` from north to
    south; north cap rings (``i < nside``) hold ``4 i`` pixels at ``z = 1 - i^2 / (3 nside^2)``,
    ``phi = (j - 1/2) pi / (2 i)``; equatorial rings hold ``4 nside`` pixels at
    ``z = 4/3 - 2 i / (3 nside)``, ``phi = (j - s/2) pi / (2 nside)``,
    ``s = (i - nside + 1) mod 2``;
    the south cap mirrors the north. All pixels have equal area.
    """
    if isinstance(nside, bool) or not isinstance(nside, int) or nside < 1:
        raise ValueError(f"nside must be a positive int, got {nside=!r}")
    zs, phis = [], []
    for i in range(1, 4 * nside):
        if i < nside or i > 3 * nside:
            ii = i if i < nside else 4 * nside - i
            j = np.arange(1, 4 * ii + 1)
            z = 1.0 - ii * ii / (3.0 * nside * nside)
            z = z if i < nside else -z
            phi = (j - 0.5) * math.pi / (2 * ii)
        else:
            j = np.arange(1, 4 * nside + 1)
            s = (i - nside + 1) % 2
            z = 4.0 / 3.0 - 2.0 * i / (3.0 * nside)
            phi = (j - s / 2.0) * math.pi / (2 * nside)
        zs.append(np.full(j.shape, z))
        phis.append(phi)
    z = torch.from_numpy(np.concatenate(zs))
    phi = torch.from_numpy(np.concatenate(phis))
    return torch.arccos(z.clamp(-1.0, 1.0)).to(dtype), phi.to(dtype)


def healpix_so3_grid_size(level: int) -> int:
    """``72 * 8**level`` rotations (nside ``2**level``; 36,864 at level 3)."""
    _check_level(level)
    return 72 * 8**level


def _check_level(level: int) -> None:
    if isinstance(level, bool) or not isinstance(level, int) or not 0 <= level <= LEVEL_MAX:
        raise ValueError(f"level must be an int in [0, {LEVEL_MAX}], got {level=!r}")


@tensor_cache(maxsize=4)
def _healpix_so3_f64(level: int) -> tuple[torch.Tensor, torch.Tensor]:
    nside = 2**level
    beta, alpha = healpix_s2_grid(nside)
    n_gamma = 6 * nside
    gamma = torch.arange(n_gamma, dtype=torch.float64) * (2 * math.pi / n_gamma)
    euler = torch.stack(
        [
            alpha[:, None].expand(-1, n_gamma),
            beta[:, None].expand(-1, n_gamma),
            gamma[None, :].expand(alpha.shape[0], -1),
        ],
        dim=-1,
    ).reshape(-1, 3)
    return euler_zyz_to_matrix(euler[:, 0], euler[:, 1], euler[:, 2]), euler


def healpix_so3_grid(
    level: int, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor]:
    """HEALPix SO(3) grid (Yershova et al. 2010 style): ``72 * 8**level`` rotations.

    S2 part: ``12 * 4**level`` HEALPix pixel centres (nside ``2**level``, RING order) give
    ``(alpha, beta)``; in-plane part: ``6 * 2**level`` angles ``gamma = 2 pi j / (6 nside)``.
    Index ``= pixel * (6 nside) + j`` (pixel-major).

    Returns:
        rotations ``(r, 3, 3)`` = ``Rz(alpha) Ry(beta) Rz(gamma)`` and euler ``(r, 3)`` =
        ``(alpha, beta, gamma)``, in ``dtype`` (computed in float64).
    """
    _check_level(level)
    rot, euler = _healpix_so3_f64(level)
    return rot.to(dtype), euler.to(dtype)


# ---------------------------------------------------------------- S2 / SO(3) product grids


def gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` Gauss-Legendre nodes ``z`` in (-1, 1) (descending) and weights (sum 2)."""
    z, w = np.polynomial.legendre.leggauss(n)
    return z[::-1].copy(), w[::-1].copy()


def fejer_first(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Fejer's first rule: nodes ``z_j = cos(pi (j + 1/2) / n)``, weights exact to degree n-1."""
    beta = math.pi * (np.arange(n) + 0.5) / n
    k = np.arange(1, n // 2 + 1)
    w = (2.0 / n) * (
        1.0 - 2.0 * (np.cos(2.0 * np.outer(beta, k)) / (4.0 * k * k - 1.0)).sum(axis=1)
    )
    return np.cos(beta), w


def s2_product_grid(
    n_beta: int, n_alpha: int, kind: str = "gauss_legendre", dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Product grid on S2: ``n_beta`` polar nodes x ``n_alpha`` equispaced azimuths.

    kind: ``"gauss_legendre"`` (nodes in ``cos beta``; integrates spherical polynomials of degree
    ``<= min(2 n_beta - 1, n_alpha - 1)`` exactly) or ``"equiangular"`` (``beta_j = pi (j+1/2) /
    n_beta``, Fejer weights; exact to degree ``<= min(n_beta - 1, n_alpha - 1)``).

    Returns ``xyz (G, 3)``, ``(beta, alpha) (G, 2)`` and weights ``(G,)`` summing to ``4 pi``;
    ``G = n_beta * n_alpha``, beta-major.
    """
    for name, v in (("n_beta", n_beta), ("n_alpha", n_alpha)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {name}={v!r}")
    if kind == "gauss_legendre":
        z, wz = gauss_legendre(n_beta)
    elif kind == "equiangular":
        z, wz = fejer_first(n_beta)
    else:
        raise ValueError(f"kind must be 'gauss_legendre' or 'equiangular', got {kind=!r}")
    beta = torch.from_numpy(np.arccos(np.clip(z, -1.0, 1.0)))
    alpha = torch.arange(n_alpha, dtype=torch.float64) * (2 * math.pi / n_alpha)
    b, a = torch.meshgrid(beta, alpha, indexing="ij")
    w = torch.from_numpy(wz)[:, None].expand(-1, n_alpha) * (2 * math.pi / n_alpha)
    angles = torch.stack([b, a], dim=-1).reshape(-1, 2)
    xyz = s2_direction(angles[:, 0], angles[:, 1])
    return xyz.to(dtype), angles.to(dtype), w.reshape(-1).to(dtype)


def so3_product_grid(
    lmax: int, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Product quadrature grid on SO(3), exact for products of Wigner-D entries of degree <= lmax.

    ``alpha, gamma``: ``2 lmax + 1`` equispaced angles each; ``beta``: ``lmax + 1``
    Gauss-Legendre nodes in ``cos beta``. Returns rotations ``(G, 3, 3)``, euler ``(G, 3)`` and
    weights ``(G,)`` of the normalized Haar measure (sum 1).
    """
    n_ag = 2 * lmax + 1
    z, wz = gauss_legendre(lmax + 1)
    beta = torch.from_numpy(np.arccos(z))
    ang = torch.arange(n_ag, dtype=torch.float64) * (2 * math.pi / n_ag)
    a, b, g = torch.meshgrid(ang, beta, ang, indexing="ij")
    w = torch.from_numpy(wz)[None, :, None].expand(n_ag, -1, n_ag) / (2.0 * n_ag * n_ag)
    euler = torch.stack([a, b, g], dim=-1).reshape(-1, 3)
    rot = euler_zyz_to_matrix(euler[:, 0], euler[:, 1], euler[:, 2])
    return rot.to(dtype), euler.to(dtype), w.reshape(-1).to(dtype)


def nearest_rotation_index(rotations: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Index of the closest grid rotation (geodesic angle) for each rotation.

    rotations ``(..., 3, 3)``, grid ``(r, 3, 3)`` (e.g. ``healpix_so3_grid(k)[0]``), same frame;
    returns ``(...)`` long. Uses ``trace(R^T G) = 1 + 2 cos(angle)``: one ``(..., 9) @ (9, r)``
    matmul.
    """
    if rotations.ndim < 2 or rotations.shape[-2:] != (3, 3):
        raise ValueError(f"rotations must be (..., 3, 3), got {tuple(rotations.shape)}")
    if grid.ndim != 3 or grid.shape[-2:] != (3, 3):
        raise ValueError(f"grid must be (r, 3, 3), got {tuple(grid.shape)}")
    traces = torch.matmul(rotations.flatten(-2), grid.to(rotations).flatten(-2).T)  # (..., r)
    return traces.argmax(dim=-1)
