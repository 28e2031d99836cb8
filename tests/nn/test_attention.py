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
    """With the same value on every edge the aggregate equals that value: softmax over k.

    conv2 is set to return an invariant constant (only its l = 0 bias), which is the same
    vector in every edge frame and in the global one.
    """
    blk = GraphAttentionBlock(2, 1, 4, heads=2, k=4, ffn_activation="gate").double()
    xs, fs, xd, fd = _inputs(2, c_src=4, c_dst=4, lmax=2)
    v = torch.randn(4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        for p in blk.conv2.parameters():
            p.zero_()
        blk.conv2.fc_m0.bias[:4] = v  # output row (l, m) = (0, 0)
    captured = {}
    blk.proj.register_forward_hook(lambda _m, inp, _o: captured.setdefault("agg", inp[0]))
    blk(xs, fs, xd, fd)
    agg = captured["agg"]  # (b, q, M, C)
    expected = torch.zeros_like(agg)
    expected[..., 0, :] = v
    torch.testing.assert_close(agg, expected)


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


# --- parity with the frozen reference (tests/nn/_so2_reference.py: the block before its CPU
# speed-up), forward and gradients, on the same parameters

TOL = {torch.float64: 1e-12, torch.float32: 1e-5}
CASES = {  # lmax, mmax, c_src, c_dst, c_out, heads, k, ffn, cond_dim, destinations
    "e3flow_like": (2, 2, 4, 4, 8, 4, 5, "gate", 0, "subset"),
    "equact_like": (2, 1, 8, 8, 8, 2, 5, "gate", 5, "same"),
    "lmax3_mmax2_s2": (3, 2, 8, 6, 8, 2, 5, "separable_s2", 0, "queries"),
    "lmax1_queries": (1, 1, 4, 4, 4, 2, 4, "gate", 3, "queries"),
    "mmax0": (2, 0, 4, 4, 4, 2, 4, "gate", 0, "same"),
}


def _rel_close(actual, expected, tol):
    """Every entry within tol of `expected`, relative to the tensor's largest entry."""
    scale = float(expected.detach().abs().max())
    torch.testing.assert_close(actual, expected, rtol=tol, atol=tol * scale)


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_matches_frozen_reference(case, dtype):
    from _so2_reference import reference_attention

    lmax, mmax, c_src, c_dst, c_out, heads, k, ffn, cond_dim, dst = CASES[case]
    torch.manual_seed(0)
    blk = GraphAttentionBlock(
        lmax, mmax, c_src, c_dst, c_out, heads=heads, k=k, r_max=2.0, ffn_activation=ffn,
        cond_dim=cond_dim,
    ).to(dtype)  # fmt: skip
    xs, fs, xd, fd = _inputs(7, n=10, q=6, c_src=c_src, c_dst=c_dst, lmax=lmax)
    if dst != "queries":  # destinations among the sources: zero-length (self) edges
        xd = xs[:, :6].clone() if dst == "subset" else xs.clone()
        fd = fs[:, : xd.shape[1], :, :c_dst].clone() * 0.5
    g = torch.Generator().manual_seed(1)
    cond = torch.randn(2, cond_dim, generator=g, dtype=torch.float64) if cond_dim else None
    inputs = [t.to(dtype).requires_grad_(True) for t in (xs, fs, xd, fd)]
    if cond is not None:
        inputs.append(cond.to(dtype).requires_grad_(True))
    weight = torch.randn(xd.shape[0], xd.shape[1], (lmax + 1) ** 2, c_out, generator=g).to(dtype)

    def run(fn):
        xs_, fs_, xd_, fd_, *c = inputs
        out = fn(blk, xs_, fs_, xd_, fd_, None, c[0] if c else None)
        grads = torch.autograd.grad((out * weight).sum(), (*inputs, *blk.parameters()))
        return out, grads

    out, grads = run(lambda blk, *a: blk(*a[:4], idx=a[4], cond=a[5]))
    ref_out, ref_grads = run(reference_attention)
    _rel_close(out, ref_out, TOL[dtype])
    for a, b in zip(grads, ref_grads, strict=True):
        _rel_close(a, b, TOL[dtype])


@pytest.mark.parametrize(("lmax", "mmax"), [(3, 2), (2, 2), (2, 0)])
def test_edge_frame_gate_is_the_gate_between_the_rotations(lmax, mmax):
    """_edge_frame_gate(y) = P^T D NormGate(D^T P y), D each edge's (masked) Wigner-D, P the
    kept rows: the two rotations GraphAttentionBlock leaves out cancel, zero-length edges
    included."""
    from equimanip.nn import NormGate, SO2Convolution, edge_frame
    from equimanip.nn._attention import _edge_frame_gate

    g = torch.Generator().manual_seed(3)
    e, c = 12, 5
    conv = SO2Convolution(lmax, mmax, c, c, 4)
    gate = NormGate(lmax, c).double()
    torch.nn.init.normal_(gate.gate.weight, generator=g)
    v = torch.randn(e, 3, generator=g, dtype=torch.float64)
    v[0] = 0.0  # zero length: only l = 0 passes
    frame = edge_frame(lmax, v)
    d = conv.rotate_in(frame)  # (e, K, M)
    y = torch.randn(e, conv.n_kept, c, generator=g, dtype=torch.float64)
    y[0, conv.n_l[0] :] = 0.0  # rows m != 0 of a zero-length edge are zero (as in the block)
    keep = (~frame.degenerate).double()[:, None, None]

    out = torch.cat(_edge_frame_gate(gate, list(y.split(conv.block_rows, -2)), conv.n_l, keep), -2)
    expected = d @ gate(d.mT @ y)
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)
    assert out[1:, 1:].abs().min(dim=-2).values.max() > 1e-3  # rows l >= 1 pass (gated)
    assert out[0, 1:].abs().max() == 0  # the zero-length edge's do not


