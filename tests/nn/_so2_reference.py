"""Frozen reference: the SO(2) convolution and graph-attention forward as they were before the
CPU speed-up (equimanip 2026-12), written as functions of a module's parameters.

The parity tests (tests/nn/test_so2_conv.py, tests/nn/test_attention.py) and the benchmark
(scripts/bench_so2.py) compare today's layers against these on the same parameters. Do not
"improve" this file: its worth is that it does not change.
"""

from __future__ import annotations

import torch
from torch import Tensor

from equimanip.nn._points import _check_xyz, check_finite, gather_points, knn
from equimanip.nn._pool import check_sh_feature
from equimanip.reps import wigner_D

_DEGENERATE_EPS = 1e-9


def reference_edge_rotation(edge_vec: Tensor, eps: float = _DEGENERATE_EPS) -> Tensor:
    """(..., 3) -> (..., 3, 3) R with R v/|v| = +y (identity-like for zero-length edges)."""
    r = edge_vec.norm(dim=-1, keepdim=True)
    deg = r < eps
    ey = torch.zeros_like(edge_vec)
    ey[..., 1] = 1.0
    a = torch.where(deg, ey, edge_vec / r.clamp_min(eps))
    ex, ez = torch.zeros_like(a), torch.zeros_like(a)
    ex[..., 0], ez[..., 2] = 1.0, 1.0
    t = torch.where(a[..., :1].abs() < 0.9, ex, ez)
    b = t - (t * a).sum(-1, keepdim=True) * a
    b = b / b.norm(dim=-1, keepdim=True)
    c = torch.linalg.cross(b, a, dim=-1)
    return torch.stack([b, a, c], dim=-2)


def reference_wigner(lmax: int, edge_vec: Tensor, eps: float = _DEGENERATE_EPS) -> Tensor:
    """(..., E, M, M) dense D(R) per edge, blocks l >= 1 zeroed on zero-length edges."""
    rotation = reference_edge_rotation(edge_vec, eps)
    degenerate = edge_vec.norm(dim=-1) < eps
    d = wigner_D(lmax, rotation)
    keep = torch.ones(d.shape[-1], dtype=d.dtype, device=d.device)
    keep = torch.where(degenerate[..., None], (torch.arange(d.shape[-1]) == 0).to(keep), keep)
    return d * keep.unsqueeze(-2)


def _reference_mix(conv, x: Tensor, edge_feat: Tensor) -> tuple[Tensor, Tensor | None]:
    lead, ci, co = x.shape[:-2], conv.c_in, conv.c_out
    rad = conv.radial(edge_feat)
    n0 = conv.n_l[0]
    y0 = conv.fc_m0(x[..., :n0, :].reshape(*lead, n0 * ci) * rad[..., : n0 * ci])
    extra = y0[..., n0 * co :] if conv.extra_m0_out else None
    outs = [y0[..., : n0 * co].reshape(*lead, n0, co)]
    s, r = n0, n0 * ci
    for m, fc in enumerate(conv.fc_m, start=1):
        nl = conv.n_l[m]
        w = rad[..., r : r + nl * ci].unsqueeze(-2)
        xm = (x[..., s : s + 2 * nl, :].reshape(*lead, 2, nl * ci) * w).flatten(-2)
        w1, w2 = fc.weight[: nl * co], fc.weight[nl * co :]
        block = torch.cat([torch.cat([w1, -w2], 1), torch.cat([w2, w1], 1)], 0)
        outs.append((xm @ block.t()).reshape(*lead, 2 * nl, co))
        s, r = s + 2 * nl, r + nl * ci
    return torch.cat(outs, dim=-2), extra


def _reference_rows(lmax: int, mmax: int) -> Tensor:
    order = [(l, 0) for l in range(lmax + 1)]
    for m in range(1, mmax + 1):
        order += [(l, m) for l in range(m, lmax + 1)] + [(l, -m) for l in range(m, lmax + 1)]
    return torch.tensor([l * l + l + m for l, m in order])


