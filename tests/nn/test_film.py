"""iFiLM / DegreeScaleFiLM / EFiLM (eq. 13): exact equivariance, the eq. 13 formula, h = 0."""

import pytest
import torch

from equimanip.nn import DegreeScaleFiLM, EFiLM, iFiLM
from equimanip.testing import SH, Invariant, assert_equivariant

f64 = torch.float64


def _randomize(mod):
    with torch.no_grad():
        for p in mod.parameters():
            p.normal_(0, 0.5)
    return mod


def test_ifilm_equivariant_and_identity_at_init():
    film = iFiLM(3, 6, cond_dim=5)
    x = torch.randn(2, 4, 16, 6, dtype=f64)
    cond = torch.randn(2, 1, 5, dtype=f64)
    torch.testing.assert_close(film.double()(x, cond), x)
    _randomize(film)
    assert_equivariant(film, (x, cond), (SH(3), Invariant()), SH(3), group="so3", tol="exact")


def test_ifilm_modulation_structure():
    film = _randomize(iFiLM(2, 3, cond_dim=4)).double()
    x = torch.zeros(9, 3, dtype=f64)
    y = film(x, torch.randn(4, dtype=f64))
    assert y[1:].abs().max() == 0 and y[0].abs().max() > 0  # shift on l = 0 only


def test_degree_scale_film_equivariant_with_sh_condition():
    film = _randomize(DegreeScaleFiLM(2, 4, cond_dim=3, cond_lmax=1, cond_channels=2))
    x = torch.randn(5, 9, 4, dtype=f64)
    cond = torch.randn(5, 3, dtype=f64)
    cond_sh = torch.randn(5, 4, 2, dtype=f64)
    assert_equivariant(
        film, (x, cond, cond_sh), (SH(2), Invariant(), SH(1)), SH(2), group="so3", tol="exact"
    )
    sh_only = _randomize(DegreeScaleFiLM(2, 4, cond_lmax=1, cond_channels=2))
    assert_equivariant(
        lambda x, c: sh_only.to(x.dtype)(x, cond_sh=c),
        (x, cond_sh),
        (SH(2), SH(1)),
        SH(2),
        group="so3",
        tol="exact",
    )


def test_bad_input():
    film = iFiLM(2, 3, cond_dim=4)
    with pytest.raises(ValueError, match="cond must have shape"):
        film(torch.randn(9, 3), torch.randn(5))
    with pytest.raises(ValueError, match="cond contains NaN"):
        film(torch.randn(9, 3), torch.full((4,), float("nan")))
    e = DegreeScaleFiLM(2, 3, cond_lmax=1, cond_channels=2)
    with pytest.raises(ValueError, match="cond_sh"):
        e(torch.randn(9, 3), cond_sh=torch.randn(9, 2))
    with pytest.raises(ValueError, match="cond_sh is required"):
        e(torch.randn(9, 3))
    with pytest.raises(ValueError, match="cond_dim"):
        DegreeScaleFiLM(2, 3)


# ---------------------------------------------------------------- EFiLM: E3Flow's eq. 13
def _efilm(lmax=2, c=4, cond_lmax=2, cc=3, cond_dim=5):
    return _randomize(EFiLM(lmax, c, cond_lmax=cond_lmax, cond_channels=cc, cond_dim=cond_dim))


def test_efilm_equivariant():
    film = _efilm(lmax=2, cond_lmax=3)
    x = torch.randn(2, 6, 9, 4, dtype=f64)  # (b, t, M, c)
    cond_sh = torch.randn(2, 1, 16, 3, dtype=f64)  # per sample, broadcast over t
    cond = torch.randn(2, 1, 5, dtype=f64)
    assert_equivariant(
        film, (x, cond_sh, cond), (SH(2), SH(3), Invariant()), SH(2), group="so3", tol="exact"
    )
    no_scalar = _efilm(lmax=1, cond_lmax=1, cond_dim=0)
    xs, cs = torch.randn(7, 4, 4, dtype=f64), torch.randn(7, 4, 3, dtype=f64)
    assert_equivariant(no_scalar, (xs, cs), (SH(1), SH(1)), SH(1), group="so3", tol="exact")