def test_state_dict_layout_unchanged():
    """Checkpoints of earlier runs load: the convolutions' parameter names and shapes."""
    blk = GraphAttentionBlock(2, 1, 4, heads=2, k=4, cond_dim=3)
    expected = {
        "fc_m0.weight": (28, 12), "fc_m0.bias": (28,), "fc_m.0.weight": (16, 8),
        "radial.0.weight": (64, 16), "radial.0.bias": (64,), "radial.2.weight": (64, 64),
        "radial.2.bias": (64,), "radial.4.weight": (20, 64), "radial.4.bias": (20,),
    }  # fmt: skip
    sd = {k: tuple(t.shape) for k, t in blk.state_dict().items()}
    assert {k[6:]: s for k, s in sd.items() if k.startswith("conv1.")} == expected
    conv2 = {k[6:]: s for k, s in sd.items() if k.startswith("conv2.")}
    assert conv2 == {**expected, "fc_m0.weight": (12, 12), "fc_m0.bias": (12,)}
    assert len(sd) == 38


@pytest.mark.parametrize("case", sorted(CASES))
def test_matches_frozen_copy_of_2026_12_22(case):
    """Today's block against the frozen copy of 2026-12-22 (tests/nn/_so2_reference.py,
    v2_attention): output and gradients (inputs and every parameter) within 1e-6 relative in
    float64; destinations among the sources give zero-length edges."""
    from _so2_reference import v2_attention

    lmax, mmax, c_src, c_dst, c_out, heads, k, ffn, cond_dim, dst = CASES[case]
    torch.manual_seed(2)
    blk = GraphAttentionBlock(
        lmax, mmax, c_src, c_dst, c_out, heads=heads, k=k, r_max=2.0, ffn_activation=ffn,
        cond_dim=cond_dim,
    ).double()  # fmt: skip
    xs, fs, xd, fd = _inputs(8, n=11, q=5, c_src=c_src, c_dst=c_dst, lmax=lmax)
    if dst != "queries":
        xd = xs[:, :5].clone() if dst == "subset" else xs.clone()
        fd = fs[:, : xd.shape[1], :, :c_dst].clone() * 0.5
    g = torch.Generator().manual_seed(3)
    inputs = [t.requires_grad_(True) for t in (xs, fs, xd, fd)]
    cond = torch.randn(2, cond_dim, generator=g, dtype=torch.float64) if cond_dim else None
    weight = torch.randn(xd.shape[0], xd.shape[1], (lmax + 1) ** 2, c_out, generator=g).double()
    results = []
    for fn in (lambda *a: blk(*a, cond=cond), lambda *a: v2_attention(blk, *a, None, cond)):
        out = fn(*inputs)
        grads = torch.autograd.grad((out * weight).sum(), (*inputs, *blk.parameters()))
        results.append((out, *grads))
    assert any(bool((g_ != 0).any()) for g_ in results[0][1:])
    for a, b in zip(*results, strict=True):
        _rel_close(a, b, 1e-6)
