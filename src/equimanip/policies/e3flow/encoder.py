"""The spherical-harmonic point encoder shared by E3Flow and SDP (EquiformerV2-style levels).

``SHPointEncoder(points, features, vectors, scalars) -> condition (b, M, c)``, M = (lmax+1)**2:

    canonical points p (b, n, 3)  (relative to the gripper, divided by the scene's scale)
      embed: l = 0 <- [point colour (f) or a constant 1, |p|, context scalars (finger)]
             l = 1 <- [p, context vectors (gripper x / y axes, gravity)]
             EquivariantLinear -> (b, n, M, c_0)            (l = 2 rows start at zero)
      level i (i = 1..L): FPS -> s_i points of the previous level;
             SHMaxPool (kNN k) of the previous features onto them -> destination features;
             GraphAttentionBlock (previous points -> samples, kNN k) -> (b, s_i, M, c_i)
      gripper node (the origin): SHMaxPool over all s_L points + GraphAttentionBlock
             -> (b, 1, M, c_out) -> the condition (b, M, c_out)
      keypoints (optional, K > 0; as EquiBot's encoder has): K softmax-weighted means of the
             level-1 samples' positions, weights from their l = 0 features (invariant), so
             each is an l = 1 vector that can single out a small part (a drawer's handle)
             more finely than one pooled node; EquivariantLinear(pack_sh(keypoints, |.|))
             is added to the condition

Coordinates stay in their own dtype (float64 from the policy's centring) for FPS, kNN and edge
vectors; only edge vectors and features are cast to the network's dtype. Every map depends on
coordinate differences, distances and per-degree norms only, and the inputs are canonical
(translation and scale divided out by the caller), so the condition is exactly
SO(3)-equivariant in (p, vectors) with invariant (features, scalars), up to exact ties of
distances or norms (FPS, kNN, max-pool), which random scenes do not produce.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ...nn import (
    EquivariantLinear,
    GraphAttentionBlock,
    SHMaxPool,
    farthest_point_sampling,
    gather_points,
    knn,
)

__all__ = ["SHPointEncoder", "pack_sh"]


def pack_sh(vectors: Tensor | None, scalars: Tensor | None, lmax: int) -> Tensor:
    """Vectors ``(..., nv, 3)`` and scalars ``(..., ns)`` -> SH features ``(..., M, max(nv,
    ns))``: channel j holds scalar j on its l = 0 row and vector j on its l = 1 rows
    (e3nn's l = 1 rows are (x, y, z), D_1(R) = R); every other entry is zero."""
    parts = [x for x in (vectors, scalars) if x is not None]
    if not parts:
        raise ValueError("pack_sh needs vectors or scalars")
    lead = vectors.shape[:-2] if vectors is not None else scalars.shape[:-1]
    ref = parts[0]
    nv = 0 if vectors is None else vectors.shape[-2]
    ns = 0 if scalars is None else scalars.shape[-1]
    c = max(nv, ns)
    rows = [ref.new_zeros(*lead, 1, c), ref.new_zeros(*lead, 3, c)]
    if ns:
        rows[0] = nn.functional.pad(scalars, (0, c - ns)).unsqueeze(-2)
    if nv:
        rows[1] = nn.functional.pad(vectors.transpose(-1, -2), (0, c - nv))  # (..., 3, c)
    rows.append(ref.new_zeros(*lead, (lmax + 1) ** 2 - 4, c))
    return torch.cat(rows, dim=-2)


class SHPointEncoder(nn.Module):
    """See the module docstring.

    Args:
        lmax: SH degree of all features (mmax = min(lmax, 2) in the SO(2) convolutions).
        channels: SH channels of the embedding and of each level, ``(c_0, c_1, ..., c_L)``.
        samples: points kept by FPS at levels 1..L, ``(s_1, ..., s_L)``, non-increasing.
        out_channels: channels of the gripper node (the condition).
        k: neighbours per sampled point (``min(k, previous level's points)``).
        heads, n_rbf: attention heads and radial basis size of every block.
        r_max: radial range of level 1 (canonical metres); x2 per level, and the gripper
            node's block uses the last level's x 2.
        activation: "gate" (NormGate, exact) or "s2" (separable S2 activation).
        point_features: invariant scalars per point (e.g. its colour); 0: a constant.
        context_vectors, context_scalars: vectors / scalars every point sees (the gripper's
            axes and gravity, its finger opening).
        keypoints: K attention keypoints of level 1 added to the condition (0: none).
    """

    def __init__(
        self,
        *,
        lmax: int,
        channels: tuple[int, ...],
        samples: tuple[int, ...],
        out_channels: int,
        k: int,
        heads: int,
        n_rbf: int,
        r_max: float,
        activation: str = "gate",
        point_features: int = 0,
        context_vectors: int = 0,
        context_scalars: int = 0,
        keypoints: int = 0,
    ) -> None:
        super().__init__()
        if len(channels) != len(samples) + 1:
            raise ValueError(f"SHPointEncoder: len({channels=}) must be len({samples=}) + 1")
        self.lmax, self.channels, self.samples, self.k = lmax, tuple(channels), tuple(samples), k
        self.point_features = point_features
        self.context_vectors, self.context_scalars = context_vectors, context_scalars
        n_scalar = max(point_features, 1) + 1 + context_scalars  # colour or 1, |p|, context
        n_vector = 1 + context_vectors  # p, context
        self.embed = EquivariantLinear(lmax, max(n_scalar, n_vector), channels[0])
        ffn = "gate" if activation == "gate" else "separable_s2"
        block = dict(lmax=lmax, mmax=min(lmax, 2), heads=heads, n_rbf=n_rbf, ffn_activation=ffn)
        # neighbours per block: the source set of level 1 has >= s_1 points, of level i the
        # s_(i-1) samples of the level before; the gripper node sees all s_L last ones
        sources = (samples[0], *samples[:-1])
        self.block_k = tuple(min(k, s) for s in sources) + (samples[-1],)
        self.pools = nn.ModuleList(SHMaxPool(lmax, kk) for kk in self.block_k)
        self.blocks = nn.ModuleList(
            GraphAttentionBlock(
                c_src=channels[i],
                c_out=channels[i + 1] if i < len(samples) else out_channels,
                k=self.block_k[i],
                r_max=r_max * 2**i,
                **block,
            )
            for i in range(len(samples) + 1)
        )
        self.out_channels = out_channels
        self.keypoints = keypoints
        if keypoints:
            self.keypoint_logits = nn.Linear(channels[1], keypoints)
            self.keypoint_mix = EquivariantLinear(lmax, keypoints, out_channels)

    def extra_repr(self) -> str:
        return (
            f"lmax={self.lmax}, channels={self.channels}, samples={self.samples}, k={self.k}, "
            f"point_features={self.point_features}, keypoints={self.keypoints}"
        )

    def forward(
        self,
        points: Tensor,
        features: Tensor | None = None,
        vectors: Tensor | None = None,
        scalars: Tensor | None = None,
    ) -> Tensor:
        """points (b, n, 3) canonical (any float dtype; float64 keeps FPS / kNN exact);
        features (b, n, f) invariant per point; vectors (b, v, 3) and scalars (b, s) seen by
        every point -> condition (b, M, out_channels) in the network's dtype."""
        self._check(points, features, vectors, scalars)
        b, n, _ = points.shape
        dtype = self.embed.weight.dtype
        p = points.to(dtype)
        inv = [features.to(dtype) if features is not None else p.new_ones(b, n, 1)]
        inv.append(points.norm(dim=-1, keepdim=True).to(dtype))
        vec = [p.unsqueeze(-2)]
        if self.context_scalars:
            inv.append(scalars.to(dtype)[:, None].expand(b, n, self.context_scalars))
        if self.context_vectors:
            vec.append(vectors.to(dtype)[:, None].expand(b, n, self.context_vectors, 3))
        x = self.embed(pack_sh(torch.cat(vec, dim=-2), torch.cat(inv, dim=-1), self.lmax))
        xyz = points
        keypoints = None
        for i, (pool, block) in enumerate(zip(self.pools, self.blocks)):
            if i < len(self.samples):  # FPS: the choice depends on distances only
                dst = gather_points(xyz, farthest_point_sampling(xyz, self.samples[i]))
            else:  # the gripper node, the origin of the canonical frame
                dst = xyz.new_zeros(b, 1, 3)
            idx, _ = knn(dst, xyz, block.k)  # (b, q, k) on coordinate differences
            x = block(xyz, x, dst, pool(xyz, x, dst, idx), idx)  # (b, q, M, c_i)
            xyz = dst
            if i == 0 and self.keypoints:
                keypoints = self._keypoints(xyz, x)
        cond = x[:, 0]  # (b, M, out_channels) at the gripper
        if keypoints is not None:
            norms = keypoints.norm(dim=-1)  # (b, K)
            cond = cond + self.keypoint_mix(pack_sh(keypoints, norms, self.lmax))
        return cond

    def _keypoints(self, xyz: Tensor, x: Tensor) -> Tensor:
        """Level-1 samples (b, s, 3) and features (b, s, M, c) -> K keypoints (b, K, 3): the
        softmax over the samples of invariant logits (their l = 0 rows) weights their
        positions (relative to the gripper: the weighted mean moves with the scene)."""
        weights = self.keypoint_logits(x[:, :, 0]).softmax(dim=1)  # (b, s, K)
        return torch.einsum("bsk,bsd->bkd", weights, xyz.to(weights.dtype))

    def _check(self, points, features, vectors, scalars) -> None:
        if not isinstance(points, Tensor) or points.ndim != 3 or points.shape[-1] != 3:
            shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
            raise ValueError(f"SHPointEncoder: points must be (b, n, 3), got {shape}")
        b, n = points.shape[:2]
        if n < self.samples[0]:
            raise ValueError(
                f"SHPointEncoder: {n} points, fewer than the {self.samples[0]} of level 1"
            )
        for name, x, want in (
            ("features", features, (b, n, self.point_features)),
            ("vectors", vectors, (b, self.context_vectors, 3)),
            ("scalars", scalars, (b, self.context_scalars)),
        ):
            if want[-1 if name != "vectors" else -2] == 0:
                if x is not None:
                    raise ValueError(f"SHPointEncoder was built without {name}; got some")
            elif x is None or tuple(x.shape) != want:
                got = None if x is None else tuple(x.shape)
                raise ValueError(f"SHPointEncoder: {name} must be {want}, got {got}")
