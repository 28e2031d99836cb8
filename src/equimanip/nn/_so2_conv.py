"""eSCN SO(2) convolution: rotate each edge's SH features into the edge frame, mix per order m
with weights conditioned on the edge, rotate back.

Edge frame. In e3nn 0.6's real basis the polar axis is +y: Y_l(e_y) is nonzero only at m = 0
(tests/nn/test_so2_conv.py checks this). `edge_rotation(v)` returns R with R v/|v| = e_y, so that
D(R) maps a feature from the global frame into the edge frame. R is fixed only up to a roll
Rot_y(θ) about the edge; in that basis D_l(Rot_y(θ)) rotates each (+m, -m) row pair by the angle
mθ, with the same sign convention for every l, so the per-m mixing below, which acts on (x_{+m},
x_{-m}) as a complex multiplication (W1 + i W2)(x_{+m} + i x_{-m}), commutes with the roll. The
output is therefore independent of the roll and SO(3)-equivariant.

Zero-length edges (a point and itself) have no direction: their Wigner-D blocks of degree
l >= 1 are set to zero, so only l = 0 enters and leaves the edge frame (an invariant message).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from ..reps import ScalarLayout, SHLayout, wigner_D, wigner_D_blocks
from ._points import check_finite

__all__ = ["EdgeFrame", "SO2Convolution", "edge_frame", "edge_rotation", "radial_mlp"]

_DEGENERATE_EPS = 1e-9


def edge_rotation(edge_vec: Tensor, eps: float = _DEGENERATE_EPS) -> Tensor:
    """Rotation of each edge frame: `(..., 3) -> (..., 3, 3)` R with R @ (v / |v|) = +y.

    The roll about the edge is arbitrary (a helper axis x, or z when v is nearly along x);
    SO2Convolution's output does not depend on it. Edges shorter than `eps` get the identity.
    """
    if not isinstance(edge_vec, Tensor) or edge_vec.dim() < 1 or edge_vec.shape[-1] != 3:
        shape = tuple(edge_vec.shape) if isinstance(edge_vec, Tensor) else type(edge_vec).__name__
        raise ValueError(f"edge_vec must have shape (..., 3), got {shape}")
    r = edge_vec.norm(dim=-1, keepdim=True)
    deg = r < eps
    ey = torch.zeros_like(edge_vec)
    ey[..., 1] = 1.0
    a = torch.where(deg, ey, edge_vec / r.clamp_min(eps))  # (..., 3) unit edge direction
    ex, ez = torch.zeros_like(a), torch.zeros_like(a)
    ex[..., 0], ez[..., 2] = 1.0, 1.0
    t = torch.where(a[..., :1].abs() < 0.9, ex, ez)
    b = t - (t * a).sum(-1, keepdim=True) * a
    b = b / b.norm(dim=-1, keepdim=True)
    c = torch.linalg.cross(b, a, dim=-1)
    return torch.stack([b, a, c], dim=-2)  # rows: R a = (0, 1, 0), det R = +1


class EdgeFrame(NamedTuple):
    """Per-edge frame data shared by the SO(2) convolutions of one graph.

    rotation (..., E, 3, 3); wigner (..., E, M, M) = D(rotation), block-diagonal up to lmax;
    degenerate (..., E) bool, True for zero-length edges (whose blocks l >= 1 are zero).
    """

    rotation: Tensor
    wigner: Tensor
    degenerate: Tensor


def edge_frame(
    lmax: int, edge_vec: Tensor, rotation: Tensor | None = None, eps: float = _DEGENERATE_EPS
) -> EdgeFrame:
    """Build the `EdgeFrame` of edges `edge_vec (..., E, 3)` (one Wigner-D per edge).

    `rotation` overrides `edge_rotation(edge_vec)` (e.g. to apply a roll in tests); it must map
    each edge direction to +y.
    """
    if rotation is None:
        rotation = edge_rotation(edge_vec, eps)
    degenerate = edge_vec.norm(dim=-1) < eps
    d = wigner_D(lmax, rotation)
    # no direction: D_l = 0 for l >= 1, so only l = 0 enters and leaves the edge frame
    keep = torch.ones(d.shape[-1], dtype=d.dtype, device=d.device)
    keep = torch.where(degenerate[..., None], (torch.arange(d.shape[-1]) == 0).to(keep), keep)
    return EdgeFrame(rotation, d * keep.unsqueeze(-2), degenerate)


def radial_mlp(dims: list[int]) -> nn.Sequential:
    """Linear / SiLU stack over invariant edge features (no activation after the last layer)."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.SiLU())
    return nn.Sequential(*layers)


