"""Real spherical harmonics in e3nn 0.6's basis, 'component' normalization.

Basis: e3nn 0.6's real basis. It is the standard real basis (orders ``m = -l..l``) whose polar
axis is ``y`` and whose azimuth is measured in the ``z -> x`` plane, i.e. the textbook
``(X, Y, Z)`` real harmonics without Condon-Shortley phase (all sectoral leading coefficients
positive) evaluated at ``(X, Y, Z) = (z, x, y)``; this matches e3nn 0.6 with every sign +1
(checked against e3nn in tests/reps/test_sh.py). The l = 1 rows are ``sqrt(3) * (x, y, z)``.

Normalization 'component': ``sum_m Y_lm(u)**2 = 2l + 1`` on unit vectors ``u``.

Evaluation: homogeneous harmonic polynomials of degree ``l``. Their monomial coefficients are
derived once per ``lmax`` (exactly, by running the Cartesian recursion of the associated Legendre
functions -- sectoral ``(X + iY)**m`` and the three-term recursion in ``l`` -- on symbolic
polynomials); a call computes the monomials ``x^a y^b z^c`` (one multiplication each) and one
matmul with the ``(P, M)`` coefficient matrix. ``normalize=False`` gives the same polynomials as
e3nn for vectors of any length.
"""

from __future__ import annotations

import functools
import math

import torch

from ._cache import tensor_cache
from ._layout import LMAX_SUPPORTED, _check_lmax


@functools.cache
def _norms(lmax: int) -> tuple[tuple[float, ...], ...]:
    """Per degree l, the component-normalization factor of each order m."""
    out = []
    for l in range(lmax + 1):
        row = []
        for m in range(-l, l + 1):
            a = abs(m)
            k = math.sqrt((2 * l + 1) * math.factorial(l - a) / math.factorial(l + a))
            if m != 0:
                k *= math.sqrt(2.0)
            row.append(k)
        out.append(tuple(row))
    return tuple(out)


Mono = tuple[int, int, int]
Poly = dict[Mono, float]


def _padd(p: Poly, q: Poly, a: float = 1.0, b: float = 1.0) -> Poly:
    out = {k: a * v for k, v in p.items()}
    for k, v in q.items():
        out[k] = out.get(k, 0.0) + b * v
    return out


def _pmul(p: Poly, q: Poly) -> Poly:
    out: Poly = {}
    for (a1, b1, c1), v1 in p.items():
        for (a2, b2, c2), v2 in q.items():
            k = (a1 + a2, b1 + b2, c1 + c2)
            out[k] = out.get(k, 0.0) + v1 * v2
    return out


def monomials(lmax: int) -> list[Mono]:
    """Exponents ``(a, b, c)`` of ``x^a y^b z^c``, degree-major, ``P = sum_l (l+1)(l+2)/2``."""
    return [
        (a, b, l - a - b)
        for l in range(lmax + 1)
        for a in range(l, -1, -1)
        for b in range(l - a, -1, -1)
    ]


