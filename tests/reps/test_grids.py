"""HEALPix SO(3) grid, S2/SO(3) product grids, and Fourier round trips."""

import math

import pytest
import torch

from equimanip.geometry import matrix_to_quaternion, random_rotation_matrix
from equimanip.reps import (
    S2Grid,
    SO3Grid,
    euler_zyz_to_matrix,
    healpix_s2_grid,
    healpix_so3_grid,
    healpix_so3_grid_size,
    s2_direction,
    s2_product_grid,
    so3_evaluate,
    so3_num_coeffs,
    spherical_harmonics,
)


@pytest.mark.parametrize("level", [0, 1, 2, 3])
def test_healpix_sizes_and_rotations(level):
    rot, euler = healpix_so3_grid(level)
    n = 72 * 8**level
    assert rot.shape == (n, 3, 3) and euler.shape == (n, 3) and healpix_so3_grid_size(level) == n
    torch.testing.assert_close(
        rot @ rot.transpose(-1, -2), torch.eye(3, dtype=rot.dtype).expand(n, 3, 3)
    )
    torch.testing.assert_close(torch.linalg.det(rot), torch.ones(n, dtype=rot.dtype))
    torch.testing.assert_close(rot, euler_zyz_to_matrix(*euler.unbind(-1)))
    assert healpix_so3_grid_size(5) == 2_359_296 and healpix_so3_grid(3)[0].shape[0] == 36_864


def test_healpix_s2_equal_area_and_unique():
    for nside in (1, 2, 4, 8):
        beta, alpha = healpix_s2_grid(nside)
        assert beta.shape == (12 * nside**2,)
        xyz = s2_direction(beta, alpha)
        # symmetric rings: the centres average to the origin; z^2 averages to ~1/3 (equal area)
        torch.testing.assert_close(xyz.mean(0), torch.zeros(3, dtype=xyz.dtype), atol=1e-12, rtol=0)
        assert abs(float(xyz[:, 2].pow(2).mean()) - 1 / 3) < 0.05 / nside
        d = torch.cdist(xyz, xyz) + 10 * torch.eye(xyz.shape[0], dtype=xyz.dtype)
        assert d.min() > 0.5 / nside


@pytest.mark.parametrize("level", [0, 1, 2])
def test_healpix_so3_unique_and_covering(level):
    rot, _ = healpix_so3_grid(level)
    q = matrix_to_quaternion(rot)
    dots = (q @ q.T).abs() - 2 * torch.eye(q.shape[0], dtype=q.dtype)
    # no two rotations coincide: max |<q, q'>| < 1 (half-angle cos)
    min_sep = 2 * torch.arccos(dots.max().clamp(max=1.0))
    assert min_sep > 0.1 / 2**level, float(min_sep)
    # covering: every random rotation is within a bounded angle of the grid
    qr = matrix_to_quaternion(random_rotation_matrix(500, dtype=torch.float64))
    cover = 2 * torch.arccos((qr @ q.T).abs().max(-1).values.clamp(max=1.0)).max()
    assert cover < 1.6 / 2**level, float(cover)


def test_healpix_bad_level():
    with pytest.raises(ValueError, match="level"):
        healpix_so3_grid(6)


@pytest.mark.parametrize("kind", ["gauss_legendre", "equiangular"])
def test_s2_quadrature_and_round_trip(kind):
    lmax = 6
    grid = S2Grid(lmax, kind=kind)
    torch.testing.assert_close(grid.weights.sum(), torch.tensor(4 * math.pi, dtype=torch.float64))
    # orthonormality of the component harmonics under the quadrature
    y = grid.to_grid
    gram = (y * grid.weights[:, None]).T @ y / (4 * math.pi)
    torch.testing.assert_close(gram, torch.eye(49, dtype=torch.float64), atol=1e-12, rtol=0)
    coeffs = torch.randn(2, 49, 5, dtype=torch.float64)
    back = grid.to_coeffs(grid.to_values(coeffs))
    torch.testing.assert_close(back, coeffs, atol=1e-12, rtol=0)


def test_s2_grid_matches_sh_and_bad_input():
    xyz, ang, w = s2_product_grid(4, 7)
    assert xyz.shape == (28, 3) and ang.shape == (28, 2) and w.shape == (28,)
    grid = S2Grid(2)
    f = torch.randn(9, 3, dtype=torch.float64)
    torch.testing.assert_close(grid.to_values(f), spherical_harmonics(2, grid.xyz) @ f)
    with pytest.raises(ValueError, match="coeffs"):
        grid.to_values(torch.randn(16, 3))
    with pytest.raises(ValueError, match="kind"):
        S2Grid(2, kind="bogus")


def test_so3_fourier_round_trip_and_evaluate():
    lmax = 3
    grid = SO3Grid(lmax)
    torch.testing.assert_close(grid.weights.sum(), torch.tensor(1.0, dtype=torch.float64))
    k = so3_num_coeffs(lmax)
    assert k == 1 + 9 + 25 + 49
    coeffs = torch.randn(2, k, 4, dtype=torch.float64)
    vals = grid.to_values(coeffs)
    torch.testing.assert_close(grid.to_coeffs(vals), coeffs, atol=1e-11, rtol=0)
    torch.testing.assert_close(so3_evaluate(coeffs, lmax, grid.rotations), vals, atol=1e-12, rtol=0)
    # left translation: F^l -> D^l(Q) F^l gives f'(R) = f(Q^-1 R) at any rotations
    q = random_rotation_matrix(dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    r = random_rotation_matrix(10, dtype=torch.float64)
    from equimanip.reps import wigner_D_blocks

    blocks, i = [], 0
    for l, d in enumerate(wigner_D_blocks(lmax, q)):
        n = 2 * l + 1
        f = coeffs[:, i : i + n * n].reshape(2, n, n, 4)
        blocks.append(torch.einsum("ij,bjkc->bikc", d, f).reshape(2, n * n, 4))
        i += n * n
    rotated = torch.cat(blocks, dim=1)
    torch.testing.assert_close(
        so3_evaluate(rotated, lmax, r), so3_evaluate(coeffs, lmax, q.T @ r), atol=1e-12, rtol=0
    )


def test_nearest_rotation_index():
    from equimanip.geometry import geodesic_angle
    from equimanip.reps import nearest_rotation_index

    grid, _ = healpix_so3_grid(1)
    idx = torch.tensor([0, 17, 575])
    torch.testing.assert_close(nearest_rotation_index(grid[idx], grid), idx)
    r = random_rotation_matrix(50, dtype=torch.float64)
    near = nearest_rotation_index(r, grid)
    ang = geodesic_angle(r[:, None], grid[None])  # (50, r)
    torch.testing.assert_close(ang[torch.arange(50), near], ang.min(-1).values)