class SO2Convolution(nn.Module):
    """eSCN SO(2) convolution of per-edge SH features.

    Args:
        lmax: degree of input and output features; mmax: largest |m| kept in the edge frame
            (0 <= mmax <= lmax); c_in / c_out: channels; edge_dim: invariant edge features
            (radial basis of the edge length, ...) feeding the radial MLP that scales the
            edge-frame input coefficients per (m, l, channel), shared by +m and -m.
        extra_m0_out: extra invariant outputs taken from the m = 0 mixing (e.g. attention logits).
        radial_hidden: width of the radial MLP.

    forward(x (..., E, M, c_in) global frame, edge_vec (..., E, 3) (GraphAttentionBlock: src - dst),
            edge_feat (..., E, edge_dim), frame: EdgeFrame | None)
        -> (..., E, M, c_out) global frame [, (..., E, extra_m0_out) invariants].
    """

    def __init__(
        self,
        lmax: int,
        mmax: int,
        c_in: int,
        c_out: int,
        edge_dim: int,
        *,
        extra_m0_out: int = 0,
        radial_hidden: int = 64,
    ) -> None:
        super().__init__()
        for name, v, lo in (
            ("c_in", c_in, 1),
            ("c_out", c_out, 1),
            ("edge_dim", edge_dim, 1),
            ("extra_m0_out", extra_m0_out, 0),
            ("radial_hidden", radial_hidden, 1),
        ):
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"{name} must be an int >= {lo}, got {name}={v!r}")
        self.rep_in, self.rep_out = SHLayout(lmax, c_in), SHLayout(lmax, c_out)
        if isinstance(mmax, bool) or not isinstance(mmax, int) or not 0 <= mmax <= lmax:
            raise ValueError(f"mmax must be an int in [0, lmax={lmax}], got mmax={mmax!r}")
        self.rep_extra = ScalarLayout(extra_m0_out) if extra_m0_out else None
        self.lmax, self.mmax, self.c_in, self.c_out = lmax, mmax, c_in, c_out
        self.edge_dim, self.extra_m0_out = edge_dim, extra_m0_out

        # Kept edge-frame rows (|m| <= mmax) in m-major order:
        # [m=0: l=0..lmax], [m=+1: l=1..lmax], [m=-1: l=1..lmax], [m=+2: l=2..], [m=-2: ...] ...
        order = [(l, 0) for l in range(lmax + 1)]
        for m in range(1, mmax + 1):
            order += [(l, m) for l in range(m, lmax + 1)] + [(l, -m) for l in range(m, lmax + 1)]
        self.register_buffer(
            "rows", torch.tensor([l * l + l + m for l, m in order]), persistent=False
        )  # (K,) rows of D(R) that map a global feature to the kept edge-frame coefficients
        self.n_l = [lmax + 1 - m for m in range(mmax + 1)]  # degrees per m
        self.n_kept = len(order)
        # rows of each m block of the m-major layout: m = 0, then the (+m, -m) pair per m >= 1
        self.block_rows = [self.n_l[0]] + [2 * n for n in self.n_l[1:]]
        # the kept rows of D (K, M) gathered from the flat blocks [D_0, ..., D_lmax, 0]: each
        # entry's index there (the last one, a zero, for every entry off the diagonal blocks)
        size = (lmax + 1) ** 2
        start = [sum((2 * j + 1) ** 2 for j in range(l)) for l in range(lmax + 2)]
        index = torch.full((len(order), size), start[-1])
        for r, (l, m) in enumerate(order):
            n = 2 * l + 1
            index[r, l * l : (l + 1) ** 2] = start[l] + (l + m) * n + torch.arange(n)
        self.register_buffer("wigner_index", index.flatten(), persistent=False)  # (K M,)

        n0 = self.n_l[0]
        self.fc_m0 = nn.Linear(n0 * c_in, n0 * c_out + extra_m0_out)
        self.fc_m = nn.ModuleList(
            nn.Linear(self.n_l[m] * c_in, 2 * self.n_l[m] * c_out, bias=False)
            for m in range(1, mmax + 1)
        )
        for fc in self.fc_m:  # keep the output scale of the complex product like a plain linear
            fc.weight.data.mul_(2**-0.5)
        # fc_m[m-1].weight = [W1; W2] (2 nl c_out, nl c_in) acts on [x+, x-] as the block matrix
        # [[W1, -W2], [W2, W1]]: (W1 + i W2)(x+ + i x-), which commutes with a roll about +y.
        self.n_rad = c_in * sum(self.n_l)
        self.radial = radial_mlp([edge_dim, radial_hidden, radial_hidden, self.n_rad])

    def extra_repr(self) -> str:
        extra = f", extra_m0_out={self.extra_m0_out}" if self.extra_m0_out else ""
        return (
            f"lmax={self.lmax}, mmax={self.mmax}, c_in={self.c_in}, c_out={self.c_out}, "
            f"edge_dim={self.edge_dim}{extra}"
        )

    def _check(self, x: Tensor, edge_vec: Tensor, edge_feat: Tensor) -> None:
        m = (self.lmax + 1) ** 2
        if not isinstance(x, Tensor) or x.dim() < 3 or tuple(x.shape[-2:]) != (m, self.c_in):
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(
                f"x must have shape (..., E, {m}, {self.c_in}) for lmax={self.lmax}, "
                f"c_in={self.c_in}; got {shape}"
            )
        lead = tuple(x.shape[:-2])
        if tuple(edge_vec.shape) != (*lead, 3):
            raise ValueError(f"edge_vec must have shape {(*lead, 3)}, got {tuple(edge_vec.shape)}")
        if tuple(edge_feat.shape) != (*lead, self.edge_dim):
            raise ValueError(
                f"edge_feat must have shape {(*lead, self.edge_dim)}, got {tuple(edge_feat.shape)}"
            )
        for name, t in (("x", x), ("edge_vec", edge_vec), ("edge_feat", edge_feat)):
            check_finite(name, t)

    def rotate_in(self, frame: EdgeFrame) -> Tensor:
        """(..., E, K, M): the kept rows of each edge's D(R), m-major."""
        if frame.wigner.shape[-1] != (self.lmax + 1) ** 2:
            raise ValueError(
                f"frame.wigner must be (..., {(self.lmax + 1) ** 2}, {(self.lmax + 1) ** 2}) for "
                f"lmax={self.lmax}, got {tuple(frame.wigner.shape)}"
            )
        return frame.wigner.index_select(-2, self.rows)

    def _kept_rotation(self, edge_vec: Tensor) -> tuple[Tensor, Tensor]:
        """`rotate_in(edge_frame(lmax, edge_vec))` and the frame's `degenerate`, without the dense
        (..., E, M, M) Wigner-D: (..., E, K, M) gathered from the blocks, (..., E) bool."""
        rotation = edge_rotation(edge_vec)
        degenerate = edge_vec.norm(dim=-1) < _DEGENERATE_EPS
        keep = (~degenerate).to(rotation.dtype).unsqueeze(-1)  # (..., E, 1): l >= 1 passes
        blocks = wigner_D_blocks(self.lmax, rotation)
        flat = [b.flatten(-2) if l == 0 else b.flatten(-2) * keep for l, b in enumerate(blocks)]
        flat.append(rotation.new_zeros(*rotation.shape[:-2], 1))
        d = torch.cat(flat, dim=-1).index_select(-1, self.wigner_index)
        return d.unflatten(-1, (self.n_kept, (self.lmax + 1) ** 2)), degenerate

    def mix(self, x: Tensor, edge_feat: Tensor) -> tuple[Tensor, Tensor | None]:
        """Per-m mixing in the edge frame: (..., E, K, c_in) m-major -> (..., E, K, c_out)."""
        blocks, extra = self._mix_blocks(x.split(self.block_rows, dim=-2), edge_feat)
        return torch.cat(blocks, dim=-2), extra

    def _mix_blocks(
        self, blocks: Sequence[Tensor], edge_feat: Tensor
    ) -> tuple[list[Tensor], Tensor | None]:
        """`mix` on the m blocks of the m-major layout, kept apart (no concatenation, in
        GraphAttentionBlock's edge pipeline): blocks[0] (..., E, n_0, c_in) holds m = 0,
        blocks[m] (..., E, 2 n_m, c_in) the rows (+m, -m); returns the same blocks with c_out
        channels and the extra m = 0 invariants (..., E, extra_m0_out) or None.
        """
        ci, co, n_l = self.c_in, self.c_out, self.n_l
        # one radial scale per (m, l, channel), shared by +m and -m; split (not sliced), so
        # its backward is one concatenation instead of a zero-filled copy per slice
        rads = self.radial(edge_feat).split([n * ci for n in n_l], dim=-1)
        lead = blocks[0].shape[:-2]
        y0 = self.fc_m0(blocks[0].reshape(*lead, n_l[0] * ci) * rads[0])
        extra = None
        if self.extra_m0_out:
            y0, extra = y0.split([n_l[0] * co, self.extra_m0_out], dim=-1)
        outs = [y0.view(*lead, n_l[0], co)]
        for m, fc in enumerate(self.fc_m, start=1):
            nl = n_l[m]
            xm = blocks[m].reshape(*lead, 2, nl * ci) * rads[m].unsqueeze(-2)  # (..., 2, nl ci)
            w1, w2 = fc.weight.chunk(2, dim=0)  # (nl co, nl ci) each
            block = torch.cat([torch.cat([w1, -w2], 1), torch.cat([w2, w1], 1)], 0)
            ym = xm.view(*lead, 2 * nl * ci) @ block.t()  # [W1x+ - W2x-, W2x+ + W1x-]
            outs.append(ym.view(*lead, 2 * nl, co))
        return outs, extra

    def forward(
        self, x: Tensor, edge_vec: Tensor, edge_feat: Tensor, frame: EdgeFrame | None = None
    ) -> Tensor | tuple[Tensor, Tensor]:
        self._check(x, edge_vec, edge_feat)
        # (..., E, K, M) kept rows of each edge's D(R)
        d = self._kept_rotation(edge_vec)[0] if frame is None else self.rotate_in(frame)
        y, extra = self.mix(d @ x, edge_feat)  # edge frame, m-major (..., E, K, c_out)
        out = d.mT @ y  # back to the global frame: D^T
        return out if extra is None else (out, extra)
