"""Equivariant RMS / layer norm: exact equivariance, normalization, bias on l = 0 only."""

import pytest
import torch

from equimanip.nn import EquivariantLayerNorm, EquivariantRMSNorm
from equimanip.testing import SH, assert_equivariant


@pytest.mark.parametrize("cls", [EquivariantRMSNorm, EquivariantLayerNorm])
def test_equivariant_exact(cls):
    layer = cls(3, 8)
    with torch.no_grad():
        layer.weight.normal_()
        if layer.bias is not None:
            layer.bias.normal_()
    x = torch.randn(5, 16, 8, dtype=torch.float64)
    assert_equivariant(layer, (x,), SH(3), SH(3), group="so3", tol="exact")


def test_rms_norm_is_degree_balanced():
    layer = EquivariantRMSNorm(2, 4, eps=1e-12)
    x = torch.randn(3, 9, 4, dtype=torch.float64) * 7.0
    y = layer.double()(x)
    per_degree = [y[:, l * l : (l + 1) ** 2].pow(2).mean(dim=(-2, -1)) for l in range(3)]
    torch.testing.assert_close(sum(per_degree) / 3, torch.ones(3, dtype=torch.float64))


def test_layer_norm_centers_scalars_and_bias_on_l0():
    layer = EquivariantLayerNorm(1, 4)
    with torch.no_grad():
        layer.bias.fill_(2.0)
    y = layer(torch.randn(6, 4, 4))
    torch.testing.assert_close(y[:, 0].mean(-1), torch.full((6,), 2.0))


def test_bad_input():
    with pytest.raises(ValueError, match="x must have shape"):
        EquivariantRMSNorm(3, 8)(torch.randn(2, 9, 8))
    with pytest.raises(ValueError, match="NaN"):
        EquivariantLayerNorm(1, 2)(torch.full((4, 2), float("nan")))
