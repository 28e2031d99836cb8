"""SH-feature pooling between point sets: Fourier max-pool (EquAct) and L2 softmax upsampling.

Features are `(b, n, (lmax+1)**2, c)`, degree-major in e3nn's real basis; points `(b, n, 3)` in
the same frame as the queries. Both modules are SE(3)-equivariant: neighbour sets and the
pooling/upsampling weights depend only on distances and on per-degree norms (invariants).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..reps import SHLayout, degree_of_row
from ._linear import check_sh_features
from ._points import _check_xyz, gather_points, knn

__all__ = ["SHMaxPool", "SHUpsample", "check_sh_feature"]


def check_sh_feature(name: str, x: Tensor, lmax: int, lead: tuple[int, ...] | None = None) -> None:
    """`check_sh_features` plus a check of the leading shape `(*lead, (lmax+1)**2, c)`."""
    check_sh_features(x, lmax, None, name=name)
    if lead is not None and tuple(x.shape[:-2]) != tuple(lead):
        raise ValueError(
            f"{name} must have leading shape {tuple(lead)}, got {tuple(x.shape)} (lmax={lmax})"
        )


def _check_k(k: int, name: str = "k") -> None:
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"{name} must be a positive int, got {name}={k!r}")


class SHMaxPool(nn.Module):
    """Per-degree Fourier max-pool over the k nearest source points of every query point.

    For each query point, degree l and channel, the output is the whole (2l+1)-vector of the
    neighbour whose vector has the largest L2 norm (EquAct's SH max-pooling). Equivariant because
    norms are rotation-invariant; ties resolve to the nearest neighbour.

    forward(xyz_src (b, n, 3), feat_src (b, n, M, c), xyz_dst (b, q, 3), idx (b, q, k) optional
    precomputed kNN of dst among src) -> (b, q, M, c).
    """

    def __init__(self, lmax: int, k: int = 16) -> None:
        super().__init__()
        _check_k(k)
        self.lmax, self.k = lmax, k
        self.rep_in = SHLayout(lmax)
        self.rep_out = SHLayout(lmax)
        deg = degree_of_row(lmax)
        self.register_buffer("row_degree", deg, persistent=False)  # (M,)
        onehot = torch.nn.functional.one_hot(deg, lmax + 1).to(torch.get_default_dtype())
        self.register_buffer("row_to_degree", onehot, persistent=False)  # (M, L)

    def extra_repr(self) -> str:
        return f"lmax={self.lmax}, k={self.k}"

    def forward(
        self, xyz_src: Tensor, feat_src: Tensor, xyz_dst: Tensor, idx: Tensor | None = None
    ) -> Tensor:
        _check_xyz("xyz_src", xyz_src)
        check_sh_feature("feat_src", feat_src, self.lmax, tuple(xyz_src.shape[:2]))
        b, n, m, c = feat_src.shape
        q = xyz_dst.shape[1]
        if idx is None:
            idx, _ = knn(xyz_dst, xyz_src, self.k)  # (b, q, k)
        elif tuple(idx.shape) != (b, q, self.k):
            raise ValueError(f"idx must have shape {(b, q, self.k)}, got {tuple(idx.shape)}")
        norms = torch.einsum(  # squared norm per point, degree, channel: (b, n, L, c)
            "bnmc,ml->bnlc", feat_src.square(), self.row_to_degree.to(feat_src.dtype)
        )
        best = gather_points(norms, idx).argmax(dim=2)  # (b, q, L, c): which neighbour
        nl = self.lmax + 1
        src = idx.unsqueeze(-1).expand(b, q, self.k, nl * c).gather(2, best.view(b, q, 1, nl * c))
        src = src.view(b, q, nl, c).index_select(2, self.row_degree)  # (b, q, M, c) point index
        src = src + (torch.arange(b, device=src.device) * n).view(b, 1, 1, 1)
        row = torch.arange(m, device=src.device).view(1, 1, m, 1)
        col = torch.arange(c, device=src.device).view(1, 1, 1, c)
        return feat_src.reshape(-1)[(src * m + row) * c + col]  # (b, q, M, c)


class SHUpsample(nn.Module):
    """Interpolate SH features from coarse points to fine points.

    Weights over the k nearest coarse points p of a fine point x are
    softmax_k(1 / (temperature * ||x - p||_2)) (L2 distance; an L1 distance is not rotation-
    invariant). A coincident point (distance < eps) gets (numerically) all the weight.

    forward(xyz_coarse (b, n, 3), feat_coarse (b, n, M, c), xyz_fine (b, q, 3)) -> (b, q, M, c).
    """

    def __init__(self, lmax: int, k: int = 3, temperature: float = 1.0, eps: float = 1e-8) -> None:
        super().__init__()
        _check_k(k)
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got temperature={temperature!r}")
        if not eps > 0:
            raise ValueError(f"eps must be > 0, got eps={eps!r}")
        self.lmax, self.k, self.temperature, self.eps = lmax, k, float(temperature), float(eps)
        self.rep_in = SHLayout(lmax)
        self.rep_out = SHLayout(lmax)

    def extra_repr(self) -> str:
        return f"lmax={self.lmax}, k={self.k}, temperature={self.temperature}"

    def forward(self, xyz_coarse: Tensor, feat_coarse: Tensor, xyz_fine: Tensor) -> Tensor:
        _check_xyz("xyz_coarse", xyz_coarse)
        check_sh_feature("feat_coarse", feat_coarse, self.lmax, tuple(xyz_coarse.shape[:2]))
        idx, dist = knn(xyz_fine, xyz_coarse, self.k)  # (b, q, k)
        logits = 1.0 / (dist.clamp_min(self.eps) * self.temperature)
        w = torch.softmax(logits, dim=-1).to(feat_coarse.dtype)  # (b, q, k)
        nbr = gather_points(feat_coarse, idx)  # (b, q, k, M, c)
        return torch.einsum("bqk,bqkmc->bqmc", w, nbr)