def _reference_check(conv, x: Tensor, edge_vec: Tensor, edge_feat: Tensor) -> None:
    """The input checks SO2Convolution.forward ran on every call (shapes, then finiteness)."""
    m = (conv.lmax + 1) ** 2
    if x.dim() < 3 or tuple(x.shape[-2:]) != (m, conv.c_in):
        raise ValueError(f"x must have shape (..., E, {m}, {conv.c_in}), got {tuple(x.shape)}")
    lead = tuple(x.shape[:-2])
    if tuple(edge_vec.shape) != (*lead, 3):
        raise ValueError(f"edge_vec must have shape {(*lead, 3)}, got {tuple(edge_vec.shape)}")
    if tuple(edge_feat.shape) != (*lead, conv.edge_dim):
        raise ValueError(f"edge_feat must have shape {(*lead, conv.edge_dim)}")
    for name, t in (("x", x), ("edge_vec", edge_vec), ("edge_feat", edge_feat)):
        check_finite(name, t)


def reference_so2_conv(
    conv, x: Tensor, edge_vec: Tensor, edge_feat: Tensor, wigner: Tensor | None = None
) -> Tensor | tuple[Tensor, Tensor]:
    """SO2Convolution.forward as it was, input checks included, on `conv`'s parameters."""
    _reference_check(conv, x, edge_vec, edge_feat)
    if wigner is None:
        wigner = reference_wigner(conv.lmax, edge_vec)
    d = wigner.index_select(-2, _reference_rows(conv.lmax, conv.mmax).to(wigner.device))
    y, extra = _reference_mix(conv, d @ x, edge_feat)
    out = d.transpose(-1, -2) @ y
    return out if extra is None else (out, extra)


def reference_attention(
    blk,
    xyz_src: Tensor,
    feat_src: Tensor,
    xyz_dst: Tensor,
    feat_dst: Tensor,
    idx: Tensor | None = None,
    cond: Tensor | None = None,
) -> Tensor:
    """GraphAttentionBlock.forward as it was, its input checks and its convolutions' checks
    included, on `blk`'s parameters."""
    _check_xyz("xyz_src", xyz_src)
    _check_xyz("xyz_dst", xyz_dst)
    check_sh_feature("feat_src", feat_src, blk.lmax, tuple(xyz_src.shape[:2]))
    check_sh_feature("feat_dst", feat_dst, blk.lmax, tuple(xyz_dst.shape[:2]))
    if idx is None:
        idx, _ = knn(xyz_dst, xyz_src, blk.k)
    edge_vec = gather_points(xyz_src, idx) - xyz_dst.unsqueeze(2).to(xyz_src.dtype)
    edge_vec = edge_vec.to(feat_src.dtype)
    edge_feat = blk.rbf(edge_vec.norm(dim=-1)).to(feat_src.dtype)
    wigner = reference_wigner(blk.lmax, edge_vec)

    hs, hd = blk.norm_src(feat_src), blk.norm_dst(feat_dst)
    msg = gather_points(hs, idx)
    msg0 = msg[..., :1, :] + blk.dst_to_msg(hd[..., :1, :]).unsqueeze(2)
    msg = torch.cat([msg0, msg[..., 1:, :]], dim=-2)

    hidden, alpha = reference_so2_conv(blk.conv1, msg, edge_vec, edge_feat, wigner)
    value = reference_so2_conv(blk.conv2, blk.gate(hidden), edge_vec, edge_feat, wigner)
    alpha = blk.alpha_act(blk.alpha_norm(alpha.unflatten(-1, (blk.heads, -1))))
    logits = (alpha * blk.alpha_dot).sum(-1)
    attn = torch.softmax(logits, dim=2)
    value = value.unflatten(-1, (blk.heads, -1))
    agg = torch.einsum("bqkh,bqkmhc->bqmhc", attn, value).flatten(-2)

    x = (feat_dst if blk.skip is None else blk.skip(feat_dst)) + blk.proj(agg)
    hidden = blk.ffn_in(blk.norm_ffn(x))
    if blk.ffn_film is not None:
        hidden = blk.ffn_film(hidden, cond[:, None, :])
    return x + blk.ffn_out(blk.ffn_act(hidden))
