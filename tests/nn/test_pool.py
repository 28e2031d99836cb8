"""SHMaxPool / SHUpsample: reference semantics, SE(3) equivariance, bad input."""

import pytest
import torch

from equimanip.nn._pool import SHMaxPool, SHUpsample
from equimanip.testing import SH, Point, assert_equivariant


def _inputs(seed=0, b=2, n=24, q=9, lmax=2, c=3):
    gen = torch.Generator().manual_seed(seed)
    m = (lmax + 1) ** 2
    return (
        torch.randn(b, n, 3, generator=gen, dtype=torch.float64),
        torch.randn(b, n, m, c, generator=gen, dtype=torch.float64),
        torch.randn(b, q, 3, generator=gen, dtype=torch.float64),
    )


def test_maxpool_reference():
    xyz, f, qx = _inputs()
    out = SHMaxPool(2, k=5)(xyz, f, qx)
    assert out.shape == (2, 9, 9, 3)
    d = torch.cdist(qx, xyz)
    nbr = d.topk(5, largest=False).indices
    for b in range(2):
        for i in range(9):
            for l in range(3):
                sl = slice(l * l, (l + 1) ** 2)
                for c in range(3):
                    cand = f[b, nbr[b, i], sl, c]  # (k, 2l+1)
                    best = cand[cand.norm(dim=-1).argmax()]
                    torch.testing.assert_close(out[b, i, sl, c], best)


def test_upsample_reference_l2_softmax():
    xyz, f, qx = _inputs(1)
    out = SHUpsample(2, k=4)(xyz, f, qx)
    d = torch.cdist(qx, xyz)
    top = d.topk(4, largest=False)
    w = torch.softmax(1.0 / top.values, dim=-1)
    ref = torch.einsum("bqk,bqkmc->bqmc", w, f[torch.arange(2)[:, None, None], top.indices])
    torch.testing.assert_close(out, ref)
    # a coincident point takes all the weight, no NaN
    out2 = SHUpsample(2, k=4)(xyz, f, xyz[:, :5])
    torch.testing.assert_close(out2, f[:, :5])


@pytest.mark.parametrize("cls,k", [(SHMaxPool, 6), (SHUpsample, 3)])
def test_pool_se3_equivariant(cls, k):
    lmax = 3
    mod = cls(lmax, k=k)
    assert repr(mod).count("\n") == 0 and f"lmax={lmax}" in repr(mod)
    assert_equivariant(
        mod,
        _inputs(2, lmax=lmax),
        (Point(), SH(lmax), Point()),
        SH(lmax),
        group="se3",
        n_elements=20,
    )


def test_pool_bad_input():
    xyz, f, qx = _inputs()
    with pytest.raises(ValueError, match=r"\(\.\.\., 16, c\) for lmax=3"):
        SHMaxPool(3)(xyz, f, qx)
    with pytest.raises(ValueError, match=r"k=30.*n=24"):
        SHMaxPool(2, k=30)(xyz, f, qx)
    bad = f.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="feat_coarse contains NaN"):
        SHUpsample(2)(xyz, bad, qx)
    with pytest.raises(ValueError, match="leading shape"):
        SHUpsample(2)(xyz, f[:, :5], qx)
    with pytest.raises(ValueError, match="k=0"):
        SHMaxPool(2, k=0)


def test_maxpool_precomputed_idx():
    from equimanip.nn import knn

    xyz, f, qx = _inputs(3)
    idx, _ = knn(qx, xyz, 5)
    pool = SHMaxPool(2, k=5)
    torch.testing.assert_close(pool(xyz, f, qx, idx), pool(xyz, f, qx))
    with pytest.raises(ValueError, match="idx must have shape"):
        pool(xyz, f, qx, idx[..., :3])
