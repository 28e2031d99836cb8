import pytest
import torch

from equimanip.nn import (
    VecConv1d,
    VNInvariant,
    VNLeakyReLU,
    VNLinear,
    VNMaxPool,
    VNMeanPool,
    VNMish,
)
from equimanip.testing import Custom, Invariant, VectorFeature, assert_equivariant

D64 = torch.float64


def _feat(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=D64)


def _seeded(module, seed=0):
    torch.manual_seed(seed)
    return module().double()


# (b, c, 3, T): rotate the xyz axis, multiply by s^p
def _temporal(p):
    return Custom(
        lambda g, x: (
            (g.scale.to(x.dtype) ** p) * torch.einsum("ij,bcjt->bcit", g.rotation.to(x.dtype), x)
        )
    )


def _invariant_scaled(p):
    return Custom(lambda g, x: (g.scale.to(x.dtype) ** p) * x)


VEC1 = VectorFeature(scale_power=1)


@pytest.mark.parametrize("group", ["so3", "sim3"])
def test_vn_linear_equivariant_and_homogeneous(group):
    layer = _seeded(lambda: VNLinear(5, 7))
    assert_equivariant(layer, _feat(4, 6, 5, 3), VEC1, VEC1, group=group, scale_range=(0.25, 4.0))


@pytest.mark.parametrize("share", [False, True])
def test_vn_leaky_relu_sim3(share):
    layer = _seeded(lambda: VNLeakyReLU(6, 0.2, share_direction=share))
    x = _feat(8, 6, 3)
    assert_equivariant(layer, x, VEC1, VEC1, group="sim3", scale_range=(0.25, 4.0))
    y = layer(x)
    # really nonlinear: some vectors changed, some did not
    changed = (y - x).norm(dim=-1) > 1e-12
    assert 0 < int(changed.sum()) < changed.numel()


def test_vn_leaky_relu_zero_slope_removes_negative_component():
    layer = _seeded(lambda: VNLeakyReLU(4, 0.0))
    x = _feat(16, 4, 3)
    with torch.no_grad():
        y = layer(x)
    k = torch.einsum("oc,ncd->nod", layer.direction.detach(), x)
    dot = (y * k).sum(-1)
    assert float(dot.min()) > -1e-12  # nothing left pointing against k


def test_vn_mish_so3_but_not_scale_homogeneous():
    layer = _seeded(lambda: VNMish(6))
    x = _feat(8, 6, 3)
    assert_equivariant(layer, x, VEC1, VEC1, group="so3")
    with pytest.raises(AssertionError, match="not equivariant"):
        assert_equivariant(layer, x, VEC1, VEC1, group="sim3", scale_range=(0.25, 4.0))


@pytest.mark.parametrize("pool_cls", [VNMaxPool, VNMeanPool])
def test_pools_sim3(pool_cls):
    pool = _seeded(lambda: pool_cls(5))
    x = _feat(3, 20, 5, 3)
    assert_equivariant(pool, x, VEC1, VEC1, group="sim3", scale_range=(0.25, 4.0))
    assert pool(x).shape == (3, 5, 3)


def test_max_pool_picks_input_vectors():
    pool = _seeded(lambda: VNMaxPool(4))
    x = _feat(10, 4, 3)
    y = pool(x)
    for c in range(4):
        dist = (x[:, c] - y[c]).norm(dim=-1)
        assert float(dist.min()) == 0.0


def test_invariant_readout():
    inv = _seeded(lambda: VNInvariant(5, frame=3))
    x = _feat(4, 5, 3)
    assert inv(x).shape == (4, 15)
    assert_equivariant(inv, x, VEC1, Invariant(), group="so3")
    assert_equivariant(inv, x, VEC1, _invariant_scaled(1), group="sim3", scale_range=(0.25, 4.0))


def test_vec_conv1d_sim3_and_layout():
    conv = _seeded(lambda: VecConv1d(4, 6, 3))
    x = _feat(2, 4, 3, 16)
    assert conv(x).shape == (2, 6, 3, 16)
    assert_equivariant(conv, x, _temporal(1), _temporal(1), group="sim3", scale_range=(0.25, 4.0))
    down = _seeded(lambda: VecConv1d(4, 4, 3, stride=2))
    assert down(x).shape == (2, 4, 3, 8)
    # weights shared over xyz: the x row equals a plain conv1d of the x row
    ref = torch.nn.functional.conv1d(x[:, :, 0], conv.weight, padding=1)
    torch.testing.assert_close(conv(x)[:, :, 0], ref)


def test_temporal_layout_for_vn_layers():
    # channel_dim=-3 runs the same layers on (b, c, 3, T)
    act = _seeded(lambda: VNLeakyReLU(4, channel_dim=-3))
    lin = _seeded(lambda: VNLinear(4, 2, channel_dim=-3))
    x = _feat(2, 4, 3, 5)
    f = lambda x: lin(act(x))
    assert_equivariant(f, x, _temporal(1), _temporal(1), group="so3", dtypes=(D64,))
    # matches the (..., c, 3) layout on the moved tensor
    act2 = VNLeakyReLU(4).double()
    act2.load_state_dict(act.state_dict())
    torch.testing.assert_close(act(x), act2(x.permute(0, 3, 1, 2)).permute(0, 2, 3, 1))


def test_a_bias_on_vectors_fails():
    lin = _seeded(lambda: VNLinear(3, 3))
    bias = _feat(3, 3, seed=1)
    with pytest.raises(AssertionError, match="not equivariant"):
        assert_equivariant(
            lambda x: lin(x) + bias.to(x.dtype),
            _feat(4, 3, 3),
            VEC1,
            VEC1,
            group="so3",
            dtypes=(D64,),
        )


def test_reprs_are_one_line():
    mods = [
        VNLinear(2, 3),
        VNLeakyReLU(2),
        VNMish(2),
        VNMaxPool(2),
        VNMeanPool(2),
        VNInvariant(2),
        VecConv1d(2, 3, 5),
    ]
    for m in mods:
        assert "\n" not in repr(m) and "Vec(c=" in repr(m)
        assert m.rep_in is not None and m.rep_out is not None


def test_bad_input():
    with pytest.raises(ValueError, match="c_in"):
        VNLinear(0, 3)
    with pytest.raises(ValueError, match="negative_slope"):
        VNLeakyReLU(3, 1.5)
    with pytest.raises(ValueError, match="channels"):
        VNLinear(3, 4)(torch.zeros(5, 2, 3))
    with pytest.raises(ValueError, match="xyz"):
        VNLeakyReLU(3)(torch.zeros(5, 3, 2))
    with pytest.raises(ValueError, match=r"\(b, 2, 3, T\)"):
        VecConv1d(2, 3, 3)(torch.zeros(1, 2, 4, 8))
    with pytest.raises(ValueError, match="dim"):
        VNMeanPool(3, dim=-2)(torch.zeros(4, 3, 3))
