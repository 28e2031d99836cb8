"""What every component of ``agent_pos`` and ``action`` is, and the canonicalisation built on it.

THE table (used by the canonicaliser, the normaliser layouts and the tests):

============== ========================= ========== ====================================
tensor         component                 kind       raw indices
============== ========================= ========== ====================================
agent_pos (13) gripper position          position   0, 1, 2
agent_pos      gripper x axis (R[:, 0])  direction  3, 6, 9   (rotation is row-major)
agent_pos      gripper y axis (R[:, 1])  direction  4, 7, 10  (R[:, 2] = x × y is redundant)
agent_pos      finger opening [0, 1]     scalar     12
action (10)    target position           position   0, 1, 2
action         target x axis (R[:, 0])   direction  3, 4, 5
action         target y axis (R[:, 1])   direction  6, 7, 8
action         finger command (±1)       scalar     9
gravity (3)    unit "down" direction     direction  0, 1, 2   (optional observation key)
============== ========================= ========== ====================================

Kinds under a similarity g = (R, t, s) of the whole scene: position ``s R x + t``,
velocity ``s R v``, direction ``R d``, scalar unchanged. Canonicalisation with the centroid
``c`` and scale ``σ`` of the latest observed point cloud: position ``(x - c) / σ``, velocity
``v / σ``, direction and scalar unchanged; the canonical vectors then only rotate with R.

Gravity is observed as a direction (its own key, not part of ``agent_pos``): in ``se3`` / ``sim3``
the benchmark moves gravity with the scene, so it rotates like every other vector and the policy
stays equivariant to the whole scene; it gives the network the "up" that lifting and placing are
defined by. In ``tilt`` the world's gravity does not turn with the workspace: a policy keeps the
guarantee there only without the gravity key, or with ``gravity_obs="workspace"`` (the
workspace's down axis; docs/benchmark.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = [
    "ACTION_COMPONENTS",
    "AGENT_POS_COMPONENTS",
    "KINDS",
    "Component",
    "canonicalize",
    "decanonicalize",
    "normalizer_layout",
    "vectors_of_kind",
]

KINDS = ("position", "velocity", "direction", "scalar")


@dataclass(frozen=True)
class Component:
    name: str
    kind: str
    index: tuple[int, ...]

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"Component {self.name!r}: kind={self.kind!r} not in {KINDS}")
        if self.kind != "scalar" and len(self.index) != 3:
            raise ValueError(
                f"Component {self.name!r}: a {self.kind} needs 3 indices, got index={self.index}"
            )

    @property
    def is_vector(self) -> bool:
        return self.kind != "scalar"


AGENT_POS_COMPONENTS: tuple[Component, ...] = (
    Component("gripper_position", "position", (0, 1, 2)),
    Component("gripper_axis_x", "direction", (3, 6, 9)),
    Component("gripper_axis_y", "direction", (4, 7, 10)),
    Component("finger_opening", "scalar", (12,)),
)
ACTION_COMPONENTS: tuple[Component, ...] = (
    Component("target_position", "position", (0, 1, 2)),
    Component("target_axis_x", "direction", (3, 4, 5)),
    Component("target_axis_y", "direction", (6, 7, 8)),
    Component("finger_command", "scalar", (9,)),
)


def _split(table: tuple[Component, ...]) -> tuple[list[Component], list[Component]]:
    return [c for c in table if c.is_vector], [c for c in table if not c.is_vector]


def normalizer_layout(table: tuple[Component, ...]) -> list[tuple[str, int]]:
    """Normalizer segments of the canonical flat layout (vectors, then scalars): positions and
    velocities share nothing but each gets one isotropic scale ("vector"), directions are
    unchanged, scalars min-max to [-1, 1]."""
    vec, sca = _split(table)
    seg = [("direction" if c.kind == "direction" else "vector", 3) for c in vec]
    return seg + [("scalar", 1) for _ in sca]


def vectors_of_kind(x: Tensor, table: tuple[Component, ...], kind: str) -> Tensor:
    """Raw ``x`` (..., D) -> its components of ``kind`` as vectors (..., n_kind, 3), in table
    order (e.g. the gripper position, or the gripper's axes)."""
    comps = [c for c in table if c.kind == kind]
    if kind == "scalar" or not comps:
        raise ValueError(f"vectors_of_kind: the table has no {kind!r} vectors")
    return torch.stack([x[..., list(c.index)] for c in comps], dim=-2)


def canonicalize(
    x: Tensor, table: tuple[Component, ...], centroid: Tensor, scale: Tensor
) -> tuple[Tensor, Tensor]:
    """Raw world-frame ``x`` (b, ..., D) -> canonical vectors (b, ..., n_vec, 3) and scalars
    (b, ..., n_scalar), with ``centroid`` (b, 3) and ``scale`` (b,); computed in the wider of
    x's and the centroid's dtypes (float64 centroid: the subtraction stays exact far away)."""
    vec, sca = _split(table)
    lead = (x.shape[0],) + (1,) * (x.ndim - 2)
    dtype = torch.promote_types(x.dtype, centroid.dtype)  # a float64 centroid keeps float64
    x = x.to(dtype)
    c = centroid.reshape(*lead, 3).to(dtype)
    s = scale.reshape(*lead, 1).to(dtype)
    out = []
    for comp in vec:
        v = x[..., list(comp.index)]
        if comp.kind == "position":
            v = (v - c) / s
        elif comp.kind == "velocity":
            v = v / s
        out.append(v)
    scalars = x[..., [i for comp in sca for i in comp.index]]
    return torch.stack(out, dim=-2), scalars


def decanonicalize(
    vectors: Tensor,
    scalars: Tensor,
    table: tuple[Component, ...],
    dim: int,
    centroid: Tensor,
    scale: Tensor,
) -> Tensor:
    """Inverse of :func:`canonicalize`: (b, ..., n_vec, 3), (b, ..., n_scalar) -> (b, ..., dim)
    world frame (indices the table does not name are left zero), in the wider of the vectors'
    and the centroid's dtypes."""
    vec, sca = _split(table)
    lead = (vectors.shape[0],) + (1,) * (vectors.ndim - 3)
    dtype = torch.promote_types(vectors.dtype, centroid.dtype)  # world positions in float64
    vectors, scalars = vectors.to(dtype), scalars.to(dtype)
    c = centroid.reshape(*lead, 3).to(dtype)
    s = scale.reshape(*lead, 1).to(dtype)
    out = vectors.new_zeros(*vectors.shape[:-2], dim)
    for j, comp in enumerate(vec):
        v = vectors[..., j, :]
        if comp.kind == "position":
            v = v * s + c
        elif comp.kind == "velocity":
            v = v * s
        out[..., list(comp.index)] = v
    out[..., [i for comp in sca for i in comp.index]] = scalars
    return out
