"""NormGate (exact), S2Activation / SeparableS2Activation (grid tolerance at default resolution)."""

import pytest
import torch

from equimanip.nn import (
    NormGate,
    S2Activation,
    SeparableS2Activation,
    default_s2_resolution,
    s2_activation_equivariance_error,
)
from equimanip.testing import SH, assert_equivariant, equivariance_error


def test_norm_gate_exact():
    layer = NormGate(3, 6)
    x = torch.randn(4, 16, 6, dtype=torch.float64)
    assert_equivariant(layer, (x,), SH(3), SH(3), group="so3", tol="exact")
    with pytest.raises(ValueError, match="lmax"):
        NormGate(0, 4)


@pytest.mark.parametrize("cls", [S2Activation, SeparableS2Activation])
def test_s2_activation_default_grid_meets_grid_tolerance(cls):
    layer = cls(3, 8)
    x = torch.randn(6, 16, 8, dtype=torch.float64)
    assert_equivariant(layer, (x,), SH(3), SH(3), group="so3", tol="grid", n_elements=10)


def test_coarse_grid_fails_and_default_meets_1e3():
    # EquiformerV2's minimum grid is far from equivariant at lmax 3: the check must catch it
    coarse = S2Activation(3, 8, resolution=(8, 9))
    x = torch.randn(6, 16, 8, dtype=torch.float64)
    with pytest.raises(AssertionError, match="not equivariant"):
        assert_equivariant(coarse, (x,), SH(3), SH(3), group="so3", tol="grid", n_elements=5)
    _, worst = s2_activation_equivariance_error(3, n_rotations=10, batch=8)
    assert worst <= 1e-3, worst
    assert default_s2_resolution(3) == (29, 58)


@pytest.mark.parametrize("cls", [S2Activation, SeparableS2Activation])
@pytest.mark.parametrize("lmax", [1, 3, 6])
def test_default_grid_meets_1e3_on_max_abs_ratio(cls, lmax):
    # the max-abs ratio is the stricter metric: the earlier 20 x 40 default at lmax 3 passed the
    # Frobenius ratio (3.4e-4) and failed this one (1.1-1.5e-3)
    x = torch.randn(32, (lmax + 1) ** 2, 8, dtype=torch.float64)
    rep = assert_equivariant(
        cls(lmax, 8), (x,), SH(lmax), SH(lmax), group="so3", tol="grid", n_elements=8
    )
    assert rep.worst_max(torch.float64) <= 1e-3


def test_s2_activation_values():
    # a constant signal (l = 0 only) maps to act(constant) exactly
    layer = S2Activation(2, 3).double()
    x = torch.zeros(9, 3, dtype=torch.float64)
    x[0] = torch.tensor([-1.0, 0.5, 2.0], dtype=torch.float64)
    y = layer(x)
    torch.testing.assert_close(y[0], torch.nn.functional.silu(x[0]))
    torch.testing.assert_close(y[1:], torch.zeros(8, 3, dtype=torch.float64), atol=1e-13, rtol=0)
    sep = SeparableS2Activation(2, 3).double()
    torch.testing.assert_close(sep(x)[0], torch.nn.functional.silu(x[0]))


def test_bad_input():
    with pytest.raises(ValueError, match="x must have shape"):
        S2Activation(3, 8)(torch.randn(16, 4))
    with pytest.raises(ValueError, match="NaN"):
        SeparableS2Activation(1, 2)(torch.full((4, 2), float("nan")))


def test_earlier_20x40_grid_fails_on_max_abs_only():
    # the earlier lmax-3 default passed the Frobenius ratio and failed the max-abs one
    x = torch.randn(64, 16, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    old = equivariance_error(
        SeparableS2Activation(3, 16, resolution=(20, 40)),
        (x,),
        SH(3),
        SH(3),
        group="so3",
        tol="grid",
        n_elements=20,
        dtypes=(torch.float64,),
    )
    assert old.worst(torch.float64) < 1e-3 < old.worst_max(torch.float64)
    assert not old.ok
