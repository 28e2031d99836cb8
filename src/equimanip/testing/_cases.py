"""The layers `equimanip check` measures, at default sizes (inputs built in float64)."""

from __future__ import annotations

import torch

from ..geometry import rotation_6d_to_matrix
from ._types import Invariant, Point, Rotation, Vector
from .check import layer_case

f64 = torch.float64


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
