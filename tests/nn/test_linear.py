"""EquivariantLinear: exact equivariance, bias only on l = 0, bad input."""

import pytest
import torch

from equimanip.nn import EquivariantLinear
from equimanip.testing import SH, assert_equivariant


def test_equivariant_exact():
    layer = EquivariantLinear(3, 6, 5)
    torch.nn.init.normal_(layer.bias)
    x = torch.randn(4, 7, 16, 6, dtype=torch.float64)
    assert_equivariant(layer, (x,), SH(3), SH(3), group="so3", tol="exact")


def test_bias_only_on_scalars_and_per_degree_weight():
    layer = EquivariantLinear(2, 3, 4)
    torch.nn.init.normal_(layer.bias)
    y = layer(torch.zeros(2, 9, 3))
    torch.testing.assert_close(y[:, 0], layer.bias.detach().expand(2, 4))
    assert y[:, 1:].abs().max() == 0
    x = torch.randn(9, 3)
    y = layer(x)
    torch.testing.assert_close(y[4:9], x[4:9] @ layer.weight[2].detach())
    assert layer.rep_out.channels == 4 and "SH(lmax=2, c=3)" in repr(layer)


def test_bad_input():
    layer = EquivariantLinear(3, 6, 5)
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 16, 6\).*lmax=2"):
        layer(torch.randn(2, 9, 6))
    with pytest.raises(ValueError, match="x must have shape"):
        layer(torch.randn(2, 16, 5))
    bad = torch.randn(2, 16, 6)
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="x contains NaN"):
        layer(bad)
    with pytest.raises(ValueError, match="c_in"):
        EquivariantLinear(3, 0, 5)
