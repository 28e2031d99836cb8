"""SHTemporalConv1d: exact equivariance, matches a per-degree conv1d reference, bad input."""

import pytest
import torch

from equimanip.nn import SHTemporalConv1d
from equimanip.testing import SH, assert_equivariant


def test_equivariant_exact():
    conv = SHTemporalConv1d(3, 4, 5, kernel_size=3)
    with torch.no_grad():
        conv.bias.normal_()
    x = torch.randn(2, 8, 16, 4, dtype=torch.float64)
    assert_equivariant(conv, (x,), SH(3, axis=-2), SH(3, axis=-2), group="so3", tol="exact")


def test_matches_reference():
    conv = SHTemporalConv1d(2, 3, 2, kernel_size=5).double()
    with torch.no_grad():
        conv.bias.normal_()
    x = torch.randn(2, 7, 9, 3, dtype=torch.float64)
    y = conv(x)
    assert y.shape == (2, 7, 9, 2)
    for row, l in enumerate([0, 1, 1, 1, 2, 2, 2, 2, 2]):
        ref = torch.nn.functional.conv1d(
            x[:, :, row].transpose(1, 2),
            conv.weight[l].detach(),
            padding=2,
            bias=conv.bias.detach() if row == 0 else None,
        ).transpose(1, 2)
        torch.testing.assert_close(y[:, :, row], ref)


def test_bad_input():
    conv = SHTemporalConv1d(2, 3, 2, kernel_size=3)
    with pytest.raises(ValueError, match="x must have shape"):
        conv(torch.randn(2, 7, 16, 3))
    with pytest.raises(ValueError, match="x must have shape"):
        conv(torch.randn(9, 3))
    with pytest.raises(ValueError, match="kernel_size"):
        SHTemporalConv1d(2, 3, 2, kernel_size=4)
    with pytest.raises(ValueError, match="NaN"):
        conv(torch.full((1, 4, 9, 3), float("nan")))
