"""EquiformerV2-style equivariant graph attention over kNN edges, from source to destination points.

One block: destination point i attends to its k nearest source points j.
  message_ij = SO2Conv(norm(src)_j  (+ Linear(norm(dst)_i, l = 0) on l = 0), rbf(|x_j - x_i|))
  value_ij   = SO2Conv(NormGate(message_ij)),   logits_ij = per-head dot of invariant (m = 0)
  outputs of the first convolution; softmax over the k neighbours, per head
  out_i      = dst_i + Linear(sum_j a_ij value_ij)
  out_i      = out_i + Linear(SeparableS2Activation(iFiLM(Linear(norm(out_i)), cond)))
(the iFiLM only when the block is built with cond_dim > 0: an invariant condition, e.g. EquAct's
language embedding, scales each l > 0 block and shifts l = 0, so the block stays equivariant).
Source and destination sets may differ (point -> point with the same set, or point -> query).
Points (b, n, 3) share one frame; features (b, n, (lmax+1)**2, c) are in that frame's SH basis.
Equivariant under SE(3): edges use only distances and edge vectors, all gates are invariant.

How it is computed (CPU cost; the same function, to float rounding, as rotating every message
into its edge frame and back around each convolution): the messages go into their edge frames
once; both convolutions' mixing and the gate between them (NormGate commutes with the rotation,
so conv1's rotation back and conv2's rotation in cancel) act there, on SO2Convolution's m-major
blocks; the values go back to the global frame inside the attention sum, one matmul per
destination. The convolutions' own forward (which checks its inputs, rotates in and back) is
not called: the block checks its inputs once, and hooks on conv1 / conv2 do not fire.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from ..reps import SHLayout
from ._activation import NormGate, SeparableS2Activation
from ._film import iFiLM
from ._linear import EquivariantLinear, _check_pos_int
from ._norm import EquivariantRMSNorm
from ._points import _check_xyz, gather_points, knn
from ._pool import check_sh_feature
from ._so2_conv import SO2Convolution

__all__ = ["FILMS", "GaussianRBF", "GraphAttentionBlock"]

# how an invariant condition modulates the feed-forward: every degree (iFiLM) or l = 0 only
FILMS = ("ifilm", "film")


class GaussianRBF(nn.Module):
    """Gaussian radial basis of distances: `(...,) -> (..., n)`, centres evenly on [0, r_max]."""

    def __init__(self, n: int = 16, r_max: float = 1.0) -> None:
        super().__init__()
        _check_pos_int("n", n)
        if not r_max > 0:
            raise ValueError(f"r_max must be > 0, got r_max={r_max!r}")
        self.n, self.r_max = n, float(r_max)
        self.register_buffer("centers", torch.linspace(0.0, r_max, n), persistent=False)
        self.width = r_max / max(n - 1, 1)

    def extra_repr(self) -> str:
        return f"n={self.n}, r_max={self.r_max}"

    def forward(self, r: Tensor) -> Tensor:
        return torch.exp(-0.5 * ((r.unsqueeze(-1) - self.centers) / self.width) ** 2)


class GraphAttentionBlock(nn.Module):
    """Equivariant multi-head graph attention (EquiformerV2 style) + feed-forward, pre-norm.

    Args:
        lmax, mmax: SH degree of all features and the largest |m| of the SO(2) convolutions.
        c_src, c_dst, c_out: channels of source, destination and output features
            (c_dst, c_out default to c_src; c_dst != c_out adds a linear skip).
        heads: attention heads; the hidden width `c_hidden` (default c_out) splits over them.
        k: neighbours per destination point; n_rbf, r_max: Gaussian basis of edge lengths
            (metres; lengths beyond r_max still work, their basis values decay to zero).
        alpha_channels: invariant channels per head behind each attention logit.
        c_ffn: feed-forward width (default 2 c_out).
        ffn_activation: "separable_s2" (EquiformerV2; equivariant up to its grid's aliasing,
            resolution `s2_resolution`, default chosen from lmax) or "gate" (NormGate; exact).
        cond_dim: size of an invariant condition `cond (b, cond_dim)` applied by an `iFiLM` to
            the feed-forward's hidden features (0: no condition, the block takes none).
        film: "ifilm" (every degree scaled, l = 0 shifted) or "film" (l = 0 only).

    forward(xyz_src (b, n, 3), feat_src (b, n, M, c_src), xyz_dst (b, q, 3),
            feat_dst (b, q, M, c_dst), idx (b, q, k) optional kNN of dst among src,
            cond (b, cond_dim) when cond_dim > 0)
        -> (b, q, M, c_out).
    """

    def __init__(
        self,
        lmax: int = 3,
        mmax: int = 2,
        c_src: int = 32,
        c_dst: int | None = None,
        c_out: int | None = None,
        *,
        heads: int = 4,
        c_hidden: int | None = None,
        k: int = 16,
        n_rbf: int = 16,
        r_max: float = 1.0,
        alpha_channels: int = 8,
        c_ffn: int | None = None,
        ffn_activation: str = "separable_s2",
        film: str = "ifilm",
        s2_resolution: tuple[int, int] | None = None,
        cond_dim: int = 0,
    ) -> None:
        super().__init__()
        c_dst = c_src if c_dst is None else c_dst
        c_out = c_src if c_out is None else c_out
        c_hidden = c_out if c_hidden is None else c_hidden
        c_ffn = 2 * c_out if c_ffn is None else c_ffn
        for name, v in (
            ("c_src", c_src),
            ("c_dst", c_dst),
            ("c_out", c_out),
            ("heads", heads),
            ("c_hidden", c_hidden),
            ("k", k),
            ("alpha_channels", alpha_channels),
            ("c_ffn", c_ffn),
        ):
            _check_pos_int(name, v)
        if lmax < 1:
            raise ValueError(f"lmax must be >= 1, got lmax={lmax!r}")
        if isinstance(cond_dim, bool) or not isinstance(cond_dim, int) or cond_dim < 0:
            raise ValueError(f"cond_dim must be an int >= 0, got {cond_dim=!r}")
        if ffn_activation not in ("separable_s2", "gate"):
            raise ValueError(
                f"ffn_activation must be 'separable_s2' or 'gate', got {ffn_activation=!r}"
            )
        if c_hidden % heads:
            raise ValueError(f"c_hidden must be divisible by heads, got {c_hidden=}, {heads=}")
        self.lmax, self.mmax, self.k, self.heads = lmax, mmax, k, heads
        self.c_src, self.c_dst, self.c_out, self.c_hidden = c_src, c_dst, c_out, c_hidden
        self.alpha_channels, self.cond_dim = alpha_channels, cond_dim
        self.rep_in = (SHLayout(lmax, c_src), SHLayout(lmax, c_dst))
        self.rep_out = SHLayout(lmax, c_out)

        self.norm_src = EquivariantRMSNorm(lmax, c_src)
        self.norm_dst = EquivariantRMSNorm(lmax, c_dst)
        self.dst_to_msg = nn.Linear(c_dst, c_src)  # destination invariants into the message l = 0
        self.rbf = GaussianRBF(n_rbf, r_max)
        self.conv1 = SO2Convolution(
            lmax, mmax, c_src, c_hidden, n_rbf, extra_m0_out=heads * alpha_channels
        )
        self.gate = NormGate(lmax, c_hidden)
        self.conv2 = SO2Convolution(lmax, mmax, c_hidden, c_hidden, n_rbf)
        self.alpha_norm = nn.LayerNorm(alpha_channels)
        self.alpha_act = nn.LeakyReLU(0.2)
        dot = torch.randn(heads, alpha_channels) / math.sqrt(alpha_channels)
        self.alpha_dot = nn.Parameter(dot)  # (H, A) per-head logit direction
        self.proj = EquivariantLinear(lmax, c_hidden, c_out)
        self.skip = None if c_dst == c_out else EquivariantLinear(lmax, c_dst, c_out, bias=False)

        self.norm_ffn = EquivariantRMSNorm(lmax, c_out)
        self.ffn_in = EquivariantLinear(lmax, c_out, c_ffn)
        if film not in FILMS:
            raise ValueError(f"film={film!r} must be one of {FILMS}")
        self.ffn_film = (
            iFiLM(lmax, c_ffn, cond_dim, scalars_only=film == "film") if cond_dim else None
        )
        self.ffn_act = (
            SeparableS2Activation(lmax, c_ffn, resolution=s2_resolution)
            if ffn_activation == "separable_s2"
            else NormGate(lmax, c_ffn)
        )
        self.ffn_out = EquivariantLinear(lmax, c_ffn, c_out)

    def extra_repr(self) -> str:
        return (
            f"lmax={self.lmax}, mmax={self.mmax}, c_src={self.c_src}, c_dst={self.c_dst}, "
            f"c_out={self.c_out}, heads={self.heads}, k={self.k}"
            + (f", cond_dim={self.cond_dim}" if self.cond_dim else "")
        )

    def forward(
        self,
        xyz_src: Tensor,
        feat_src: Tensor,
        xyz_dst: Tensor,
        feat_dst: Tensor,
        idx: Tensor | None = None,
        cond: Tensor | None = None,
    ) -> Tensor:
        _check_xyz("xyz_src", xyz_src)
        _check_xyz("xyz_dst", xyz_dst)
        check_sh_feature("feat_src", feat_src, self.lmax, tuple(xyz_src.shape[:2]))
        check_sh_feature("feat_dst", feat_dst, self.lmax, tuple(xyz_dst.shape[:2]))
        for name, f, c in (("feat_src", feat_src, self.c_src), ("feat_dst", feat_dst, self.c_dst)):
            if f.shape[-1] != c:
                raise ValueError(f"{name} must have {c} channels, got shape {tuple(f.shape)}")
        b, q = xyz_dst.shape[:2]
        self._check_cond(cond, b)
        if idx is None:
            idx, _ = knn(xyz_dst, xyz_src, self.k)  # (b, q, k)
        elif tuple(idx.shape) != (b, q, self.k):
            raise ValueError(f"idx must have shape {(b, q, self.k)}, got {tuple(idx.shape)}")
        # the difference in the coordinates' dtype (float64 coordinates far from the origin stay
        # exact), then the features' dtype for everything built on it
        edge_vec = gather_points(xyz_src, idx) - xyz_dst.unsqueeze(2).to(xyz_src.dtype)
        edge_vec = edge_vec.to(feat_src.dtype)  # (b, q, k, 3) dst -> src
        edge_feat = self.rbf(edge_vec.norm(dim=-1)).to(feat_src.dtype)  # (b, q, k, n_rbf)
        # (b, q, k, K, M) kept rows of each edge's D(R), shared by both convolutions
        d, degenerate = self.conv1._kept_rotation(edge_vec)

        hs, hd = self.norm_src(feat_src), self.norm_dst(feat_dst)
        # messages in the edge frame, per m block (SO2Convolution's m-major layout); the
        # destination's invariants join row (l, m) = (0, 0), which every D leaves as it is
        x0, *rest = (d @ gather_points(hs, idx)).split(self.conv1.block_rows, dim=-2)
        row0, x0_rest = x0.split([1, x0.shape[-2] - 1], dim=-2)
        t = self.dst_to_msg(hd[..., :1, :]).unsqueeze(2)  # (b, q, 1, 1, c_src)
        msg = [torch.cat([row0 + t, x0_rest], dim=-2), *rest]

        hidden, alpha = self.conv1._mix_blocks(msg, edge_feat)  # alpha: (b, q, k, H * A)
        # conv1 would rotate back with D^T and conv2 rotate in with D; NormGate commutes with
        # every D, so it acts in the edge frame and the two rotations cancel (_edge_frame_gate)
        keep = (~degenerate).to(d.dtype)[..., None, None]  # (b, q, k, 1, 1)
        hidden = _edge_frame_gate(self.gate, hidden, self.conv1.n_l, keep)
        value, _ = self.conv2._mix_blocks(hidden, edge_feat)  # edge frame, per m block
        alpha = self.alpha_act(self.alpha_norm(alpha.unflatten(-1, (self.heads, -1))))
        logits = (alpha * self.alpha_dot).sum(-1)  # (b, q, k, H)
        attn = torch.softmax(logits, dim=2)
        agg = self._aggregate(d, attn, torch.cat(value, dim=-2))  # (b, q, M, C)

        x = (feat_dst if self.skip is None else self.skip(feat_dst)) + self.proj(agg)
        hidden = self.ffn_in(self.norm_ffn(x))  # (b, q, M, c_ffn)
        if self.ffn_film is not None:  # one invariant modulation per batch element
            hidden = self.ffn_film(hidden, cond[:, None, :])
        return x + self.ffn_out(self.ffn_act(hidden))

    def _aggregate(self, d: Tensor, attn: Tensor, value: Tensor) -> Tensor:
        """sum_j a_ij D_ij^T value_ij: d (b, q, k, K, M), attn (b, q, k, H), value
        (b, q, k, K, C) edge frame -> (b, q, M, C) global frame.

        The rotation back and the sum over the k neighbours are one matmul per destination,
        (M, k K) @ (k K, C), instead of a tiny (M, K) @ (K, C) per edge and a weighted sum.
        """
        b, q, k, n_kept, m = d.shape
        c = value.shape[-1]
        a = attn.repeat_interleave(c // self.heads, dim=-1).unsqueeze(-2)  # (b, q, k, 1, C)
        weighted = (value * a).view(b * q, k * n_kept, c)
        return (d.reshape(b * q, k * n_kept, m).mT @ weighted).view(b, q, m, c)

    def _check_cond(self, cond: Tensor | None, b: int) -> None:
        if not self.cond_dim:
            if cond is not None:
                raise ValueError(
                    "cond was given but the block has cond_dim=0 (build it with cond_dim > 0)"
                )
            return
        if not isinstance(cond, Tensor) or tuple(cond.shape) != (b, self.cond_dim):
            shape = tuple(cond.shape) if isinstance(cond, Tensor) else cond
            raise ValueError(f"cond must have shape (b={b}, {self.cond_dim}), got {shape}")


def _edge_frame_gate(
    gate: NormGate, blocks: list[Tensor], n_l: list[int], keep: Tensor
) -> list[Tensor]:
    """`gate` (a NormGate) on edge-frame features in SO2Convolution's m-major blocks.

    In GraphAttentionBlock conv1's output y (rows |m| <= mmax) would go back to the global
    frame as D^T P y (P puts the kept rows into the full (l, m) layout, zeros elsewhere), be
    gated, and come into conv2's edge frame as P^T D (...). NormGate commutes with D (its
    gates see only l = 0 and per-degree norms; it scales each degree block), so this equals
    P^T gate(P y): the gate applied here, where degree l's norm is the norm of its rows
    |m| <= mmax (the other rows of P y are zero) and degree l's gate scales them.

    Zero-length edges have D_l = 0 for l >= 1, so only l = 0 goes through: `keep` (..., 1, 1)
    (0 on such edges) clears their m = 0 rows of l >= 1; their rows m != 0 are exactly zero
    already (their edge-frame inputs were, and fc_m has no bias).

    blocks[0] (..., n_0, c), blocks[m] (..., 2 n_m, c) -> the same shapes.
    """
    lmax = gate.lmax
    x0, rest0 = blocks[0].split([1, lmax], dim=-2)  # rows (l, 0): l = 0 and l = 1..lmax
    rest0 = rest0 * keep
    pairs = [blocks[m].unflatten(-2, (2, n)) for m, n in enumerate(n_l) if m]  # (.., 2, n_m, c)
    sq = rest0.square()  # (..., lmax, c) squared norms of l = 1..lmax, m = 0 rows first
    for m, pair in enumerate(pairs, start=1):  # rows (l, +-m) exist for l = m..lmax
        s = pair.square().sum(-3)
        sq = sq + (s if m == 1 else nn.functional.pad(s, (0, 0, m - 1, 0)))
    norms = torch.sqrt(sq + gate.eps)
    inv = torch.cat([x0, norms], dim=-2).flatten(-2)  # (..., (lmax+1) c): [x_0, |x_1|, ...]
    g = torch.sigmoid(gate.gate(inv)).unflatten(-1, (lmax, gate.channels))  # (..., lmax, c)
    outs = [torch.cat([nn.functional.silu(x0), rest0 * g], dim=-2)]
    for m, pair in enumerate(pairs, start=1):
        outs.append((pair * g[..., None, m - 1 :, :]).flatten(-3, -2))
    return outs
