"""Point layers far from the origin, in float32 (a robot's base frame puts the scene metres away).

Two claims, each checked on every point layer:
- float32 coordinates: the layer adds no error of its own. Its float32 output on coordinates
  1e3 m from the origin equals its float64 output on the *same* (already rounded) coordinates.
  The ‖p‖² − 2 q·p neighbour ranking this project used before failed this by 80-100% of the
  neighbour sets.
- float64 coordinates with float32 features (the mixed precision the policies use): the layer
  keeps its float32 equivariance tolerance under SE(3) with translations of 1e3 m.
"""

import pytest
import torch

from equimanip.geometry import SE3
from equimanip.nn import GraphAttentionBlock, SHMaxPool, SHUpsample, farthest_point_sampling, knn
from equimanip.testing import SH, Point, assert_equivariant

FAR = 1e3
LMAX = 2
M = (LMAX + 1) ** 2


def _cloud(seed, b=2, n=256, spread=1.0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(b, n, 3, generator=gen, dtype=torch.float64) * spread


def _far(x, seed=0):
    g = SE3.random(translation_range=FAR, generator=torch.Generator().manual_seed(seed))
    t = g.translation / g.translation.norm() * FAR  # exactly 1e3 m away
    return x + t


@pytest.mark.parametrize("spread", [1.0, 0.01])
def test_knn_float32_far_ranks_like_float64(spread):
    x32 = _far(_cloud(0, spread=spread)).float()  # the coordinates a float32 user holds
    idx32, d32 = knn(x32, x32, 16)
    idx64, d64 = knn(x32.double(), x32.double(), 16)  # exact ranking of the same values
    same = (idx32.sort(-1).values == idx64.sort(-1).values).all(-1).float().mean().item()
    assert same >= 0.99, f"{1 - same:.1%} of float32 neighbour sets differ from float64"
    torch.testing.assert_close(d32.double(), d64, rtol=1e-5, atol=1e-6 * spread)


def test_knn_translation_invariant_when_exactly_representable():
    # a translation by a power of two on a dyadic grid is exact in float32: identical sets
    x = (_cloud(1) * 256).round() / 256
    i0, _ = knn(x.float(), x.float(), 16)
    i1, _ = knn((x + 1024.0).float(), (x + 1024.0).float(), 16)
    assert torch.equal(i0.sort(-1).values, i1.sort(-1).values)


def test_fps_float32_far_matches_float64():
    x32 = _far(_cloud(2)).float()
    assert torch.equal(farthest_point_sampling(x32, 64), farthest_point_sampling(x32.double(), 64))


def _layers():
    gen = torch.Generator().manual_seed(3)
    src, dst = _cloud(4, n=128), _cloud(5, n=32)
    feat_src = torch.randn(2, 128, M, 8, generator=gen, dtype=torch.float64)
    feat_dst = torch.randn(2, 32, M, 8, generator=gen, dtype=torch.float64)
    torch.manual_seed(0)
    attn = GraphAttentionBlock(LMAX, 2, 8, heads=2, k=8, r_max=2.0, ffn_activation="gate")
    return {
        "SHMaxPool": (SHMaxPool(LMAX, k=8), (src, feat_src, dst), (Point(), SH(LMAX), Point())),
        "SHUpsample": (SHUpsample(LMAX, k=3), (dst, feat_dst, src), (Point(), SH(LMAX), Point())),
        "GraphAttentionBlock": (
            attn,
            (src, feat_src, dst, feat_dst),
            (Point(), SH(LMAX), Point(), SH(LMAX)),
        ),
    }


@pytest.mark.parametrize("name", ["SHMaxPool", "SHUpsample", "GraphAttentionBlock"])
def test_point_layer_float32_far_adds_no_error(name):
    layer, inputs, types = _layers()[name]
    far = [_far(x) if isinstance(t, Point) else x for x, t in zip(inputs, types)]
    rounded = [x.float() for x in far]  # what a float32 caller has
    out32 = layer.float()(*rounded)
    out64 = layer.double()(*[x.double() for x in rounded])
    err = (out32.double() - out64).norm() / out64.norm()
    assert err < 1e-5, f"{name}: float32 far from the origin is {err:.2e} off its float64 self"


@pytest.mark.parametrize("name", ["SHMaxPool", "SHUpsample", "GraphAttentionBlock"])
def test_point_layer_float64_coordinates_exact_at_1e3_m(name):
    layer, inputs, types = _layers()[name]
    assert_equivariant(
        layer,
        inputs,
        types,
        SH(LMAX),
        group="se3",
        n_elements=6,
        dtypes=(torch.float32,),
        translation_range=FAR,
        point_dtype=torch.float64,
    )
