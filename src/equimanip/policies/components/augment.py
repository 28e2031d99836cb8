"""Rotation augmentation of keyframe batches (EquAct's authors' recipe: small tilts, yaw)."""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import Tensor

from ...geometry import axis_angle_to_matrix

__all__ = ["augment_rotations", "random_tilt_yaw"]


def random_tilt_yaw(
    b: int, tilt_deg: float, yaw_deg: float, *, generator: torch.Generator | None = None
) -> Tensor:
    """(b, 3, 3) float64 rotations ``Rz(yaw) Ry(β) Rx(α)``, α, β ~ U(-tilt, tilt) and
    yaw ~ U(-yaw, yaw) (degrees), one per sample."""
    u = torch.rand(b, 3, generator=generator, dtype=torch.float64) * 2 - 1
    angles = u * torch.tensor([tilt_deg, tilt_deg, yaw_deg], dtype=torch.float64) * math.pi / 180
    axes = torch.eye(3, dtype=torch.float64)
    rx, ry, rz = (axis_angle_to_matrix(axes[i] * angles[:, i : i + 1]) for i in range(3))
    return rz @ ry @ rx


def augment_rotations(
    batch: Mapping[str, Tensor],
    action: Tensor,
    tilt_deg: float,
    yaw_deg: float,
    *,
    generator: torch.Generator | None = None,
) -> tuple[dict[str, Tensor], Tensor]:
    """Each sample's scene and keyframe turned about its latest cloud's centroid.

    ``batch``: ``obs/point_cloud`` (b, t, n, 3[+k]) (only xyz turns), ``obs/agent_pos``
    (b, t, 13), ``obs/gravity`` (b, t, 3) if present; ``action`` (b, 10) keyframes. Returns the
    new batch and action, in their dtypes (the rotation is applied in float64)."""
    pc = batch["obs/point_cloud"]
    b = pc.shape[0]
    r = random_tilt_yaw(b, tilt_deg, yaw_deg, generator=generator).to(pc.device)
    centre = pc[:, -1, :, :3].to(torch.float64).mean(dim=1)  # (b, 3)

    def points(x: Tensor) -> Tensor:  # (b, ..., 3) -> turned about the centre
        shape = (b,) + (1,) * (x.ndim - 2) + (3,)
        y = x.to(torch.float64) - centre.view(shape)
        return (torch.einsum("bij,b...j->b...i", r, y) + centre.view(shape)).to(x.dtype)

    def directions(x: Tensor) -> Tensor:
        return torch.einsum("bij,b...j->b...i", r, x.to(torch.float64)).to(x.dtype)

    out = dict(batch)
    out["obs/point_cloud"] = torch.cat([points(pc[..., :3]), pc[..., 3:]], dim=-1)
    agent = batch["obs/agent_pos"]
    rot = agent[..., 3:12].unflatten(-1, (3, 3)).to(torch.float64)  # row-major
    rot = torch.einsum("bij,b...jk->b...ik", r, rot).flatten(-2).to(agent.dtype)
    out["obs/agent_pos"] = torch.cat([points(agent[..., :3]), rot, agent[..., 12:]], dim=-1)
    if "obs/gravity" in batch:
        out["obs/gravity"] = directions(batch["obs/gravity"])
    turned = torch.cat(
        [points(action[:, :3]), directions(action[:, 3:6]), directions(action[:, 6:9]),
         action[:, 9:]],
        dim=-1,
    )  # fmt: skip
    return out, turned
