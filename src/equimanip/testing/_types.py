"""How each kind of tensor transforms under a group element g = (R, t, s).

A type is a small frozen object with `apply(g, x) -> g·x`. Group elements come from
`equimanip.geometry`; SH features need Wigner-D matrices from `equimanip.reps`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from ..geometry import Sim3

__all__ = [
    "TensorType",
    "Invariant",
    "Point",
    "Vector",
    "Direction",
    "VectorFeature",
    "SH",
    "Rotation",
    "Pose",
    "PointCloud",
    "Action",
    "AgentPos",
    "Custom",
]


class TensorType:
    """Base: `apply(g, x)` returns g·x for a single element g (batch shape ())."""

    def apply(self, g: Sim3, x: Tensor) -> Tensor:  # pragma: no cover - interface
        raise NotImplementedError


def _scale_pow(g: Sim3, p: float, x: Tensor) -> Tensor | float:
    return 1.0 if p == 0 else g.scale.to(x.dtype) ** p


def _by_method(name: str, method: str, doc: str) -> type[TensorType]:
    """A frozen dataclass ``name`` (no fields) whose ``apply(g, x)`` is ``g.<method>(x)``."""

    def apply(self: TensorType, g: Sim3, x: Tensor) -> Tensor:
        return getattr(g, method)(x)

    body = {"__doc__": doc, "__module__": __name__, "__qualname__": name, "apply": apply}
    return dataclass(frozen=True)(type(name, (TensorType,), body))


# the types the group element moves with one of its own methods
Point = _by_method("Point", "apply_points", "(..., 3) positions: s R x + t.")
Rotation = _by_method(
    "Rotation", "apply_rotations", "(..., 3, 3) orientations (body -> world): R Q."
)
Pose = _by_method("Pose", "apply_poses", "(..., 4, 4) rigid poses.")
PointCloud = _by_method(
    "PointCloud",
    "apply_point_cloud",
    "(..., n, 3 [+ k]) xyz moved, extra per-point features (rgb) unchanged.",
)
Action = _by_method("Action", "apply_action", "(..., 10) position + 6-D rotation + finger command.")
AgentPos = _by_method(
    "AgentPos", "apply_agent_pos", "(..., 13) position + row-major rotation + finger opening."
)


@dataclass(frozen=True)
class Invariant(TensorType):
    """Unchanged by g (scalars, invariant features, language embeddings)."""

    def apply(self, g: Sim3, x: Tensor) -> Tensor:
        return x


@dataclass(frozen=True)
class Vector(TensorType):
    """(..., 3) free vectors: s^p R v (p = 1: displacements, velocities; p = 0: directions)."""

    scale_power: float = 1.0

    def apply(self, g: Sim3, x: Tensor) -> Tensor:
        return _scale_pow(g, self.scale_power, x) * g.apply_directions(x)


def Direction() -> Vector:  # noqa: N802 - reads as a type
    """(..., 3) unit directions: R d."""
    return Vector(scale_power=0.0)


@dataclass(frozen=True)
class VectorFeature(TensorType):
    """(..., c, 3) vector-neuron channels: s^p R v per channel."""

    scale_power: float = 0.0

    def apply(self, g: Sim3, x: Tensor) -> Tensor:
        return _scale_pow(g, self.scale_power, x) * g.apply_directions(x)


@dataclass(frozen=True)
class SH(TensorType):
    """(..., (lmax+1)**2, c) spherical-harmonic features (degree-major, e3nn basis) on `axis`,
    rotated by the block-diagonal Wigner-D matrix D(R); multiplied by s^p."""

    lmax: int
    axis: int = -2
    scale_power: float = 0.0

    def apply(self, g: Sim3, x: Tensor) -> Tensor:
        from ..reps import wigner_D  # reps sits below testing

        m = (self.lmax + 1) ** 2
        if x.shape[self.axis] != m:
            raise ValueError(
                f"SH(lmax={self.lmax}) expects size {m} on axis {self.axis}, "
                f"got shape {tuple(x.shape)}"
            )
        d = wigner_D(self.lmax, g.rotation.to(x.dtype))  # (m, m)
        y = torch.movedim(x, self.axis, -1) @ d.transpose(-1, -2)
        return _scale_pow(g, self.scale_power, x) * torch.movedim(y, -1, self.axis)


@dataclass(frozen=True)
class Custom(TensorType):
    """Any action given as a function `fn(g, x) -> g·x`."""

    fn: Callable[[Sim3, Tensor], Tensor]

    def apply(self, g: Sim3, x: Tensor) -> Tensor:
        return self.fn(g, x)
