"""The layers `equimanip check` measures, at default sizes (inputs built in float64)."""

from __future__ import annotations

import torch

from ..geometry import random_rotation_matrix, rotation_6d_to_matrix
from ._registry import layer_case
from ._types import SH, Custom, Invariant, Point, Rotation, Vector, VectorFeature

f64 = torch.float64
# far from the origin: float64 points, float32 features, 1e3 m (no float32 coordinate can hold
# a cloud 1 km away better than ~6e-5 m)
FAR = dict(translation_range=1e3, point_dtype=f64)


@layer_case("geometry.rotation_6d_to_matrix", "so3")
def _rot6d(gen):
    d6 = torch.randn(64, 2, 3, generator=gen, dtype=f64)
    return (lambda d: rotation_6d_to_matrix(d.reshape(-1, 6)), (d6,), (Vector(0),), (Rotation(),))


@layer_case("geometry.centroid_and_spread", "sim3")
def _centroid(gen):
    pts = torch.randn(1024, 3, generator=gen, dtype=f64)

    def stats(x):
        c = x.mean(0)
        d = (x - c).norm(dim=-1)
        return c, x - c, (d.mean() / d.square().mean().sqrt())[None]

    return stats, (pts,), (Point(),), (Point(), Vector(1), Invariant())


def _randn(gen, *shape):
    return torch.randn(*shape, generator=gen, dtype=f64)


# ---------------------------------------------------------------- SH layers (lmax 3, 32 channels)
LMAX, C = 3, 32
M = (LMAX + 1) ** 2


def _sh_unary(name, make, group="so3", tol="exact"):
    @layer_case(name, group, tol)
    def build(gen):
        return make().double(), (_randn(gen, 64, M, C),), (SH(LMAX),), (SH(LMAX),)

    return build


