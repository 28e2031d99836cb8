"""SO2Convolution (eSCN): edge-frame axis, roll invariance, SO(3) equivariance, bad input."""

import pytest
import torch

from equimanip.geometry import axis_angle_to_matrix, random_rotation_matrix
from equimanip.nn._so2_conv import SO2Convolution, edge_frame, edge_rotation
from equimanip.reps import order_of_row, spherical_harmonics
from equimanip.testing import SH, Invariant, Vector, assert_equivariant


def _edges(seed=0, e=24, lmax=3, c=4, edge_dim=5, zero_edge=True):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(e, (lmax + 1) ** 2, c, generator=gen, dtype=torch.float64)
    v = torch.randn(e, 3, generator=gen, dtype=torch.float64)
    v[1] = torch.tensor([0.0, -2.0, 0.0])  # antiparallel to the frame axis
    v[2] = torch.tensor([3.0, 0.0, 0.0])  # along the helper axis switch
    if zero_edge:
        v[0] = 0.0  # a point and itself
    ef = torch.randn(e, edge_dim, generator=gen, dtype=torch.float64)
    return x, v, ef


def test_edge_rotation_maps_edge_to_the_m0_axis():
    _, v, _ = _edges(zero_edge=False)
    r = edge_rotation(v)
    torch.testing.assert_close(r @ r.transpose(-1, -2), torch.eye(3, dtype=v.dtype).expand_as(r))
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(len(v), dtype=v.dtype))
    u = r @ (v / v.norm(dim=-1, keepdim=True)).unsqueeze(-1)
    y = spherical_harmonics(4, u.squeeze(-1))  # harmonics of the rotated edge direction
    nonzero_m = y[:, order_of_row(4) != 0]
    torch.testing.assert_close(nonzero_m, torch.zeros_like(nonzero_m))  # only m = 0 survives
    assert y[:, order_of_row(4) == 0].abs().min() > 0.1


@pytest.mark.parametrize("mmax", [0, 2, 3])
def test_roll_invariance(mmax):
    x, v, ef = _edges(1)
    conv = SO2Convolution(3, mmax, 4, 3, 5, extra_m0_out=2).double()
    out, extra = conv(x, v, ef)
    theta = torch.rand(len(v), generator=torch.Generator().manual_seed(2), dtype=v.dtype) * 6.3
    roll = axis_angle_to_matrix(torch.stack([0 * theta, theta, 0 * theta], -1))
    out_r, extra_r = conv(x, v, ef, edge_frame(3, v, roll @ edge_rotation(v)))
    torch.testing.assert_close(out_r, out, atol=1e-12, rtol=0)
    torch.testing.assert_close(extra_r, extra, atol=1e-12, rtol=0)
    out_rr = conv(x, v, ef, edge_frame(3, v, roll @ roll @ edge_rotation(v)))[0]
    torch.testing.assert_close(out_rr, out, atol=1e-12, rtol=0)


def test_roll_matters_for_a_non_so2_mixing():
    """Negative control: independent weights for +m and -m are not roll-invariant."""
    x, v, ef = _edges(3, lmax=2)
    conv = SO2Convolution(2, 2, 4, 3, 5).double()
    with torch.no_grad():  # break the complex structure: W1 on x- differs from W1 on x+
        conv.mix = _broken_mix(conv)
    theta = torch.full((len(v),), 0.7, dtype=v.dtype)
    roll = axis_angle_to_matrix(torch.stack([0 * theta, theta, 0 * theta], -1))
    a = conv(x, v, ef)
    b = conv(x, v, ef, edge_frame(2, v, roll @ edge_rotation(v)))
    assert (a - b).abs().max() > 1e-3


def _broken_mix(conv):
    orig = conv.mix

    def mix(x, edge_feat):
        y, extra = orig(x, edge_feat)
        scale = torch.ones(y.shape[-2], 1, dtype=y.dtype)
        scale[conv.n_l[0] + conv.n_l[1] :] = 2.0  # -1 rows scaled differently from +1 rows
        return y * scale, extra

    return mix


@pytest.mark.parametrize("mmax", [1, 2, 3])
def test_so3_equivariant(mmax):
    x, v, ef = _edges(4)
    conv = SO2Convolution(3, mmax, 4, 3, 5, extra_m0_out=2)
    assert_equivariant(
        conv, (x, v, ef), (SH(3), Vector(), Invariant()), (SH(3), Invariant()), group="so3"
    )


def test_wrong_axis_breaks_equivariance():
    """Negative control: a frame that maps edges to +z (not the m = 0 axis) is not equivariant."""
    x, v, ef = _edges(5, lmax=2, zero_edge=False)
    conv = SO2Convolution(2, 1, 4, 3, 5).double()
    to_z = axis_angle_to_matrix(torch.tensor([torch.pi / 2, 0.0, 0.0], dtype=v.dtype))  # y -> z

    def f(x, v, ef):
        return conv(x, v, ef, edge_frame(2, v, to_z @ edge_rotation(v)))

    with pytest.raises(AssertionError, match="not equivariant"):
        assert_equivariant(
            f,
            (x, v, ef),
            (SH(2), Vector(), Invariant()),
            SH(2),
            group="so3",
            dtypes=(torch.float64,),
            n_elements=3,
        )


def test_zero_length_edge_message_is_invariant():
    x, v, ef = _edges(6, lmax=2)
    conv = SO2Convolution(2, 2, 4, 3, 5).double()
    out = conv(x, v, ef)
    rot = random_rotation_matrix(generator=torch.Generator().manual_seed(0), dtype=v.dtype)
    from equimanip.reps import wigner_D

    d = wigner_D(2, rot)
    out_g = conv(d @ x, v @ rot.T, ef)
    torch.testing.assert_close(out_g[0], out[0])  # l = 0 only: unchanged
    torch.testing.assert_close(out[0, 1:], torch.zeros_like(out[0, 1:]))


