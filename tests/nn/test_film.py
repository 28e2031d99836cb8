"""iFiLM / EFiLM: exact equivariance with invariant (and SH) conditions, identity at init."""

import pytest
import torch

from equimanip.nn import EFiLM, iFiLM
from equimanip.testing import SH, Invariant, assert_equivariant


def _randomize(mod):
    with torch.no_grad():
        for p in mod.parameters():
            p.normal_(0, 0.5)
    return mod


def test_ifilm_equivariant_and_identity_at_init():
    film = iFiLM(3, 6, cond_dim=5)
    x = torch.randn(2, 4, 16, 6, dtype=torch.float64)
    cond = torch.randn(2, 1, 5, dtype=torch.float64)
    torch.testing.assert_close(film.double()(x, cond), x)
    _randomize(film)
    assert_equivariant(film, (x, cond), (SH(3), Invariant()), SH(3), group="so3", tol="exact")


def test_ifilm_modulation_structure():
    film = _randomize(iFiLM(2, 3, cond_dim=4)).double()
    x = torch.zeros(9, 3, dtype=torch.float64)
    y = film(x, torch.randn(4, dtype=torch.float64))
    assert y[1:].abs().max() == 0 and y[0].abs().max() > 0  # shift on l = 0 only


def test_efilm_equivariant_with_sh_condition():
    film = _randomize(EFiLM(2, 4, cond_dim=3, cond_lmax=1, cond_channels=2))
    x = torch.randn(5, 9, 4, dtype=torch.float64)
    cond = torch.randn(5, 3, dtype=torch.float64)
    cond_sh = torch.randn(5, 4, 2, dtype=torch.float64)
    assert_equivariant(
        film, (x, cond, cond_sh), (SH(2), Invariant(), SH(1)), SH(2), group="so3", tol="exact"
    )
    sh_only = _randomize(EFiLM(2, 4, cond_lmax=1, cond_channels=2))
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
    e = EFiLM(2, 3, cond_lmax=1, cond_channels=2)
    with pytest.raises(ValueError, match="cond_sh"):
        e(torch.randn(9, 3), cond_sh=torch.randn(9, 2))
    with pytest.raises(ValueError, match="cond_sh is required"):
        e(torch.randn(9, 3))
    with pytest.raises(ValueError, match="cond_dim"):
        EFiLM(2, 3)
