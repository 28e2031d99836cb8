"""GraphAttentionBlock: SE(3) equivariance (point -> point and point -> query), attention
semantics, bad input."""

import pytest
import torch

from equimanip.nn._attention import GraphAttentionBlock
from equimanip.testing import SH, Point, assert_equivariant


def _inputs(seed=0, b=2, n=12, q=7, c_src=8, c_dst=6, lmax=3, same=False):
    g = torch.Generator().manual_seed(seed)
    m = (lmax + 1) ** 2
    xs = torch.randn(b, n, 3, generator=g, dtype=torch.float64)
    fs = torch.randn(b, n, m, c_src, generator=g, dtype=torch.float64)
    if same:  # point -> point: destination = source (self edges have length 0)
        return xs, fs, xs.clone(), fs.clone()
    xd = torch.randn(b, q, 3, generator=g, dtype=torch.float64)
    fd = torch.randn(b, q, m, c_dst, generator=g, dtype=torch.float64)
    return xs, fs, xd, fd


TYPES = (Point(), SH(3), Point(), SH(3))


def test_point_to_query_exact_with_gate_ffn():
    blk = GraphAttentionBlock(3, 2, 8, 6, 8, heads=2, k=5, r_max=2.0, ffn_activation="gate")
    assert_equivariant(blk, _inputs(), TYPES, SH(3), group="se3", n_elements=10)


def test_point_to_point_default_block_within_grid_tolerance():
    blk = GraphAttentionBlock(3, 2, 8, heads=2, k=6, r_max=2.0)  # separable S2 FFN
    assert "separable" in repr(blk.ffn_act).lower()
    assert_equivariant(
        blk, _inputs(1, c_dst=8, same=True), TYPES, SH(3), group="se3", tol="grid", n_elements=8
    )


def test_attention_weights_sum_to_one():
    """With identical values on every edge the aggregate equals that value: softmax over k."""
    blk = GraphAttentionBlock(2, 1, 4, heads=2, k=4, ffn_activation="gate").double()
    xs, fs, xd, fd = _inputs(2, c_src=4, c_dst=4, lmax=2)
    captured = {}

    def conv2_hook(_mod, _inp, out):  # replace every value by the same tensor
        v = torch.randn(out.shape[-2:], dtype=out.dtype, generator=torch.Generator().manual_seed(0))
        captured["v"] = v
        return v.expand_as(out).clone()

    h = blk.conv2.register_forward_hook(conv2_hook)
    blk.proj.register_forward_hook(lambda _m, inp, _o: captured.setdefault("agg", inp[0]))
    blk(xs, fs, xd, fd)
    h.remove()
    torch.testing.assert_close(captured["agg"], captured["v"].expand_as(captured["agg"]))


def test_defaults_and_repr():
    blk = GraphAttentionBlock()
    assert (blk.lmax, blk.mmax, blk.k) == (3, 2, 16)
    assert "lmax=3, mmax=2" in repr(blk).splitlines()[1]
    assert repr(blk.rep_out) == "SH(lmax=3, c=32)"


def test_bad_input():
    blk = GraphAttentionBlock(3, 2, 8, 6, 8, heads=2, k=5)
    xs, fs, xd, fd = _inputs(3)
    xs, fs, xd, fd = (t.float() for t in (xs, fs, xd, fd))
    with pytest.raises(ValueError, match=r"k=5.*n=4"):
        blk(xs[:, :4], fs[:, :4], xd, fd)
    with pytest.raises(ValueError, match=r"feat_src must have shape \(\.\.\., 16, c\) for lmax=3"):
        blk(xs, fs[..., :9, :], xd, fd)
    with pytest.raises(ValueError, match="feat_dst must have 6 channels"):
        blk(xs, fs, xd, fd[..., :5])
    bad = xd.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="xyz_dst contains NaN"):
        blk(xs, fs, bad, fd)
    with pytest.raises(ValueError, match="divisible by heads"):
        GraphAttentionBlock(3, 2, 8, heads=3)
    with pytest.raises(ValueError, match="ffn_activation"):
        GraphAttentionBlock(3, 2, 8, heads=2, ffn_activation="relu")


def test_backward_reaches_every_parameter():
    blk = GraphAttentionBlock(2, 1, 4, heads=2, k=4, c_ffn=4).double()
    xs, fs, xd, fd = _inputs(4, c_src=4, c_dst=4, lmax=2)
    fs.requires_grad_(True)
    blk(xs, fs, xd, fd).square().sum().backward()
    assert fs.grad is not None and torch.isfinite(fs.grad).all()
    missing = [n for n, p in blk.named_parameters() if p.grad is None]
    assert not missing, missing


def _conditioned(seed=0):
    torch.manual_seed(seed)
    blk = GraphAttentionBlock(2, 1, 4, 4, 4, heads=2, k=4, ffn_activation="gate", cond_dim=5)
    for p in blk.ffn_film.mlp[-1].parameters():  # off the identity init: the condition acts
        torch.nn.init.normal_(p, std=0.5)
    return blk


def test_condition_through_ifilm_is_invariant_and_acts():
    """cond (b, d) enters the feed-forward through an iFiLM: the block stays exactly equivariant
    with an invariant condition, and another condition changes the output."""
    from equimanip.testing import Invariant

    blk = _conditioned()
    xs, fs, xd, fd = _inputs(5, c_src=4, c_dst=4, lmax=2)
    cond = torch.randn(2, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    types = (Point(), SH(2), Point(), SH(2), Invariant())
    fn = _WithCond(blk)
    assert_equivariant(fn, (xs, fs, xd, fd, cond), types, SH(2), group="se3", n_elements=6)
    blk = blk.double()
    a, b = blk(xs, fs, xd, fd, cond=cond), blk(xs, fs, xd, fd, cond=cond.flip(0))
    assert not torch.allclose(a, b), "the condition does not reach the output"
    # a per-batch condition: element 0 with cond[0] equals element 0 alone
    one = blk(xs[:1], fs[:1], xd[:1], fd[:1], cond=cond[:1])
    torch.testing.assert_close(one, a[:1])


class _WithCond(torch.nn.Module):
    def __init__(self, blk):
        super().__init__()
        self.blk = blk

    def forward(self, xs, fs, xd, fd, cond):
        return self.blk(xs, fs, xd, fd, cond=cond)


def test_condition_bad_input():
    blk = _conditioned()
    xs, fs, xd, fd = (t.float() for t in _inputs(6, c_src=4, c_dst=4, lmax=2))
    with pytest.raises(ValueError, match=r"cond must have shape \(b=2, 5\), got None"):
        blk(xs, fs, xd, fd)
    with pytest.raises(ValueError, match=r"cond must have shape \(b=2, 5\), got \(2, 4\)"):
        blk(xs, fs, xd, fd, cond=torch.zeros(2, 4))
    bad = torch.zeros(2, 5)
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match="cond contains NaN"):
        blk(xs, fs, xd, fd, cond=bad)
    plain = GraphAttentionBlock(2, 1, 4, heads=2, k=4)
    assert plain.ffn_film is None
    with pytest.raises(ValueError, match="cond_dim=0"):
        plain(xs, fs, xd, fd, cond=torch.zeros(2, 5))
    with pytest.raises(ValueError, match="cond_dim must be an int >= 0"):
        GraphAttentionBlock(2, 1, 4, heads=2, cond_dim=-1)
