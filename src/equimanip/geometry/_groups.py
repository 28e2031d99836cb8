"""Batched group elements of SO(3) ⊂ SE(3) ⊂ SIM(3) and their actions.

An element g = (R, t, s) acts on a point x as g·x = s R x + t, on a direction d as R d, on a
displacement / velocity v as s R v, on a rotation Q as R Q, and leaves scalars unchanged.

Batching rule: g has batch shape `B` (R is (*B, 3, 3), t is (*B, 3), s is (*B,)); it applies to
any tensor whose leading dims start with `B`: a point cloud (*B, n, 3) or a chunk (*B, h, 10)
is moved by the element of its batch index. A single element (B = ()) moves everything.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ._rotations import check_rotation_matrix, random_rotation_matrix, rotation_6d_to_matrix

__all__ = ["Sim3", "SE3", "SO3"]


@dataclass(frozen=True)
class Sim3:
    """A batch of similarity transforms (rotation (*B,3,3), translation (*B,3), scale (*B,))."""

    rotation: Tensor
    translation: Tensor
    scale: Tensor

    def __post_init__(self) -> None:
        r, t, s = self.rotation, self.translation, self.scale
        if r.shape[-2:] != (3, 3):
            raise ValueError(f"rotation must be (..., 3, 3), got {tuple(r.shape)}")
        b = r.shape[:-2]
        if t.shape != (*b, 3):
            raise ValueError(f"translation must be {(*b, 3)}, got {tuple(t.shape)}")
        if s.shape != b:
            raise ValueError(f"scale must be {tuple(b)}, got {tuple(s.shape)}")
        if not torch.isfinite(s).all() or (s <= 0).any():
            raise ValueError(f"scale must be finite and > 0, got {s.flatten()[:4].tolist()}")
        if not torch.isfinite(t).all():
            raise ValueError("translation contains NaN or inf")

    # ------------------------------------------------------------------ construction
    @classmethod
    def create(
        cls,
        rotation: Tensor | None = None,
        translation: Tensor | None = None,
        scale: Tensor | float | None = None,
        *,
        check: bool = True,
    ) -> Sim3:
        """Build from any subset of parts (missing parts are identity); checks R is a rotation."""
        ref = next((x for x in (rotation, translation) if x is not None), None)
        if isinstance(scale, Tensor) and ref is None:
            ref = scale
        dtype = ref.dtype if ref is not None else torch.float64
        device = ref.device if ref is not None else None
        if rotation is None:
            b = (
                translation.shape[:-1]
                if translation is not None
                else (scale.shape if isinstance(scale, Tensor) else ())
            )
            rotation = torch.eye(3, dtype=dtype, device=device).expand(*b, 3, 3).clone()
        rotation = torch.as_tensor(rotation, dtype=dtype, device=device)
        b = rotation.shape[:-2]
        if check:
            check_rotation_matrix(
                rotation, "rotation", atol=1e-4 if dtype == torch.float32 else 1e-8
            )
        if translation is None:
            translation = torch.zeros(*b, 3, dtype=dtype, device=device)
        if scale is None:
            scale = 1.0
        scale = torch.as_tensor(scale, dtype=dtype, device=device)
        if scale.shape != b:
            scale = scale.expand(b).clone()
        return cls(rotation, torch.as_tensor(translation, dtype=dtype, device=device), scale)

    @classmethod
    def identity(cls, *batch: int, dtype=torch.float64, device=None) -> Sim3:
        eye = torch.eye(3, dtype=dtype, device=device).expand(*batch, 3, 3).clone()
        return cls(
            eye,
            torch.zeros(*batch, 3, dtype=dtype, device=device),
            torch.ones(batch, dtype=dtype, device=device),
        )

    @classmethod
    def random(
        cls,
        *batch: int,
        translation_range: float = 0.0,
        scale_range: tuple[float, float] = (1.0, 1.0),
        generator: torch.Generator | None = None,
        dtype=torch.float64,
        device=None,
    ) -> Sim3:
        """Uniform rotation, translation uniform in the cube [-r, r]^3, log-uniform scale."""
        lo, hi = scale_range
        if not (0 < lo <= hi):
            raise ValueError(f"scale_range must satisfy 0 < lo <= hi, got {scale_range}")
        if translation_range < 0:
            raise ValueError(f"translation_range must be >= 0, got {translation_range}")
        r = random_rotation_matrix(*batch, generator=generator, dtype=dtype, device=device)
        u = torch.rand(*batch, 3, generator=generator, dtype=dtype, device=device)
        t = (2 * u - 1) * translation_range
        v = torch.rand(batch, generator=generator, dtype=dtype, device=device)
        s = torch.exp(math.log(lo) + v * (math.log(hi) - math.log(lo)))
        return cls(r, t, s)

    @classmethod
    def from_matrix(cls, m: Tensor) -> Sim3:
        """(..., 4, 4) homogeneous [[sR, t], [0, 1]] -> Sim3."""
        if m.shape[-2:] != (4, 4):
            raise ValueError(f"matrix must be (..., 4, 4), got {tuple(m.shape)}")
        a = m[..., :3, :3]
        s = torch.linalg.det(a).abs() ** (1.0 / 3.0)
        return cls.create(a / s[..., None, None], m[..., :3, 3], s)

    # ------------------------------------------------------------------ group structure
    @property
    def batch_shape(self) -> torch.Size:
        return self.rotation.shape[:-2]

    @property
    def dtype(self) -> torch.dtype:
        return self.rotation.dtype

    def to(self, dtype: torch.dtype | None = None, device=None) -> Sim3:
        return type(self)(
            self.rotation.to(dtype=dtype, device=device),
            self.translation.to(dtype=dtype, device=device),
            self.scale.to(dtype=dtype, device=device),
        )

    def __getitem__(self, idx) -> Sim3:
        return type(self)(self.rotation[idx], self.translation[idx], self.scale[idx])

    def compose(self, other: Sim3) -> Sim3:
        """(self ∘ other)·x = self·(other·x)."""
        r = self.rotation @ other.rotation
        t = self.scale[..., None] * (self.rotation @ other.translation[..., None])[..., 0]
        return _result_type(self, other)(r, t + self.translation, self.scale * other.scale)

    __matmul__ = compose

    def inverse(self) -> Sim3:
        rt = self.rotation.transpose(-1, -2)
        inv_s = 1.0 / self.scale
        t = -inv_s[..., None] * (rt @ self.translation[..., None])[..., 0]
        return type(self)(rt, t, inv_s)

    def as_matrix(self) -> Tensor:
        """(*B, 4, 4) homogeneous matrix [[sR, t], [0, 1]]."""
        m = torch.zeros(*self.batch_shape, 4, 4, dtype=self.dtype, device=self.rotation.device)
        m[..., :3, :3] = self.scale[..., None, None] * self.rotation
        m[..., :3, 3] = self.translation
        m[..., 3, 3] = 1
        return m

    # ------------------------------------------------------------------ actions
    def _expand(self, x: Tensor, trailing: int) -> tuple[Tensor, Tensor, Tensor]:
        """R, t, s reshaped to broadcast against x (*B, *extra, *trailing_dims)."""
        nb = len(self.batch_shape)
        if tuple(x.shape[:nb]) != tuple(self.batch_shape):
            raise ValueError(
                f"tensor of shape {tuple(x.shape)} does not start with the group batch shape "
                f"{tuple(self.batch_shape)}"
            )
        extra = x.ndim - nb - trailing
        if extra < 0:
            raise ValueError(f"tensor of shape {tuple(x.shape)} has too few dims")
        pad = (1,) * extra
        b = tuple(self.batch_shape)
        r = self.rotation.to(x.dtype).reshape(b + pad + (3, 3))
        t = self.translation.to(x.dtype).reshape(b + pad + (3,))
        s = self.scale.to(x.dtype).reshape(b + pad)
        return r, t, s

    def apply_points(self, x: Tensor) -> Tensor:
        """(*B, ..., 3) points -> s R x + t."""
        _last3(x, "points")
        r, t, s = self._expand(x, 1)
        return s[..., None] * (r @ x[..., None])[..., 0] + t

    def apply_vectors(self, v: Tensor) -> Tensor:
        """(*B, ..., 3) displacements / velocities -> s R v (no translation)."""
        _last3(v, "vectors")
        r, _, s = self._expand(v, 1)
        return s[..., None] * (r @ v[..., None])[..., 0]

    def apply_directions(self, d: Tensor) -> Tensor:
        """(*B, ..., 3) directions (unit axes, gravity direction) -> R d."""
        _last3(d, "directions")
        r, _, _ = self._expand(d, 1)
        return (r @ d[..., None])[..., 0]

    def apply_rotations(self, q: Tensor) -> Tensor:
        """(*B, ..., 3, 3) orientations (frame -> world) -> R Q."""
        r, _, _ = self._expand(q, 2)
        return r @ q

    def apply_poses(self, pose: Tensor) -> Tensor:
        """(*B, ..., 4, 4) rigid poses [[Q, p], [0, 1]] -> [[R Q, s R p + t], [0, 1]]."""
        if pose.shape[-2:] != (4, 4):
            raise ValueError(f"poses must be (..., 4, 4), got {tuple(pose.shape)}")
        out = pose.clone()
        out[..., :3, :3] = self.apply_rotations(pose[..., :3, :3])
        out[..., :3, 3] = self.apply_points(pose[..., :3, 3])
        return out

    def apply_point_cloud(self, pc: Tensor) -> Tensor:
        """(*B, ..., n, 3 [+ k]) xyz plus optional per-point features (rgb), features unchanged."""
        if pc.shape[-1] < 3:
            raise ValueError(f"point cloud last dim must be >= 3, got {tuple(pc.shape)}")
        xyz = self.apply_points(pc[..., :3])
        return torch.cat([xyz, pc[..., 3:]], dim=-1) if pc.shape[-1] > 3 else xyz

    def apply_action(self, a: Tensor) -> Tensor:
        """(*B, ..., 10) action = target position (3) + 6-D rotation (6) + finger (1)."""
        if a.shape[-1] != 10:
            raise ValueError(f"action last dim must be 10, got {tuple(a.shape)}")
        pos = self.apply_points(a[..., :3])
        c0 = self.apply_directions(a[..., 3:6])
        c1 = self.apply_directions(a[..., 6:9])
        return torch.cat([pos, c0, c1, a[..., 9:]], dim=-1)

    def apply_agent_pos(self, q: Tensor) -> Tensor:
        """(*B, ..., 13) proprio = position (3) + rotation row-major (9) + opening (1)."""
        if q.shape[-1] != 13:
            raise ValueError(f"agent_pos last dim must be 13, got {tuple(q.shape)}")
        pos = self.apply_points(q[..., :3])
        rot = self.apply_rotations(q[..., 3:12].reshape(*q.shape[:-1], 3, 3))
        return torch.cat([pos, rot.reshape(*q.shape[:-1], 9), q[..., 12:]], dim=-1)


class SE3(Sim3):
    """Rigid motions: scale is one."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not torch.allclose(self.scale, torch.ones_like(self.scale)):
            raise ValueError(f"SE3 scale must be 1, got {self.scale.flatten()[:4].tolist()}")

    @classmethod
    def random(
        cls,
        *batch: int,
        translation_range: float = 1.0,
        generator=None,
        dtype=torch.float64,
        device=None,
    ) -> SE3:  # type: ignore[override]
        g = Sim3.random(
            *batch,
            translation_range=translation_range,
            generator=generator,
            dtype=dtype,
            device=device,
        )
        return cls(g.rotation, g.translation, torch.ones_like(g.scale))