@tensor_cache()
def _coefficients(lmax: int) -> torch.Tensor:
    """``(P, M)`` float64: ``Y(x) = monomials(x) @ C`` (exact symbolic derivation)."""
    one: Poly = {(0, 0, 0): 1.0}
    x_t: Poly = {(0, 0, 1): 1.0}  # textbook X = z
    y_t: Poly = {(1, 0, 0): 1.0}  # textbook Y = x
    z_t: Poly = {(0, 1, 0): 1.0}  # textbook Z = y (polar axis)
    r2: Poly = {(2, 0, 0): 1.0, (0, 2, 0): 1.0, (0, 0, 2): 1.0}
    cos_m, sin_m = [one], [{}]
    for _ in range(1, lmax + 1):
        c, s = cos_m[-1], sin_m[-1]
        cos_m.append(_padd(_pmul(x_t, c), _pmul(y_t, s), 1.0, -1.0))
        sin_m.append(_padd(_pmul(x_t, s), _pmul(y_t, c)))
    pi: dict[tuple[int, int], Poly] = {}
    dfact = 1.0
    for m in range(lmax + 1):
        if m > 0:
            dfact *= 2 * m - 1
        pi[m, m] = {(0, 0, 0): dfact}
        if m + 1 <= lmax:
            pi[m + 1, m] = _padd(z_t, {}, (2 * m + 1) * dfact)
        for l in range(m + 2, lmax + 1):
            pi[l, m] = _padd(
                _pmul(z_t, pi[l - 1, m]),
                _pmul(r2, pi[l - 2, m]),
                (2 * l - 1) / (l - m),
                -(l + m - 1) / (l - m),
            )
    index = {mono: i for i, mono in enumerate(monomials(lmax))}
    coeffs = torch.zeros(len(index), (lmax + 1) ** 2, dtype=torch.float64)
    norms = _norms(lmax)
    for l in range(lmax + 1):
        for m in range(-l, l + 1):
            a = abs(m)
            ang = one if m == 0 else (cos_m[a] if m > 0 else sin_m[a])
            for mono, v in _pmul(pi[l, a], ang).items():
                coeffs[index[mono], l * l + l + m] += v * norms[l][m + l]
    return coeffs


_COEFF_CACHE: dict[tuple[int, torch.dtype, torch.device], torch.Tensor] = {}


def _coefficients_on(lmax: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    key = (lmax, dtype, device)
    c = _COEFF_CACHE.get(key)
    if c is None:
        with torch.inference_mode(False):  # a normal tensor: it is cached (see tensor_cache)
            c = _COEFF_CACHE[key] = _coefficients(lmax).to(device, dtype)
    return c


def _monomial_columns(
    lmax: int, x: torch.Tensor, y: torch.Tensor, z: torch.Tensor
) -> list[torch.Tensor]:
    """The ``P`` monomials at coordinates ``x, y, z`` (same shapes), in ``monomials`` order."""
    cache: dict[Mono, torch.Tensor] = {(0, 0, 0): torch.ones_like(x)}
    cols = [cache[0, 0, 0]]
    for a, b, c in monomials(lmax)[1:]:
        if a > 0:
            t = cache[a - 1, b, c] * x
        elif b > 0:
            t = cache[a, b - 1, c] * y
        else:
            t = cache[a, b, c - 1] * z
        cache[a, b, c] = t
        cols.append(t)
    return cols


def spherical_harmonics(lmax: int, xyz: torch.Tensor, normalize: bool = True) -> torch.Tensor:
    """Real spherical harmonics of degrees ``0..lmax`` (e3nn 0.6 basis, 'component' norm).

    Args:
        lmax: maximal degree, ``0 <= lmax <= 6``.
        xyz: ``(..., 3)`` vectors (any frame; the harmonics rotate with the frame).
        normalize: project ``xyz`` to the unit sphere first (zero vectors give ``Y_0 = 1`` and
            zeros elsewhere, as e3nn). With ``False`` the homogeneous polynomials are evaluated
            as they are.

    Returns:
        ``(..., (lmax + 1) ** 2)`` degree-major, same dtype/device as ``xyz``.
    """
    _check_lmax(lmax, "lmax", LMAX_SUPPORTED)
    if not isinstance(xyz, torch.Tensor) or xyz.ndim < 1 or xyz.shape[-1] != 3:
        shape = tuple(xyz.shape) if isinstance(xyz, torch.Tensor) else type(xyz).__name__
        raise ValueError(f"xyz must be a (..., 3) tensor, got shape {shape}")
    if normalize:
        xyz = torch.nn.functional.normalize(xyz, dim=-1)
    cols = _monomial_columns(lmax, *xyz.unbind(-1))
    return torch.matmul(torch.stack(cols, dim=-1), _coefficients_on(lmax, xyz.dtype, xyz.device))