def test_bad_input():
    x, v, ef = _edges(7)
    conv = SO2Convolution(3, 2, 4, 3, 5)
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., E, 16, 4\) for lmax=3"):
        conv(x[:, :9].float(), v.float(), ef.float())  # lmax mismatch
    with pytest.raises(ValueError, match="edge_feat must have shape"):
        conv(x.float(), v.float(), ef[:, :2].float())
    bad = v.float().clone()
    bad[3, 0] = float("nan")
    with pytest.raises(ValueError, match="edge_vec contains NaN"):
        conv(x.float(), bad, ef.float())
    with pytest.raises(ValueError, match="mmax=4"):
        SO2Convolution(3, 4, 4, 3, 5)
    with pytest.raises(ValueError, match="c_in=0"):
        SO2Convolution(3, 2, 0, 3, 5)
    assert repr(SO2Convolution(3, 2, 4, 3, 5)).splitlines()[1].strip().startswith("lmax=3, mmax=2")


@pytest.mark.parametrize(("lmax", "mmax"), [(2, 1), (3, 2), (3, 3), (1, 0)])
def test_kept_rotation_is_the_kept_rows_of_the_frame(lmax, mmax):
    """The rows of D that SO2Convolution gathers from the Wigner-D blocks are exactly
    `rotate_in(edge_frame(...))` (zero-length edges: l = 0 only), in float32 and float64."""
    _, v, _ = _edges(9, lmax=lmax)
    conv = SO2Convolution(lmax, mmax, 4, 3, 5)
    for dtype in (torch.float64, torch.float32):
        frame = edge_frame(lmax, v.to(dtype))
        d, degenerate = conv._kept_rotation(v.to(dtype))
        assert d.dtype == dtype and d.shape == (len(v), conv.n_kept, (lmax + 1) ** 2)
        torch.testing.assert_close(d, conv.rotate_in(frame), rtol=0, atol=0)
        torch.testing.assert_close(degenerate, frame.degenerate)
    assert degenerate[0] and not degenerate[1:].any()


# --- parity with the frozen reference (tests/nn/_so2_reference.py: the layer before its CPU
# speed-up), forward and gradients, on the same parameters


def _rel_close(actual, expected, tol):
    """Every entry within tol of `expected`, relative to the tensor's largest entry."""
    scale = float(expected.detach().abs().max())
    torch.testing.assert_close(actual, expected, rtol=tol, atol=tol * scale)


TOL = {torch.float64: 1e-12, torch.float32: 1e-5}


@pytest.mark.parametrize(
    ("lmax", "mmax", "extra"), [(2, 1, 3), (2, 2, 0), (3, 2, 4), (1, 1, 0), (3, 0, 2)]
)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_matches_frozen_reference(lmax, mmax, extra, dtype):
    from _so2_reference import reference_so2_conv

    x, v, ef = (t.to(dtype) for t in _edges(8, e=20, lmax=lmax))  # edge 0 has length 0
    for t in (x, v, ef):
        t.requires_grad_(True)
    torch.manual_seed(0)
    conv = SO2Convolution(lmax, mmax, 4, 3, 5, extra_m0_out=extra).to(dtype)
    g = torch.Generator().manual_seed(1)

    def run(fn):
        out = fn(conv, x, v, ef) if fn is not None else conv(x, v, ef)
        outs = out if isinstance(out, tuple) else (out,)
        weights = [torch.randn(o.shape, generator=g, dtype=dtype) for o in outs]
        loss = sum((o * w).sum() for o, w in zip(outs, weights))
        wrt = (x, v, ef, *conv.parameters())
        return outs, torch.autograd.grad(loss, wrt)

    new_out, new_grad = run(None)
    g.manual_seed(1)
    ref_out, ref_grad = run(reference_so2_conv)
    assert len(new_out) == (2 if extra else 1)
    for a, b in zip(new_out + new_grad, ref_out + ref_grad, strict=True):
        _rel_close(a, b, TOL[dtype])


@pytest.mark.parametrize(("lmax", "mmax", "extra"), [(2, 1, 3), (2, 2, 0), (3, 2, 4)])
def test_matches_frozen_copy_of_2026_12_22(lmax, mmax, extra):
    """Today's layer against the frozen copy of 2026-12-22 (tests/nn/_so2_reference.py,
    v2_so2_conv): outputs and gradients within 1e-6 relative in float64, a zero-length edge
    included, the same parameters."""
    from _so2_reference import v2_so2_conv

    x, v, ef = _edges(10, e=30, lmax=lmax)  # edge 0 has length 0
    for t in (x, v, ef):
        t.requires_grad_(True)
    torch.manual_seed(1)
    conv = SO2Convolution(lmax, mmax, 4, 3, 5, extra_m0_out=extra).double()
    g = torch.Generator().manual_seed(2)
    weights = None
    results = []
    for fn in (lambda *a: conv(*a), lambda *a: v2_so2_conv(conv, *a)):
        out = fn(x, v, ef)
        outs = out if isinstance(out, tuple) else (out,)
        if weights is None:
            weights = [torch.randn(o.shape, generator=g, dtype=o.dtype) for o in outs]
        loss = sum((o * w).sum() for o, w in zip(outs, weights, strict=True))
        results.append((*outs, *torch.autograd.grad(loss, (x, v, ef, *conv.parameters()))))
    for a, b in zip(*results, strict=True):
        _rel_close(a, b, 1e-6)
