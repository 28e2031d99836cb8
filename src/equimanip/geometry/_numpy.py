"""Numpy counterparts of the geometry helpers, for code that works on numpy arrays (the
simulator, dataset importers): farthest point sampling (a numba kernel) and rotation
conversions. Shapes and conventions as in :mod:`._rotations` (quaternions wxyz unless the name
says otherwise; matrices act on column vectors; 6-D = the first two columns ``[R[:,0], R[:,1]]``).

numba is imported on the first :func:`farthest_point_sampling_np` call, not with the package.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "axis_angle_to_matrix_np",
    "farthest_point_sampling_np",
    "quat_xyzw_to_matrix",
    "rotation_6d_to_matrix_np",
]

# FPS ties: squared distances within this relative gap of the maximum count as equal and the
# smallest index wins, so rounding noise (a transformed scene) does not flip the choice.
_TIE = 1e-9


# --------------------------------------------------------------------------------- rotations
def rotation_6d_to_matrix_np(d6: np.ndarray) -> np.ndarray:
    """(6,) = [R[:, 0], R[:, 1]] -> (3, 3) rotation by Gram-Schmidt (one vector; see
    :func:`~equimanip.geometry.rotation_6d_to_matrix` for batches of tensors)."""
    a, b = d6[:3], d6[3:6]
    x = a / np.linalg.norm(a)
    b = b - x * np.dot(x, b)
    y = b / np.linalg.norm(b)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternion in robosuite's x, y, z, w order -> (..., 3, 3) rotation matrix."""
    import torch

    from ._rotations import quaternion_to_matrix

    q = np.asarray(q, dtype=np.float64)
    wxyz = np.concatenate([q[..., 3:], q[..., :3]], axis=-1)
    return quaternion_to_matrix(torch.from_numpy(wxyz)).numpy()


