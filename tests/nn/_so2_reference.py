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


# --- Frozen copy of the layers as they were on 2026-12-22, before the fused edge pipeline
# (after the first CPU speed-up above: the whole block in each edge's frame, autograd through
# per-m blocks). The benchmark's "today" column and the parity tests of the fused layers
# compare against these. Do not "improve" them either.


def _v2_kept_rows(lmax: int, mmax: int) -> tuple[list[tuple[int, int]], Tensor]:
    order = [(l, 0) for l in range(lmax + 1)]
    for m in range(1, mmax + 1):
        order += [(l, m) for l in range(m, lmax + 1)] + [(l, -m) for l in range(m, lmax + 1)]
    size = (lmax + 1) ** 2
    start = [sum((2 * j + 1) ** 2 for j in range(l)) for l in range(lmax + 2)]
    index = torch.full((len(order), size), start[-1])
    for r, (l, m) in enumerate(order):
        n = 2 * l + 1
        index[r, l * l : (l + 1) ** 2] = start[l] + (l + m) * n + torch.arange(n)
    return order, index.flatten()


def v2_kept_rotation(lmax: int, mmax: int, edge_vec: Tensor) -> tuple[Tensor, Tensor]:
    """(..., E, K, M) kept rows of each edge's D(R) gathered from the Wigner blocks, m-major;
    (..., E) bool degenerate."""
    from equimanip.reps import wigner_D_blocks

    order, index = _v2_kept_rows(lmax, mmax)
    rotation = reference_edge_rotation(edge_vec)
    degenerate = edge_vec.norm(dim=-1) < _DEGENERATE_EPS
    keep = (~degenerate).to(rotation.dtype).unsqueeze(-1)
    blocks = wigner_D_blocks(lmax, rotation)
    flat = [b.flatten(-2) if l == 0 else b.flatten(-2) * keep for l, b in enumerate(blocks)]
    flat.append(rotation.new_zeros(*rotation.shape[:-2], 1))
    d = torch.cat(flat, dim=-1).index_select(-1, index.to(edge_vec.device))
    return d.unflatten(-1, (len(order), (lmax + 1) ** 2)), degenerate


def _v2_n_l(conv) -> list[int]:
    return [conv.lmax + 1 - m for m in range(conv.mmax + 1)]


def _v2_block_rows(conv) -> list[int]:
    n_l = _v2_n_l(conv)
    return [n_l[0]] + [2 * n for n in n_l[1:]]


def v2_mix_blocks(conv, blocks, edge_feat: Tensor) -> tuple[list[Tensor], Tensor | None]:
    ci, co, n_l = conv.c_in, conv.c_out, _v2_n_l(conv)
    rads = conv.radial(edge_feat).split([n * ci for n in n_l], dim=-1)
    lead = blocks[0].shape[:-2]
    y0 = conv.fc_m0(blocks[0].reshape(*lead, n_l[0] * ci) * rads[0])
    extra = None
    if conv.extra_m0_out:
        y0, extra = y0.split([n_l[0] * co, conv.extra_m0_out], dim=-1)
    outs = [y0.view(*lead, n_l[0], co)]
    for m, fc in enumerate(conv.fc_m, start=1):
        nl = n_l[m]
        xm = blocks[m].reshape(*lead, 2, nl * ci) * rads[m].unsqueeze(-2)
        w1, w2 = fc.weight.chunk(2, dim=0)
        block = torch.cat([torch.cat([w1, -w2], 1), torch.cat([w2, w1], 1)], 0)
        ym = xm.view(*lead, 2 * nl * ci) @ block.t()
        outs.append(ym.view(*lead, 2 * nl, co))
    return outs, extra


def v2_so2_conv(
    conv, x: Tensor, edge_vec: Tensor, edge_feat: Tensor
) -> Tensor | tuple[Tensor, Tensor]:
    """SO2Convolution.forward of 2026-12-22 (checks, kept rows of D from the blocks, mix)."""
    _reference_check(conv, x, edge_vec, edge_feat)
    d = v2_kept_rotation(conv.lmax, conv.mmax, edge_vec)[0]
    blocks, extra = v2_mix_blocks(conv, (d @ x).split(_v2_block_rows(conv), dim=-2), edge_feat)
    out = d.mT @ torch.cat(blocks, dim=-2)
    return out if extra is None else (out, extra)


