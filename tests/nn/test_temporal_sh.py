"""SHTemporalConv1d: exact equivariance, matches a per-degree conv1d reference, bad input."""

import pytest
import torch

from equimanip.nn import SHTemporalConv1d, SHTemporalConvTranspose1d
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


# ---------------------------------------------------------------- down / up-sampling (U-Net)
def _with_bias(mod):
    with torch.no_grad():
        mod.bias.normal_()
    return mod


def test_strided_and_transposed_equivariant_exact():
    down = _with_bias(SHTemporalConv1d(2, 4, 5, kernel_size=3, stride=2))
    up = _with_bias(SHTemporalConvTranspose1d(2, 5, 3, kernel_size=4, stride=2))
    x = torch.randn(2, 16, 9, 4, dtype=torch.float64)
    assert_equivariant(down, (x,), SH(2), SH(2), group="so3", tol="exact", n_elements=5)
    h = torch.randn(2, 8, 9, 5, dtype=torch.float64)
    assert_equivariant(up, (h,), SH(2), SH(2), group="so3", tol="exact", n_elements=5)


@pytest.mark.parametrize("t", [16, 7])
def test_unet_lengths_round_trip(t):
    """16 -> 8 -> 4 -> 8 -> 16 (and 7 -> 4 -> 2 -> 4 -> 7): each up-sampling matches its skip."""
    down = SHTemporalConv1d(1, 3, 3, kernel_size=3, stride=2)
    up = SHTemporalConvTranspose1d(1, 3, 3)
    x = torch.randn(2, t, 4, 3)
    skips = []
    for _ in range(2):
        skips.append(x)
        x = down(x)
    assert x.shape[1] == -(-t // 4)
    for skip in reversed(skips):
        x = up(x, length=skip.shape[1])
        assert x.shape == skip.shape
    assert up(torch.randn(2, 4, 4, 3)).shape == (2, 8, 4, 3)


def test_strided_matches_reference():
    conv = _with_bias(SHTemporalConv1d(1, 3, 2, kernel_size=3, stride=2)).double()
    x = torch.randn(2, 16, 4, 3, dtype=torch.float64)
    y = conv(x)
    assert y.shape == (2, 8, 4, 2)
    for row, l in enumerate([0, 1, 1, 1]):
        ref = torch.nn.functional.conv1d(
            x[:, :, row].transpose(1, 2),
            conv.weight[l].detach(),
            stride=2,
            padding=1,
            bias=conv.bias.detach() if row == 0 else None,
        ).transpose(1, 2)
        torch.testing.assert_close(y[:, :, row], ref)


def test_transposed_matches_reference():
    up = _with_bias(SHTemporalConvTranspose1d(1, 3, 2, kernel_size=4, stride=2)).double()
    x = torch.randn(2, 4, 4, 3, dtype=torch.float64)
    y = up(x, length=7)
    assert y.shape == (2, 7, 4, 2)
    for row, l in enumerate([0, 1, 1, 1]):
        ref = torch.nn.functional.conv_transpose1d(
            x[:, :, row].transpose(1, 2),
            up.weight[l].detach(),
            stride=2,
            padding=1,
            bias=up.bias.detach() if row == 0 else None,
        ).transpose(1, 2)
        torch.testing.assert_close(y[:, :, row], ref[:, :7])


def test_sampling_bad_input():
    with pytest.raises(ValueError, match="stride"):
        SHTemporalConv1d(1, 3, 3, kernel_size=3, stride=0)
    with pytest.raises(ValueError, match="kernel_size - stride"):
        SHTemporalConvTranspose1d(1, 3, 3, kernel_size=3, stride=2)
    up = SHTemporalConvTranspose1d(1, 3, 3)
    with pytest.raises(ValueError, match=r"length must be an int in \(6, 8\]"):
        up(torch.randn(1, 4, 4, 3), length=6)
    with pytest.raises(ValueError, match="x must have shape"):
        up(torch.randn(1, 4, 9, 3))