class SO3(SE3):
    """Rotations about the origin."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.translation.abs().max() > 0 if self.translation.numel() else False:
            raise ValueError("SO3 translation must be zero")

    @classmethod
    def random(cls, *batch: int, generator=None, dtype=torch.float64, device=None) -> SO3:  # type: ignore[override]
        r = random_rotation_matrix(*batch, generator=generator, dtype=dtype, device=device)
        return cls(
            r,
            torch.zeros(*batch, 3, dtype=dtype, device=device),
            torch.ones(batch, dtype=dtype, device=device),
        )

    @classmethod
    def from_rotation_6d(cls, d6: Tensor) -> SO3:
        r = rotation_6d_to_matrix(d6)
        return cls(
            r,
            torch.zeros(*r.shape[:-2], 3, dtype=r.dtype, device=r.device),
            torch.ones(r.shape[:-2], dtype=r.dtype, device=r.device),
        )


def _result_type(a: Sim3, b: Sim3) -> type[Sim3]:
    for cls in (SO3, SE3):
        if isinstance(a, cls) and isinstance(b, cls):
            return cls
    return Sim3


def _last3(x: Tensor, name: str) -> None:
    if x.shape[-1] != 3:
        raise ValueError(f"{name} must have last dim 3, got shape {tuple(x.shape)}")