def _v2_edge_frame_gate(gate, blocks, n_l, keep):
    lmax = gate.lmax
    x0, rest0 = blocks[0].split([1, lmax], dim=-2)
    rest0 = rest0 * keep
    pairs = [blocks[m].unflatten(-2, (2, n)) for m, n in enumerate(n_l) if m]
    sq = rest0.square()
    for m, pair in enumerate(pairs, start=1):
        s = pair.square().sum(-3)
        sq = sq + (s if m == 1 else torch.nn.functional.pad(s, (0, 0, m - 1, 0)))
    norms = torch.sqrt(sq + gate.eps)
    inv = torch.cat([x0, norms], dim=-2).flatten(-2)
    g = torch.sigmoid(gate.gate(inv)).unflatten(-1, (lmax, gate.channels))
    outs = [torch.cat([torch.nn.functional.silu(x0), rest0 * g], dim=-2)]
    for m, pair in enumerate(pairs, start=1):
        outs.append((pair * g[..., None, m - 1 :, :]).flatten(-3, -2))
    return outs


def v2_attention(
    blk,
    xyz_src: Tensor,
    feat_src: Tensor,
    xyz_dst: Tensor,
    feat_dst: Tensor,
    idx: Tensor | None = None,
    cond: Tensor | None = None,
) -> Tensor:
    """GraphAttentionBlock.forward of 2026-12-22 on `blk`'s parameters (checks included)."""
    _check_xyz("xyz_src", xyz_src)
    _check_xyz("xyz_dst", xyz_dst)
    check_sh_feature("feat_src", feat_src, blk.lmax, tuple(xyz_src.shape[:2]))
    check_sh_feature("feat_dst", feat_dst, blk.lmax, tuple(xyz_dst.shape[:2]))
    b, q = xyz_dst.shape[:2]
    if idx is None:
        idx, _ = knn(xyz_dst, xyz_src, blk.k)
    edge_vec = gather_points(xyz_src, idx) - xyz_dst.unsqueeze(2).to(xyz_src.dtype)
    edge_vec = edge_vec.to(feat_src.dtype)
    edge_feat = blk.rbf(edge_vec.norm(dim=-1)).to(feat_src.dtype)
    c1, c2 = blk.conv1, blk.conv2
    d, degenerate = v2_kept_rotation(c1.lmax, c1.mmax, edge_vec)

    hs, hd = blk.norm_src(feat_src), blk.norm_dst(feat_dst)
    x0, *rest = (d @ gather_points(hs, idx)).split(_v2_block_rows(c1), dim=-2)
    row0, x0_rest = x0.split([1, x0.shape[-2] - 1], dim=-2)
    t = blk.dst_to_msg(hd[..., :1, :]).unsqueeze(2)
    msg = [torch.cat([row0 + t, x0_rest], dim=-2), *rest]

    hidden, alpha = v2_mix_blocks(c1, msg, edge_feat)
    keep = (~degenerate).to(d.dtype)[..., None, None]
    hidden = _v2_edge_frame_gate(blk.gate, hidden, _v2_n_l(c1), keep)
    value, _ = v2_mix_blocks(c2, hidden, edge_feat)
    alpha = blk.alpha_act(blk.alpha_norm(alpha.unflatten(-1, (blk.heads, -1))))
    logits = (alpha * blk.alpha_dot).sum(-1)
    attn = torch.softmax(logits, dim=2)
    value = torch.cat(value, dim=-2)
    bq, k, n_kept, m = b * q, d.shape[2], d.shape[3], d.shape[4]
    c = value.shape[-1]
    a = attn.repeat_interleave(c // blk.heads, dim=-1).unsqueeze(-2)
    weighted = (value * a).view(bq, k * n_kept, c)
    agg = (d.reshape(bq, k * n_kept, m).mT @ weighted).view(b, q, m, c)

    x = (feat_dst if blk.skip is None else blk.skip(feat_dst)) + blk.proj(agg)
    hidden = blk.ffn_in(blk.norm_ffn(x))
    if blk.ffn_film is not None:
        hidden = blk.ffn_film(hidden, cond[:, None, :])
    return x + blk.ffn_out(blk.ffn_act(hidden))
