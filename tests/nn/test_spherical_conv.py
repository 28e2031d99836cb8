"""SphericalConv S2 -> SO(3): coefficient equivariance, exact evaluation f'(R) = f(Q^-1 R),
HEALPix grid evaluation, agreement with the integral definition, bad input."""

import math

import pytest
import torch

from equimanip.geometry import random_rotation_matrix
from equimanip.nn import SphericalConv
from equimanip.reps import S2Grid, spherical_harmonics, wigner_D_blocks
from equimanip.testing import SH, Custom, Invariant, Rotation, assert_equivariant

LMAX = 2


def _rotate_so3_coeffs(g, coeffs):
    """F^l -> D^l(R) F^l on the flat (..., K, c) layout."""
    out, i = [], 0
    for l, d in enumerate(wigner_D_blocks(LMAX, g.rotation.to(coeffs.dtype))):
        n = 2 * l + 1
        blk = coeffs[..., i : i + n * n, :].unflatten(-2, (n, n))
        out.append(torch.einsum("ij,...jkc->...ikc", d, blk).flatten(-3, -2))
        i += n * n
    return torch.cat(out, dim=-2)


def test_forward_coefficients_equivariant():
    conv = SphericalConv(LMAX, 3, 4, grid_level=0)
    x = torch.randn(5, 9, 3, dtype=torch.float64)
    assert_equivariant(conv, (x,), SH(LMAX), Custom(_rotate_so3_coeffs), group="so3", tol="exact")


def test_evaluate_exact_at_any_rotation():
    # f'(x) = f(Q^-1 x) gives g'(R) = g(Q^-1 R): g'(Q R) == g(R), an invariant
    conv = SphericalConv(LMAX, 3, 4, grid_level=0)
    x = torch.randn(2, 9, 3, dtype=torch.float64)
    rots = random_rotation_matrix(6, dtype=torch.float64)

    def fn(x, rots):
        return conv.to(x.dtype).evaluate(conv.to(x.dtype)(x), rots)

    assert_equivariant(fn, (x, rots), (SH(LMAX), Rotation()), Invariant(), group="so3", tol="exact")


def test_matches_integral_definition():
    # g_o(R) = (1/4pi) \int sum_i psi_io(R^-1 x) f_i(x) dx, by exact S2 quadrature
    conv = SphericalConv(LMAX, 2, 3, grid_level=0).double()
    f = torch.randn(9, 2, dtype=torch.float64)
    rots = random_rotation_matrix(4, dtype=torch.float64)
    grid = S2Grid(2 * LMAX)
    ref = []
    for r in rots:
        y_rot = spherical_harmonics(LMAX, grid.xyz @ r)  # Y(R^-1 x), rows x^T R = (R^T x)^T
        psi = torch.einsum("gn,nio->gio", y_rot, conv.weight.detach())  # (G, i, o)
        fx = grid.to_grid[:, :9] @ f  # (G, i)
        ref.append(torch.einsum("g,gio,gi->o", grid.weights, psi, fx) / (4 * math.pi))
    out = conv.evaluate(conv(f), rots)
    torch.testing.assert_close(out, torch.stack(ref), atol=1e-12, rtol=0)


def test_grid_evaluation_matches_evaluate():
    conv = SphericalConv(LMAX, 3, 2, grid_level=1)
    coeffs = conv(torch.randn(2, 9, 3))
    vals = conv.evaluate_grid(coeffs)
    assert vals.shape == (2, 576, 2)
    ref = conv.evaluate(coeffs, conv.grid_rotations.float())
    torch.testing.assert_close(vals, ref, atol=1e-5, rtol=1e-5)


def test_bad_input():
    conv = SphericalConv(LMAX, 3, 2, grid_level=0)
    with pytest.raises(ValueError, match="x must have shape"):
        conv(torch.randn(16, 3))
    with pytest.raises(ValueError, match="coeffs"):
        conv.evaluate_grid(torch.randn(2, 10, 2))
    with pytest.raises(ValueError, match="rotations"):
        conv.evaluate(conv(torch.randn(9, 3)), torch.randn(4, 3))