def test_efilm_matches_eq13():
    film = _efilm().double()
    x = torch.randn(3, 9, 4, dtype=f64)
    cond_sh, cond = torch.randn(3, 9, 3, dtype=f64), torch.randn(3, 5, dtype=f64)
    y = film(x, cond_sh, cond)
    w, bias = film.linear.weight.detach(), film.linear.bias.detach()
    for l in range(3):
        rows = slice(l * l, (l + 1) ** 2)
        p = cond_sh[:, rows] @ w[l]  # (b, 2l+1, 2c)
        if l == 0:
            p = p + bias + (cond @ film.scalar.weight.detach().T)[:, None]
        gamma, beta = p[..., :4], p[..., 4:]
        h = x[:, rows]  # (b, 2l+1, c)
        ref = (gamma * h).sum(1, keepdim=True) * h / h.norm(dim=1, keepdim=True) + beta
        torch.testing.assert_close(y[:, rows], ref)


def _check_eq13_signature(film_fn, x):
    """Eq. 13 is even in h (``(g^T(-h))(-h)/|h| = (g^T h) h/|h|``) and shifts every degree."""
    y0 = film_fn(torch.zeros_like(x))
    assert y0[..., 1:, :].abs().max() > 0.1, "no shift on l >= 1"
    torch.testing.assert_close(film_fn(-x), film_fn(x))


def test_efilm_is_not_the_degree_scale_film():
    x = torch.randn(3, 9, 4, dtype=f64)
    cond_sh, cond = torch.randn(3, 9, 3, dtype=f64), torch.randn(3, 5, dtype=f64)
    new = _efilm().double()
    _check_eq13_signature(lambda h: new(h, cond_sh, cond), x)
    old = _randomize(DegreeScaleFiLM(2, 4, cond_dim=5, cond_lmax=2, cond_channels=3)).double()
    with pytest.raises(AssertionError):
        _check_eq13_signature(lambda h: old(h, cond, cond_sh), x)
    # the old operator is affine in x: y(-x) - y(0) = -(y(x) - y(0))
    y0 = old(torch.zeros_like(x), cond, cond_sh)
    torch.testing.assert_close(old(-x, cond, cond_sh) - y0, -(old(x, cond, cond_sh) - y0))


@pytest.mark.parametrize("dtype", [torch.float32, f64])
def test_efilm_safe_at_zero(dtype):
    film = _efilm().to(dtype)
    x = torch.randn(2, 9, 4, dtype=dtype)
    x[0] = 0.0  # a whole sample at h = 0
    x[1, 1:4, 2] = 0.0  # one channel's l = 1 block at h = 0
    x.requires_grad_(True)
    cond_sh = torch.randn(2, 9, 3, dtype=dtype, requires_grad=True)
    cond = torch.randn(2, 5, dtype=dtype)
    y = film(x, cond_sh, cond)
    gamma, beta = film.modulation(cond_sh, cond)
    torch.testing.assert_close(y[0], beta[0])  # h = 0 -> beta
    torch.testing.assert_close(y[1, 1:4, 2], beta[1, 1:4, 2])
    (y * torch.randn_like(y)).sum().backward()
    grads = [x.grad, cond_sh.grad] + [p.grad for p in film.parameters()]
    for g in grads:
        assert g is not None and bool(torch.isfinite(g).all())
    # near h = 0 the operator is (g^T h) h / eps, quadratic: its gradient there is exactly 0
    assert x.grad[0].abs().max() == 0 and x.grad[1].abs().max() > 0


def test_efilm_bad_input():
    with pytest.raises(ValueError, match="cond_lmax must be an int >= lmax=2"):
        EFiLM(2, 4, cond_lmax=1, cond_channels=3)
    film = EFiLM(1, 4, cond_lmax=1, cond_channels=3, cond_dim=2)
    x = torch.randn(4, 4)
    with pytest.raises(ValueError, match="cond_sh must have shape"):
        film(x, torch.randn(9, 3), torch.randn(2))
    with pytest.raises(ValueError, match="cond .* is required"):
        film(x, torch.randn(4, 3))
    with pytest.raises(ValueError, match="cond_sh contains NaN"):
        film(x, torch.full((4, 3), float("nan")), torch.randn(2))
    with pytest.raises(ValueError, match="cond was given"):
        EFiLM(1, 4, cond_lmax=1, cond_channels=3)(x, torch.randn(4, 3), torch.randn(2))