def _register_sh_layers():
    from .. import nn as enn

    _sh_unary("nn.EquivariantLinear", lambda: enn.EquivariantLinear(LMAX, C, C))
    _sh_unary("nn.EquivariantRMSNorm", lambda: enn.EquivariantRMSNorm(LMAX, C))
    _sh_unary("nn.EquivariantLayerNorm", lambda: enn.EquivariantLayerNorm(LMAX, C))
    _sh_unary("nn.NormGate", lambda: enn.NormGate(LMAX, C))
    _sh_unary("nn.S2Activation", lambda: enn.S2Activation(LMAX, C), tol="grid")
    _sh_unary("nn.SeparableS2Activation", lambda: enn.SeparableS2Activation(LMAX, C), tol="grid")

    @layer_case("nn.iFiLM", "so3")
    def _ifilm(gen):
        layer = enn.iFiLM(LMAX, C, cond_dim=16).double()
        for p in layer.parameters():  # leave the identity initialisation
            p.data.normal_(generator=gen)
        return layer, (_randn(gen, 8, M, C), _randn(gen, 8, 16)), (SH(LMAX), Invariant()), SH(LMAX)

    @layer_case("nn.DegreeScaleFiLM", "so3")
    def _dsfilm(gen):
        layer = enn.DegreeScaleFiLM(LMAX, C, cond_dim=16, cond_lmax=2, cond_channels=4).double()
        for p in layer.parameters():
            p.data.normal_(generator=gen)
        inputs = (_randn(gen, 8, M, C), _randn(gen, 8, 16), _randn(gen, 8, 9, 4))
        return layer, inputs, (SH(LMAX), Invariant(), SH(2)), SH(LMAX)

    @layer_case("nn.EFiLM (eq. 13)", "so3")
    def _efilm(gen):
        layer = enn.EFiLM(LMAX, C, cond_lmax=LMAX, cond_channels=8, cond_dim=16).double()
        inputs = (_randn(gen, 8, M, C), _randn(gen, 8, M, 8), _randn(gen, 8, 16))
        return layer, inputs, (SH(LMAX), SH(LMAX), Invariant()), SH(LMAX)

    @layer_case("nn.SHTemporalConv1d (stride 2)", "so3")
    def _tdown(gen):
        layer = enn.SHTemporalConv1d(LMAX, C, C, kernel_size=3, stride=2).double()
        return layer, (_randn(gen, 4, 16, M, C),), (SH(LMAX),), (SH(LMAX),)

    @layer_case("nn.SHTemporalConvTranspose1d", "so3")
    def _tup(gen):
        layer = enn.SHTemporalConvTranspose1d(LMAX, C, C, kernel_size=4, stride=2).double()
        return layer, (_randn(gen, 4, 8, M, C),), (SH(LMAX),), (SH(LMAX),)

    @layer_case("nn.FeatureEnhancement", "so3")
    def _fem(gen):
        layer = enn.FeatureEnhancement(LMAX, C, image_dim=128).double()
        for p in layer.parameters():  # leave the identity initialisation
            p.data.normal_(generator=gen)
        inputs = (_randn(gen, 64, M, C), _randn(gen, 64, 128))
        return layer, inputs, (SH(LMAX), Invariant()), (SH(LMAX),)

    @layer_case("nn.SHTemporalConv1d", "so3")
    def _tconv(gen):
        layer = enn.SHTemporalConv1d(LMAX, C, C, kernel_size=5).double()
        return layer, (_randn(gen, 4, 16, M, C),), (SH(LMAX),), (SH(LMAX),)

    @layer_case("nn.SphericalConv (at any rotation)", "so3")
    def _sconv(gen):
        class AtRotations(torch.nn.Module):  # f'(Q R) = f(R): an invariant of (input, rotation)
            def __init__(self):
                super().__init__()
                self.conv = enn.SphericalConv(LMAX, 8, 4, grid_level=0)

            def forward(self, x, r):
                return self.conv.evaluate(self.conv(x), r)

        rots = random_rotation_matrix(64, generator=gen)
        inputs = (_randn(gen, 2, M, 8), rots)
        return AtRotations().double(), inputs, (SH(LMAX), Rotation()), (Invariant(),)

    @layer_case("nn.SO2Convolution", "so3")
    def _so2(gen):
        layer = enn.SO2Convolution(LMAX, 2, C, C, edge_dim=16).double()
        inputs = (_randn(gen, 1024, M, C), _randn(gen, 1024, 3), _randn(gen, 1024, 16))
        return layer, inputs, (SH(LMAX), Vector(0), Invariant()), (SH(LMAX),)

    @layer_case("nn.SHMaxPool", "se3")
    def _maxpool(gen):
        layer = enn.SHMaxPool(LMAX, k=16)
        inputs = (_randn(gen, 2, 512, 3), _randn(gen, 2, 512, M, C), _randn(gen, 2, 128, 3))
        return layer, inputs, (Point(), SH(LMAX), Point()), (SH(LMAX),)

    @layer_case("nn.SHUpsample", "se3")
    def _upsample(gen):
        layer = enn.SHUpsample(LMAX, k=3)
        inputs = (_randn(gen, 2, 128, 3), _randn(gen, 2, 128, M, C), _randn(gen, 2, 512, 3))
        return layer, inputs, (Point(), SH(LMAX), Point()), (SH(LMAX),)

    @layer_case("nn.GraphAttentionBlock", "se3", "grid")
    def _attention(gen):
        layer = enn.GraphAttentionBlock(LMAX, 2, C, k=16, r_max=2.0).double()
        inputs = (
            _randn(gen, 1, 256, 3),
            _randn(gen, 1, 256, M, C),
            _randn(gen, 1, 64, 3),
            _randn(gen, 1, 64, M, C),
        )
        return layer, inputs, (Point(), SH(LMAX), Point(), SH(LMAX)), (SH(LMAX),)

    # the same builders with the scene 1e3 m away (float64 points, float32 features)
    for name, tol, build in (
        ("nn.SHMaxPool", "exact", _maxpool),
        ("nn.SHUpsample", "exact", _upsample),
        ("nn.GraphAttentionBlock", "grid", _attention),
    ):
        layer_case(f"{name} @1e3 m", "se3", tol, **FAR)(build)


# ---------------------------------------------------------------- vector neurons (c, 3)
def _register_vn_layers():
    from .. import nn as enn

    def temporal(p):  # (b, c, 3, t) channels
        return Custom(
            lambda g, x: (
                (g.scale.to(x.dtype) ** p)
                * torch.einsum("ij,bcjt->bcit", g.rotation.to(x.dtype), x)
            )
        )

    cases = [
        ("nn.VNLinear", "sim3", lambda: enn.VNLinear(16, 32), (64, 16, 3), 1, VectorFeature(1)),
        ("nn.VNLeakyReLU", "sim3", lambda: enn.VNLeakyReLU(16), (64, 16, 3), 1, VectorFeature(1)),
        ("nn.VNMish", "so3", lambda: enn.VNMish(16), (64, 16, 3), 0, VectorFeature()),
        ("nn.VNMaxPool", "sim3", lambda: enn.VNMaxPool(16), (4, 256, 16, 3), 1, VectorFeature(1)),
        ("nn.VNInvariant", "se3", lambda: enn.VNInvariant(16), (64, 16, 3), 0, Invariant()),
    ]
    for name, group, make, shape, p, out in cases:

        def build(gen, make=make, shape=shape, p=p, out=out):
            return make().double(), (_randn(gen, *shape),), (VectorFeature(p),), (out,)

        layer_case(name, group)(build)

    @layer_case("nn.VecConv1d", "sim3")
    def _vec_conv(gen):
        layer = enn.VecConv1d(16, 32, 5).double()
        return layer, (_randn(gen, 4, 16, 3, 16),), (temporal(1),), (temporal(1),)


_register_sh_layers()
_register_vn_layers()
