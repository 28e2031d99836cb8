"""Real spherical harmonics and layout: e3nn 0.6 parity, normalization, bad input."""

import e3nn.o3 as o3
import pytest
import torch

from equimanip.reps import (
    SHLayout,
    degree_of_row,
    num_sh,
    order_of_row,
    sh_slice,
    spherical_harmonics,
)


@pytest.fixture
def f64_default():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


@pytest.mark.parametrize("normalize", [True, False])
def test_matches_e3nn(f64_default, normalize):
    x = torch.randn(300, 3, generator=torch.Generator().manual_seed(0)) * 1.7
    ours = spherical_harmonics(6, x, normalize=normalize)
    ref = o3.spherical_harmonics(list(range(7)), x, normalize=normalize, normalization="component")
    torch.testing.assert_close(ours, ref, atol=1e-12, rtol=1e-12)


def test_l1_is_xyz_and_component_norm():
    x = torch.nn.functional.normalize(torch.randn(50, 3, dtype=torch.float64), dim=-1)
    y = spherical_harmonics(4, x)
    torch.testing.assert_close(y[:, 1:4], 3**0.5 * x)
    torch.testing.assert_close(y[:, 0], torch.ones(50, dtype=torch.float64))
    for l in range(5):
        norm2 = y[:, sh_slice(l)].pow(2).sum(-1)
        torch.testing.assert_close(norm2, torch.full_like(norm2, 2 * l + 1))


def test_dtype_shape_and_zero_vector():
    x = torch.randn(2, 5, 3)
    y = spherical_harmonics(3, x)
    assert y.shape == (2, 5, 16) and y.dtype == torch.float32
    z = spherical_harmonics(2, torch.zeros(3, dtype=torch.float64))
    torch.testing.assert_close(z, torch.eye(9, dtype=torch.float64)[0])


def test_bad_input():
    with pytest.raises(ValueError, match="xyz"):
        spherical_harmonics(2, torch.zeros(4, 2))
    with pytest.raises(ValueError, match="lmax"):
        spherical_harmonics(7, torch.zeros(4, 3))
    with pytest.raises(ValueError, match="lmax"):
        spherical_harmonics(-1, torch.zeros(4, 3))


def test_layout():
    assert num_sh(3) == 16
    lay = SHLayout(3, 32)
    assert repr(lay) == "SH(lmax=3, c=32)" and lay.dim == 16
    assert degree_of_row(2).tolist() == [0, 1, 1, 1, 2, 2, 2, 2, 2]
    assert order_of_row(2).tolist() == [0, -1, 0, 1, -2, -1, 0, 1, 2]
    assert lay.slices[2] == slice(4, 9)
    with pytest.raises(ValueError, match="channels"):
        SHLayout(2, 0)


def test_gradient_matches_e3nn(f64_default):
    x = torch.randn(40, 3, generator=torch.Generator().manual_seed(1)).requires_grad_()
    w = torch.randn(49)
    (g_ours,) = torch.autograd.grad((spherical_harmonics(6, x) * w).sum(), x)
    ref = o3.spherical_harmonics(list(range(7)), x, normalize=True, normalization="component")
    (g_ref,) = torch.autograd.grad((ref * w).sum(), x)
    torch.testing.assert_close(g_ours, g_ref, atol=1e-10, rtol=1e-10)
