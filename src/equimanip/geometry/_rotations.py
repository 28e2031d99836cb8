"""Rotation conversions. Quaternions are (w, x, y, z); matrices act on column vectors.

Shapes: every function is batched over leading dims `...`.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _check_last(x: Tensor, shape: tuple[int, ...], name: str) -> None:
    if tuple(x.shape[-len(shape) :]) != shape:
        raise ValueError(f"{name} must have trailing shape {shape}, got {tuple(x.shape)}")


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """(..., 4) wxyz (normalised here) -> (..., 3, 3)."""
    _check_last(q, (4,), "q")
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    m = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )  # fmt: skip
    return m.reshape(*q.shape[:-1], 3, 3)


def matrix_to_quaternion(m: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 4) wxyz with w >= 0 (numerically stable branch per element)."""
    _check_last(m, (3, 3), "m")
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # four candidate |components|; pick the largest for a well-conditioned division
    t = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1
    )
    r = torch.sqrt(t.clamp_min(1e-30))  # r_i = 2 |q_i|
    d21 = m[..., 2, 1] - m[..., 1, 2]
    d02 = m[..., 0, 2] - m[..., 2, 0]
    d10 = m[..., 1, 0] - m[..., 0, 1]
    s01 = m[..., 0, 1] + m[..., 1, 0]
    s02 = m[..., 0, 2] + m[..., 2, 0]
    s12 = m[..., 1, 2] + m[..., 2, 1]
    cands = torch.stack(
        [
            torch.stack([r[..., 0] ** 2, d21, d02, d10], -1) / (2 * r[..., 0:1]),
            torch.stack([d21, r[..., 1] ** 2, s01, s02], -1) / (2 * r[..., 1:2]),
            torch.stack([d02, s01, r[..., 2] ** 2, s12], -1) / (2 * r[..., 2:3]),
            torch.stack([d10, s02, s12, r[..., 3] ** 2], -1) / (2 * r[..., 3:4]),
        ],
        -2,
    )  # (..., 4 candidates, 4)
    idx = t.argmax(-1)
    q = torch.gather(cands, -2, idx[..., None, None].expand(*idx.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def axis_angle_to_matrix(v: Tensor) -> Tensor:
    """(..., 3) rotation vector (axis * angle, radians) -> (..., 3, 3), Rodrigues' formula."""
    _check_last(v, (3,), "axis_angle")
    theta = v.norm(dim=-1, keepdim=True)[..., None]  # (..., 1, 1)
    k = skew(v)
    small = theta < 1e-6
    theta_safe = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1 - theta**2 / 6, torch.sin(theta_safe) / theta_safe)
    b = torch.where(small, 0.5 - theta**2 / 24, (1 - torch.cos(theta_safe)) / theta_safe**2)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand(k.shape)
    return eye + a * k + b * (k @ k)


def matrix_to_axis_angle(m: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 3) rotation vector with angle in [0, pi] (via the quaternion)."""
    q = matrix_to_quaternion(m)
    w, xyz = q[..., :1], q[..., 1:]
    s = xyz.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(s, w)
    scale = torch.where(s < 1e-8, 2.0 / w.clamp_min(1e-8), angle / s.clamp_min(1e-30))
    return xyz * scale


def matrix_to_rotation_6d(m: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 6) = [R[:, 0], R[:, 1]] (first two columns, Zhou et al. 2019)."""
    _check_last(m, (3, 3), "m")
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def rotation_6d_to_matrix(d6: Tensor) -> Tensor:
    """(..., 6) two column vectors -> (..., 3, 3) by Gram-Schmidt. Equivariant: R(Q·d) = Q R(d)."""
    _check_last(d6, (6,), "rotation_6d")
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def skew(v: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3) with skew(v) @ u = v x u."""
    _check_last(v, (3,), "v")
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(*v.shape[:-1], 3, 3)


def geodesic_angle(r1: Tensor, r2: Tensor) -> Tensor:
    """(..., 3, 3), (..., 3, 3) -> (...) angle of r1^T r2 in [0, pi] (atan2 form: stable)."""
    rel = r1.transpose(-1, -2) @ r2
    tr = rel[..., 0, 0] + rel[..., 1, 1] + rel[..., 2, 2]
    axis = torch.stack(
        [
            rel[..., 2, 1] - rel[..., 1, 2],
            rel[..., 0, 2] - rel[..., 2, 0],
            rel[..., 1, 0] - rel[..., 0, 1],
        ],
        -1,
    )
    return torch.atan2(axis.norm(dim=-1), tr - 1)


def random_rotation_matrix(
    *shape: int, generator: torch.Generator | None = None, dtype=torch.float64, device=None
) -> Tensor:
    """Uniform (Haar) rotations (*shape, 3, 3) from normalised Gaussian quaternions."""
    q = torch.randn(*shape, 4, generator=generator, dtype=dtype, device=device)
    return quaternion_to_matrix(q)


def check_rotation_matrix(r: Tensor, name: str = "rotation", atol: float = 1e-5) -> None:
    """Raise ValueError unless r (..., 3, 3) is orthonormal with determinant +1."""
    _check_last(r, (3, 3), name)
    if not torch.isfinite(r).all():
        raise ValueError(f"{name} contains NaN or inf")
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    err = (r.transpose(-1, -2) @ r - eye).abs().amax().item() if r.numel() else 0.0
    if err > atol:
        raise ValueError(f"{name} is not orthonormal: max |R^T R - I| = {err:.3g} > {atol}")
    det = torch.linalg.det(r)
    if r.numel() and (det < 0).any():
        raise ValueError(
            f"{name} has determinant {det.min().item():.3g}: a reflection, not a rotation"
        )
