"""Wigner-D: e3nn 0.6 parity, Y(Rx) = D(R) Y(x), homomorphism, dtype, speed sanity."""

import e3nn.o3 as o3
import pytest
import torch

from equimanip.geometry import random_rotation_matrix
from equimanip.reps import spherical_harmonics, wigner_D, wigner_D_blocks, wigner_D_l


def _rot(n, dtype=torch.float64, seed=0):
    return random_rotation_matrix(n, dtype=dtype, generator=torch.Generator().manual_seed(seed))


def test_matches_e3nn_D_from_matrix():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        R = _rot(50)
        irreps = o3.Irreps("+".join(f"1x{l}{'eo'[l % 2]}" for l in range(7)))
        ref = irreps.D_from_matrix(R)
    finally:
        torch.set_default_dtype(old)
    torch.testing.assert_close(wigner_D(6, R), ref, atol=1e-12, rtol=0)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
def test_sh_equivariance(dtype, tol):
    R = _rot(64, dtype)
    x = torch.randn(64, 3, dtype=dtype)
    lhs = spherical_harmonics(6, (R @ x[..., None])[..., 0])
    rhs = (wigner_D(6, R) @ spherical_harmonics(6, x)[..., None])[..., 0]
    torch.testing.assert_close(lhs, rhs, atol=tol, rtol=0)
    assert wigner_D(6, R).dtype == dtype


def test_l1_is_R_homomorphism_orthogonality():
    R1, R2 = _rot(20, seed=1), _rot(20, seed=2)
    D = wigner_D(4, R1)
    torch.testing.assert_close(D[:, 1:4, 1:4], R1, atol=1e-14, rtol=0)
    torch.testing.assert_close(wigner_D(4, R1 @ R2), D @ wigner_D(4, R2), atol=1e-12, rtol=0)
    eye = torch.eye(25, dtype=torch.float64).expand(20, 25, 25)
    torch.testing.assert_close(D @ D.transpose(-1, -2), eye, atol=1e-12, rtol=0)


def test_blocks_and_single_degree():
    R = _rot(7).reshape(7, 3, 3)
    blocks = wigner_D_blocks(3, R)
    D = wigner_D(3, R)
    for l, b in enumerate(blocks):
        sl = slice(l * l, (l + 1) ** 2)
        torch.testing.assert_close(b, D[:, sl, sl])
        torch.testing.assert_close(wigner_D_l(l, R), b, atol=1e-13, rtol=0)
    # exact zeros off the diagonal blocks
    assert D[:, 0, 1:].abs().max() == 0 and D[:, 4:9, 9:].abs().max() == 0


def test_bad_input():
    with pytest.raises(ValueError, match="R"):
        wigner_D(2, torch.zeros(4, 3))
    with pytest.raises(ValueError, match="lmax"):
        wigner_D(9, torch.eye(3))
    with pytest.raises(ValueError, match="R"):
        wigner_D(2, torch.eye(3, dtype=torch.long))