def axis_angle_to_matrix_np(v: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vector -> (..., 3, 3)."""
    import torch

    from ._rotations import axis_angle_to_matrix

    return axis_angle_to_matrix(torch.from_numpy(np.asarray(v, dtype=np.float64))).numpy()


# -------------------------------------------------------------------- farthest point sampling
def _fps_numpy(p: np.ndarray, k: int, start: int) -> np.ndarray:  # slow reference (no numba)
    md = np.full(p.shape[0], np.inf)
    idx = np.empty(k, np.int64)
    i = start
    for j in range(k):
        idx[j] = i
        d = p - p[i]
        np.minimum(md, np.einsum("ij,ij->i", d, d), out=md)
        i = int(np.flatnonzero(md >= md.max() * (1.0 - _TIE))[0])
    return idx


def _fps_bucket_py(p, k, start, per_cell, tie):  # pragma: no cover - compiled by numba below
    """Exact FPS (same indices as the plain algorithm, near-ties -> smallest index), bucketed.

    Points are binned into a uniform grid; after a new sample at c, a cell can only change if
    the distance from c to the cell's bounding box is below the cell's current maximum of the
    min-distances, so far-away cells are skipped. Indices are those of the plain algorithm.
    """
    n = p.shape[0]
    lo = np.empty(3)
    ext = np.empty(3)
    for a in range(3):
        lo[a] = p[:, a].min()
        ext[a] = max(p[:, a].max() - lo[a], 1e-12)
    g = max(1, int(math.ceil((n / per_cell) ** (1.0 / 3.0))))
    cid = np.empty(n, np.int64)
    for q in range(n):
        c = 0
        for a in range(3):
            v = int((p[q, a] - lo[a]) / ext[a] * g)
            if v >= g:
                v = g - 1
            c = c * g + v
        cid[q] = c
    order = np.argsort(cid, kind="mergesort")
    nc = g * g * g
    cs = np.zeros(nc + 1, np.int64)
    for q in range(n):
        cs[cid[q] + 1] += 1
    for c in range(nc):
        cs[c + 1] += cs[c]
    ps = np.empty((n, 3))
    for q in range(n):
        for a in range(3):
            ps[q, a] = p[order[q], a]
    bmin = np.full((nc, 3), np.inf)
    bmax = np.full((nc, 3), -np.inf)
    for c in range(nc):
        for q in range(cs[c], cs[c + 1]):
            for a in range(3):
                bmin[c, a] = min(bmin[c, a], ps[q, a])
                bmax[c, a] = max(bmax[c, a], ps[q, a])
    md = np.full(n, np.inf)
    cmax = np.full(nc, -1.0)  # max of md in the cell (-1: empty cell)
    for c in range(nc):
        if cs[c + 1] > cs[c]:
            cmax[c] = np.inf
    s = 0
    for q in range(n):
        if order[q] == start:
            s = q
    idx = np.empty(k, np.int64)
    for j in range(k):
        idx[j] = order[s]
        x0 = ps[s, 0]
        y0 = ps[s, 1]
        z0 = ps[s, 2]
        for c in range(nc):
            if cmax[c] < 0.0:
                continue
            d2 = 0.0
            for a in range(3):
                v = ps[s, a]
                if v < bmin[c, a]:
                    d2 += (bmin[c, a] - v) ** 2
                elif v > bmax[c, a]:
                    d2 += (v - bmax[c, a]) ** 2
            if d2 >= cmax[c]:
                continue
            best = -1.0
            for q in range(cs[c], cs[c + 1]):
                dx = ps[q, 0] - x0
                dy = ps[q, 1] - y0
                dz = ps[q, 2] - z0
                d = dx * dx + dy * dy + dz * dz
                if d < md[q]:
                    md[q] = d
                best = max(best, md[q])
            cmax[c] = best
        top = cmax.max()
        thr = top * (1.0 - tie)
        first = n
        for c in range(nc):
            if cmax[c] >= thr:
                for q in range(cs[c], cs[c + 1]):
                    if md[q] >= thr and order[q] < first:
                        first = order[q]
                        s = q
    return idx


_KERNEL: list = []  # [the numba-compiled _fps_bucket_py, or None without numba], on first use


def _fps_bucket():
    """numba compiles the kernel once (cached on disk); without numba: None (the numpy loop)."""
    if not _KERNEL:
        try:
            import numba
        except ImportError:  # pragma: no cover
            _KERNEL.append(None)
        else:
            try:
                _KERNEL.append(numba.njit(cache=True, nogil=True)(_fps_bucket_py))
            except Exception:  # pragma: no cover - no writable cache location: compile per process
                _KERNEL.append(numba.njit(nogil=True)(_fps_bucket_py))
    return _KERNEL[0]


def farthest_point_sampling_np(points: np.ndarray, k: int, *, start: int = 0) -> np.ndarray:
    """Deterministic farthest point sampling: (n, 3) -> (k,) int64 indices, first = ``start``.

    Exactly the greedy algorithm: each next index maximises the distance to those chosen; squared
    distances within a relative 1e-9 of the maximum count as ties, won by the smallest index (so
    the choice is stable under rounding, e.g. of a transformed copy of the cloud). ``k > n``
    repeats the FPS order cyclically. Any frame. Compiled with numba (a ~1-10 s one-time
    compile, cached on disk); without numba a slow numpy loop gives the same indices.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
        raise ValueError(f"points must be (n>0, 3), got {points.shape}")
    if k <= 0:
        raise ValueError(f"k must be > 0, got {k}")
    n = points.shape[0]
    if not 0 <= start < n:
        raise ValueError(f"start must be in [0, {n}), got {start}")
    m = min(k, n)
    kernel = _fps_bucket()
    if kernel is not None:
        idx = kernel(points, m, start, 64, _TIE)
    else:  # pragma: no cover
        idx = _fps_numpy(points, m, start)
    return np.resize(idx, k) if k > n else idx
