"""FeatureEnhancement (E3Flow's FEM): l >= 1 bit-identical, equivariant, the image reaches l = 0."""

import pytest
import torch

from equimanip.nn import FeatureEnhancement
from equimanip.testing import SH, Invariant, assert_equivariant

f64 = torch.float64


def _fem(lmax=2, c=6, d=5):
    fem = FeatureEnhancement(lmax, c, image_dim=d)
    with torch.no_grad():
        for p in fem.parameters():
            p.normal_(0, 0.5)
    return fem


def test_identity_at_init_and_higher_degrees_bit_identical():
    x = torch.randn(3, 4, 9, 6, dtype=f64)  # (b, n, M, c)
    image = torch.randn(3, 1, 5, dtype=f64)  # one image vector per sample
    init = FeatureEnhancement(2, 6, image_dim=5).double()
    assert torch.equal(init(x, image), x)
    fem = _fem().double()
    y = fem(x, image)
    assert y.shape == x.shape
    assert torch.equal(y[..., 1:, :], x[..., 1:, :])  # l >= 1: exactly the same values
    assert (y[..., 0, :] - x[..., 0, :]).abs().min() > 0
    # the image reaches l = 0: another image, another type-0 output
    y2 = fem(x, image + 1.0)
    assert (y2[..., 0, :] - y[..., 0, :]).abs().max() > 1e-3
    assert torch.equal(y2[..., 1:, :], x[..., 1:, :])


def test_equivariant():
    fem = _fem(lmax=3, c=4, d=7)
    x = torch.randn(5, 16, 4, dtype=f64)
    image = torch.randn(5, 7, dtype=f64)  # the wrist image moves with the scene: invariant
    assert_equivariant(fem, (x, image), (SH(3), Invariant()), SH(3), group="so3", tol="exact")


def test_gradient_reaches_the_image_and_the_mlp():
    fem = FeatureEnhancement(1, 3, image_dim=4)
    x = torch.randn(2, 4, 3)
    image = torch.randn(2, 4, requires_grad=True)
    fem(x, image)[..., 0, :].sum().backward()
    assert fem.mlp[-1].weight.grad.abs().max() > 0  # learns from zero-init
    _fem(lmax=1, c=3, d=4)(x, image)[..., 0, :].sum().backward()
    assert image.grad.abs().max() > 0


def test_bad_input():
    fem = FeatureEnhancement(1, 3, image_dim=4)
    x = torch.randn(2, 4, 3)
    with pytest.raises(ValueError, match=r"image must have shape \(..., 4\)"):
        fem(x, torch.randn(2, 5))
    with pytest.raises(ValueError, match="do not broadcast"):
        fem(x, torch.randn(3, 4))
    with pytest.raises(ValueError, match="image contains NaN"):
        fem(x, torch.full((2, 4), float("nan")))
    with pytest.raises(ValueError, match="x must have shape"):
        fem(torch.randn(2, 9, 3), torch.randn(2, 4))
    with pytest.raises(ValueError, match="image_dim"):
        FeatureEnhancement(1, 3, image_dim=0)


def test_image_on_l1_would_break_equivariance():
    """The check above can fail: the same update also added to an l = 1 row is not equivariant."""
    fem = _fem(lmax=1, c=4, d=7)
    x, image = torch.randn(5, 4, 4, dtype=f64), torch.randn(5, 7, dtype=f64)

    def leaky(x, image):
        y = fem.to(x.dtype)(x, image)
        return torch.cat([y[..., :1, :], y[..., 1:2, :] + y[..., :1, :], y[..., 2:, :]], dim=-2)

    with pytest.raises(AssertionError, match="not equivariant"):
        assert_equivariant(leaky, (x, image), (SH(1), Invariant()), SH(1), group="so3")
