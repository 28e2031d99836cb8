"""Point-cloud operations in pure torch: farthest-point sampling, kNN, gathers.

All functions are batched over a leading `b` and work on any float dtype and device.
Shape letters: `b` batch, `n` source points, `q` query points, `k` neighbours, `m` samples.
Coordinates may be in any frame, as long as queries and sources share it; every result depends
only on pairwise Euclidean distances, each computed from a coordinate difference (never from
‖p‖² − 2 q·p, which cancels far from the origin), so it is invariant (indices) or equivariant
(gathered values) under rigid motions of that frame, up to exact distance ties, in float32 too.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "evenly_spaced",
    "evenly_spaced_indices",
    "farthest_point_sampling",
    "fps_tie_rtol",
    "gather_points",
    "knn",
]

# farthest-point sampling: relative tolerance of a tie per dtype (see its docstring)
_FPS_TIE_RTOL = {torch.float64: 1e-9, torch.float32: 1e-4}
_KNN_CHUNK_ELEMENTS = 1 << 22  # bound on the (b, q_chunk, n) distance block held at once


def _check_xyz(name: str, xyz: Tensor) -> None:
    if not isinstance(xyz, Tensor):
        raise ValueError(f"{name} must be a tensor, got {type(xyz).__name__}")
    if xyz.dim() != 3 or xyz.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (b, n, 3), got {tuple(xyz.shape)}")
    if not xyz.is_floating_point():
        raise ValueError(f"{name} must be a float tensor, got dtype {xyz.dtype}")
    check_finite(name, xyz)


def check_finite(name: str, x: Tensor) -> None:
    """ValueError naming `name` if `x` holds NaN or inf (one reduction in the common case;
    skipped while `torch.compile` traces)."""
    if torch.compiler.is_compiling():
        return
    if not bool(torch.isfinite(x.sum())) and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or inf values")


def fps_tie_rtol(dtype: torch.dtype) -> float:
    """The tie tolerance of :func:`farthest_point_sampling` for points known to ``dtype``'s
    precision: pass the *observation's* dtype when float32 points were promoted to float64
    (their rounding, not float64's, decides which distances are really equal)."""
    return _FPS_TIE_RTOL.get(dtype, 1e-2)


def farthest_point_sampling(
    xyz: Tensor,
    m: int,
    *,
    start: str | torch.Generator = "first",
    generator: torch.Generator | None = None,
    tie_rtol: float | None = None,
) -> Tensor:
    """Batched farthest-point sampling.

    Args:
        xyz: (b, n, 3) points (any frame).
        m: number of samples, 1 <= m <= n.
        start: "first" starts every batch element at index 0 (deterministic: the result depends
            only on the point order and pairwise distances, so it commutes with rigid motions);
            "random" (or a `torch.Generator`) draws the start index uniformly per batch element.
        generator: generator for `start="random"`.
        tie_rtol: squared distances within this relative tolerance of the largest count as a
            tie, and a tie goes to the lowest index. A regular point pattern (a ray-cast depth
            image, a grid) has many exact ties that a rotated copy of the same points breaks
            by rounding, in another order: without a tolerance the samples of a moved scene
            differ. Default (None): 1e-9 in float64, 1e-4 in float32, 1e-2 otherwise — far
            above the rounding of the distances, far below any real difference; 0: exact
            maxima only.

    Returns:
        (b, m) int64 indices into n; sample 0 is the start, sample i maximises the distance to
        samples 0..i-1 (ties within ``tie_rtol`` go to the lowest index).
    """
    _check_xyz("xyz", xyz)
    b, n, _ = xyz.shape
    if not isinstance(m, int) or isinstance(m, bool) or m < 1 or m > n:
        raise ValueError(f"m must be an int with 1 <= m <= n; got m={m!r}, n={n}")
    if isinstance(start, torch.Generator):
        generator, start = start, "random"
    if start == "first":
        cur = torch.zeros(b, dtype=torch.long, device=xyz.device)
    elif start == "random":
        cur = torch.randint(n, (b,), generator=generator, device="cpu").to(xyz.device)
    else:
        raise ValueError(f"start must be 'first', 'random' or a torch.Generator, got {start!r}")
    if tie_rtol is None:
        tie_rtol = fps_tie_rtol(xyz.dtype)
    if not (0.0 <= tie_rtol < 1.0):
        raise ValueError(f"tie_rtol must be in [0, 1); got {tie_rtol!r}")
    idx = torch.empty(b, m, dtype=torch.long, device=xyz.device)
    min_d2 = torch.full((b, n), float("inf"), dtype=xyz.dtype, device=xyz.device)
    ar = torch.arange(b, device=xyz.device)
    for i in range(m):  # sequential by definition; each step is O(b n)
        idx[:, i] = cur
        d2 = (xyz - xyz[ar, cur].unsqueeze(1)).square().sum(-1)  # (b, n)
        min_d2 = torch.minimum(min_d2, d2)
        if tie_rtol > 0.0:  # the first index within the tolerance of the maximum
            near = min_d2 >= min_d2.amax(-1, keepdim=True) * (1.0 - tie_rtol)
            cur = near.to(torch.uint8).argmax(-1)
        else:
            cur = min_d2.argmax(-1)
    return idx


def knn(query: Tensor, source: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """k nearest source points of every query point (Euclidean), nearest first.

    Distances are computed from coordinate differences (`torch.cdist` without its matrix-product
    shortcut), in chunks of queries (bounded memory). The shortcut ranks by ‖p‖² − 2 q·p, which
    cancels in float32 once the cloud sits far from the origin (after a 1e3 m translation it
    changed 80-100% of the neighbour sets); a difference of two nearby floats is exact, so the
    ranking here depends only on the cloud's own geometry, wherever it is.

    Args:
        query: (b, q, 3) query points; source: (b, n, 3) source points, same frame; both any
            float dtype (the higher of the two is used: float64 coordinates stay float64).
        k: neighbours per query, 1 <= k <= n.

    Returns:
        idx (b, q, k) int64 into n, dist (b, q, k) L2 distances (ascending; ties to the lower
        index), in the coordinates' dtype.
    """
    _check_xyz("query", query)
    _check_xyz("source", source)
    if query.shape[0] != source.shape[0]:
        raise ValueError(
            f"query and source batch sizes differ: {tuple(query.shape)} vs {tuple(source.shape)}"
        )
    b, q, _ = query.shape
    n = source.shape[1]
    if not isinstance(k, int) or isinstance(k, bool) or k < 1 or k > n:
        raise ValueError(f"k must be an int with 1 <= k <= n (source points); got k={k!r}, n={n}")
    dtype = torch.promote_types(query.dtype, source.dtype)
    query, source = query.to(dtype), source.to(dtype)
    chunk = max(1, _KNN_CHUNK_ELEMENTS // max(1, b * n))
    parts = []
    for s in range(0, q, chunk):
        d = torch.cdist(
            query[:, s : s + chunk], source, compute_mode="donot_use_mm_for_euclid_dist"
        )  # (b, qc, n) from differences
        parts.append(d.topk(k, dim=-1, largest=False, sorted=True).indices)
    idx = torch.cat(parts, dim=1)  # (b, q, k)
    nbr = gather_points(source, idx)  # (b, q, k, 3)
    dist = (nbr - query.unsqueeze(2)).square().sum(-1).sqrt()  # differentiable in the points
    dist, order = dist.sort(dim=-1, stable=True)  # topk does not promise the order of ties
    idx = idx.gather(-1, order)
    return idx, dist


def evenly_spaced_indices(n: int, m: int, device: torch.device | None = None) -> Tensor:
    """(m,) int64: m evenly spaced indices into n (rounded, increasing; all n when m >= n)."""
    if m >= n:
        return torch.arange(n, device=device)
    return torch.linspace(0, n - 1, m, device=device).round().long()


def subset_indices(
    b: int, n: int, m: int, *, random: bool = False, device: torch.device | None = None
) -> Tensor:
    """(b, m') int64, m' = min(m, n) (all n when m is 0): the points of each of b clouds of n
    a network reads. ``random=False``: m' evenly spaced indices, the same for every sample;
    ``random=True``: each sample its own m' distinct indices in a random order (a training
    augmentation). Neither looks at the coordinates, so a symmetry stays exact."""
    k = min(m, n) if m else n
    if random:
        return torch.rand(b, n, device=device).argsort(dim=1)[:, :k]
    return evenly_spaced_indices(n, k, device=device).expand(b, k)


def evenly_spaced(x: Tensor, m: int | None) -> Tensor:
    """(..., n, d) -> (..., m, d): the points at m evenly spaced indices (rounded) when
    n > m > 0, else ``x`` itself (a cheap, deterministic subsample that keeps point order)."""
    n = x.shape[-2]
    if not m or n <= m:
        return x
    return x.index_select(-2, evenly_spaced_indices(n, m, device=x.device))


def gather_points(x: Tensor, idx: Tensor) -> Tensor:
    """Per-batch gather along the point axis.

    Args:
        x: (b, n, *f) per-point values; idx: (b, *s) int64 indices into n.

    Returns:
        (b, *s, *f) with out[i, j...] = x[i, idx[i, j...]].
    """
    if x.dim() < 2:
        raise ValueError(f"x must have shape (b, n, ...), got {tuple(x.shape)}")
    if idx.dim() < 1 or idx.shape[0] != x.shape[0]:
        raise ValueError(
            f"idx must have shape (b, ...) with b={x.shape[0]}, got {tuple(idx.shape)}"
        )
    b, n = x.shape[:2]
    feat = x.shape[2:]
    offset = (torch.arange(b, device=idx.device) * n).view(b, *([1] * (idx.dim() - 1)))
    flat = x.reshape(b * n, *feat)
    out = flat.index_select(0, (idx + offset).reshape(-1))
    return out.view(*idx.shape, *feat)
