"""EPTU: EquAct's equivariant point-transformer U-Net of graph-attention blocks.

    inputs (b, S0, 4, c_in) l <= 1 ──EquivariantLinear, zero rows up to lmax──> (b, S0, M, C0)
    level 0: block (self-attention over kNN, iFiLM(cond) in its feed-forward)
    down i = 1..D: FPS S_{i-1} -> S_i points, SHMaxPool over the k nearest, block -> C_i
    up   i = D..1: SHUpsample S_i -> S_{i-1} (softmax of 1 / |x - p|, L2), concatenated with
                   level i-1's features (skip), EquivariantLinear -> C_{i-1}, block
    output (b, S0, M, C0) at the first level's points

M = (lmax + 1)**2. Points are canonical coordinates (float64: FPS and kNN rank exactly);
features in the network's dtype. Every operator is SE(3)-equivariant (kNN sets, FPS indices,
pooling choices and upsampling weights depend on distances and per-degree norms only; the
blocks' SO(2) convolutions are equivariant; iFiLM's modulation is invariant), exactly with
"gate" activations and up to the S2 grid's aliasing with "separable_s2". FPS starts at index 0,
the TCP's virtual point, so the gripper is a point of every level.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ...nn import (
    EquivariantLinear,
    GraphAttentionBlock,
    SHMaxPool,
    SHUpsample,
    farthest_point_sampling,
    gather_points,
    knn,
)

__all__ = ["EPTU"]


class EPTU(nn.Module):
    """See the module docstring.

    forward(xyz (b, S0, 3) canonical, feat (b, S0, 4, c_in), cond (b, cond_dim), tie_rtol)
        -> (b, S0, (lmax+1)**2, channels[0]); ``tie_rtol``: the farthest-point samplings' tie
        tolerance (``Scene.tie_rtol``; None: from xyz's dtype).
    """

    def __init__(
        self,
        *,
        c_in: int,
        lmax: int,
        mmax: int,
        channels: tuple[int, ...],
        samples: tuple[int, ...],
        k: int,
        heads: int,
        n_rbf: int,
        r_max: float,
        cond_dim: int,
        ffn_activation: str = "gate",
        upsample_k: int = 3,
        film: str = "ifilm",
    ) -> None:
        super().__init__()
        if len(channels) != len(samples) + 1:
            raise ValueError(f"EPTU: len({channels=}) must be len({samples=}) + 1")
        self.lmax, self.channels, self.samples, self.k = lmax, tuple(channels), tuple(samples), k
        self.embed = EquivariantLinear(1, c_in, channels[0])

        def block(c_io: int, c_out: int, level: int) -> GraphAttentionBlock:
            return GraphAttentionBlock(
                lmax,
                mmax,
                c_io,
                c_io,
                c_out,
                heads=heads,
                k=k,
                n_rbf=n_rbf,
                r_max=r_max * 2**level,
                cond_dim=cond_dim,
                ffn_activation=ffn_activation,
                film=film,
            )

        self.stem = block(channels[0], channels[0], 0)
        self.down = nn.ModuleList(
            block(channels[i - 1], channels[i], i) for i in range(1, len(channels))
        )
        # up[i - 1]: level i -> level i - 1; the skip concatenation is projected to C_{i-1}
        # per point first (a block's cost grows with its input channels on every edge)
        self.merge = nn.ModuleList(
            EquivariantLinear(lmax, channels[i] + channels[i - 1], channels[i - 1])
            for i in range(1, len(channels))
        )
        self.up = nn.ModuleList(
            block(channels[i - 1], channels[i - 1], i - 1) for i in range(1, len(channels))
        )
        self.pool = SHMaxPool(lmax, k)
        self.upsample = SHUpsample(lmax, upsample_k)

    @property
    def out_channels(self) -> int:
        return self.channels[0]

    def forward(
        self, xyz: Tensor, feat: Tensor, cond: Tensor, tie_rtol: float | None = None
    ) -> Tensor:
        m = (self.lmax + 1) ** 2
        h = self.embed(feat)  # (b, S0, 4, C0)
        h = torch.cat([h, h.new_zeros(*h.shape[:2], m - 4, h.shape[-1])], dim=-2)
        nbr, _ = knn(xyz, xyz, self.k)  # (b, S0, k) the point itself first
        h = self.stem(xyz, h, xyz, h, nbr, cond=cond)
        points, feats, neighbours = [xyz], [h], [nbr]
        for i, blk in enumerate(self.down, start=1):
            sub = farthest_point_sampling(points[-1], self.samples[i - 1], tie_rtol=tie_rtol)
            x = gather_points(points[-1], sub)
            pooled = self.pool(points[-1], feats[-1], x)  # (b, S_i, M, C_{i-1})
            nbr, _ = knn(x, x, self.k)
            feats.append(blk(x, pooled, x, pooled, nbr, cond=cond))
            points.append(x)
            neighbours.append(nbr)
        h = feats[-1]
        for i in range(len(self.down), 0, -1):
            up = self.upsample(points[i], h, points[i - 1])  # (b, S_{i-1}, M, C_i)
            merged = self.merge[i - 1](torch.cat([up, feats[i - 1]], dim=-1))
            x = points[i - 1]
            h = self.up[i - 1](x, merged, x, merged, neighbours[i - 1], cond=cond)
        return h
