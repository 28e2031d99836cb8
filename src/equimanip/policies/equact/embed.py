"""EquAct's input embedding: the cloud in the scene's own frame, virtual gripper points, the
per-point l <= 1 inputs.

    cloud x (b, n, 3) world ── centroid c, spread s (float64) ── scale σ = s / ref_spread
    crop: the ball |x - c| <= crop_radius · s (points outside become copies of the point
          nearest c), farthest-point sampling to n_points, from canonical (x - c) / σ (float64)
    virtual gripper points: the TCP, then up its approach axis every virtual_spacing
    points (b, S0, 3) = [virtual points, sampled cloud], S0 = virtual_points + n_points

Per-point inputs (b, S0, 4, c_in), rows = SH degrees 0 (row 0) and 1 (rows 1-3 = x, y, z):

    l = 0  1, is_virtual, opening (2 o - 1, virtual points), rgb (3, cloud points, when
           observed), one-hot virtual index (when more than one)
    l = 1  x (canonical position), tcp - x, gravity (when observed), gripper axes x, y, z
           (virtual points)

Everything here is a function of distances, the cloud's centroid and spread, the gripper pose
and gravity: under a similarity g = (R, t, s) of the scene the sampled indices are the same,
the canonical points and l = 1 inputs rotate by R, the l = 0 inputs do not change. The crop is
a ball around the centroid with a radius relative to the spread, never a world-axis box.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ...geometry import rotation_6d_to_matrix
from ...nn import farthest_point_sampling, fps_tie_rtol, gather_points

__all__ = ["Scene", "SceneEmbedding", "crop_and_sample", "gripper_rotation"]


@dataclass
class Scene:
    """One batch of scenes in canonical coordinates (see the module docstring).

    centre (b, 3) float64 world: the cloud's centroid; scale (b,) float64 dimensionless;
    gripper (b, 3, 3) float64: the latest gripper rotation (world, orthonormalized);
    frame (b, 3, 3) float64: the frame of the candidate lattices and the rotation grid
    (``gripper``, or the identity for ``grid_frame="world"``); xyz (b, S0, 3) float64 canonical;
    feat (b, S0, 4, c_in) the network's dtype; tcp (b, 3) float64 canonical; tie_rtol: the
    farthest-point samplings' tie tolerance, from the observed cloud's dtype (float32 clouds
    promoted to float64 keep float32's rounding: a moved scene's near-ties differ by that);
    colour (b, S0, 3) float64, the points' colours (zero on the virtual points), or None when
    the policy does not observe them.
    """

    centre: Tensor
    scale: Tensor
    gripper: Tensor
    frame: Tensor
    xyz: Tensor
    feat: Tensor
    tcp: Tensor
    tie_rtol: float
    colour: Tensor | None

    def to_world(self, x: Tensor) -> Tensor:
        """Canonical (b, q, 3) -> world (b, q, 3), float64."""
        return self.centre[:, None] + self.scale[:, None, None] * x.to(torch.float64)

    def to_canonical(self, x: Tensor) -> Tensor:
        """World (b, q, 3) -> canonical (b, q, 3), float64."""
        return (x.to(torch.float64) - self.centre[:, None]) / self.scale[:, None, None]


def gripper_rotation(agent: Tensor) -> Tensor:
    """agent_pos (b, 13) -> the gripper rotation (b, 3, 3) float64, Gram-Schmidt of its x and y
    axes (float32 observations are orthonormal to ~1e-7 only); it rotates with the scene."""
    r = agent[:, 3:12].to(torch.float64).reshape(-1, 3, 3)
    return rotation_6d_to_matrix(torch.cat([r[..., 0], r[..., 1]], dim=-1))


def crop_and_sample(
    points: Tensor, radius: float | Tensor, m: int, tie_rtol: float | None = None
) -> Tensor:
    """Indices (b, m) into ``points`` (b, n, 3) (canonical, centred on the cloud's centroid):
    farthest-point samples of the points within ``radius`` of the origin (radius <= 0: all).

    Points outside the ball are replaced by the point nearest the origin (always inside), so
    the shape stays fixed and a cropped point is never sampled unless fewer than m are inside
    (then copies of that point fill up, and every copy is an exact duplicate). ``tie_rtol``:
    :func:`~equimanip.nn.farthest_point_sampling`'s."""
    b, n, _ = points.shape
    ar = torch.arange(n, device=points.device).expand(b, n)
    if isinstance(radius, Tensor) or radius > 0:
        d = points.norm(dim=-1)  # (b, n)
        keep = d <= radius
        nearest = d.argmin(dim=1, keepdim=True)  # (b, 1)
        ar = torch.where(keep, ar, nearest)
    sel = farthest_point_sampling(gather_points(points, ar), m, tie_rtol=tie_rtol)  # into ar
    return ar.gather(1, sel)


class SceneEmbedding(nn.Module):
    """Observations -> :class:`Scene` (module docstring). No parameters.

    forward(points (b, n, 3) world, agent (b, 13) world, gravity (b, 3) unit or None,
    rgb (b, n, 3) or None, ref_spread () float64, dtype) -> Scene
    """

    def __init__(
        self,
        *,
        n_points: int,
        crop_radius: float,
        virtual_points: int,
        virtual_spacing: float,
        gravity: bool,
        rgb: bool,
        grid_frame: str = "gripper",
        world_axes: bool = False,
    ) -> None:
        super().__init__()
        self.n_points, self.crop_radius = n_points, float(crop_radius)
        self.virtual_points, self.virtual_spacing = virtual_points, float(virtual_spacing)
        self.gravity, self.rgb, self.grid_frame = gravity, rgb, grid_frame
        self.world_axes = world_axes
        v = virtual_points
        self.n_scalars = 3 + 3 * rgb + (v if v > 1 else 0)
        self.n_vectors = 2 + int(gravity) + 3 + 3 * int(world_axes)
        self.c_in = max(self.n_scalars, self.n_vectors)

    def extra_repr(self) -> str:
        return (
            f"n_points={self.n_points}, crop_radius={self.crop_radius}, "
            f"virtual_points={self.virtual_points}, c_in={self.c_in}"
        )

    def forward(
        self,
        points: Tensor,
        agent: Tensor,
        gravity: Tensor | None,
        rgb: Tensor | None,
        centroid: Tensor,
        spread: Tensor,
        ref_spread: Tensor,
        dtype: torch.dtype,
    ) -> Scene:
        """``centroid`` (b, 3) / ``spread`` (b,) float64 of ``points`` (from the input check)."""
        b = points.shape[0]
        f64 = torch.float64
        scale = spread / ref_spread.to(f64)  # (b,)
        cloud = (points.to(f64) - centroid[:, None]) / scale[:, None, None]  # (b, n, 3)
        radius = self.crop_radius * ref_spread.to(f64) if self.crop_radius > 0 else 0.0
        tie_rtol = fps_tie_rtol(points.dtype)  # the observation's precision, not float64's
        idx = crop_and_sample(cloud, radius, self.n_points, tie_rtol)  # (b, N)
        cloud = gather_points(cloud, idx)

        rot = gripper_rotation(agent)  # (b, 3, 3)
        tcp = (agent[:, :3].to(f64) - centroid) / scale[:, None]  # (b, 3)
        v = self.virtual_points
        up = -rot[..., 2]  # away from the fingers, along the approach axis
        steps = torch.arange(v, dtype=f64, device=points.device) * self.virtual_spacing
        virtual = tcp[:, None] + steps[None, :, None] * up[:, None]  # (b, v, 3)
        xyz = torch.cat([virtual, cloud], dim=1)  # (b, S0, 3)
        s0 = xyz.shape[1]

        is_virtual = torch.zeros(b, s0, dtype=f64, device=points.device)
        is_virtual[:, :v] = 1.0
        opening = (2.0 * agent[:, 12:13].to(f64) - 1.0) * is_virtual  # (b, S0)
        scalars = [torch.ones_like(is_virtual), is_virtual, opening]
        colour = None
        if self.rgb:
            colour = gather_points(rgb.to(f64), idx)  # (b, N, 3)
            colour = torch.cat([colour.new_zeros(b, v, 3), colour], dim=1)  # (b, S0, 3)
            scalars += list(colour.unbind(-1))
        if v > 1:
            one_hot = torch.eye(v, dtype=f64, device=points.device)  # (v, v)
            pad = one_hot.new_zeros(s0 - v, v)
            scalars += list(torch.cat([one_hot, pad], 0).expand(b, s0, v).unbind(-1))
        vectors = [xyz, tcp[:, None] - xyz]  # (b, S0, 3) each
        if self.gravity:
            vectors.append(gravity.to(f64)[:, None].expand(b, s0, 3))
        mask = is_virtual[..., None]
        vectors += [rot[:, None, :, i] * mask for i in range(3)]  # axes on virtual points only
        if self.world_axes:  # the "no equ." ablation: world directions, the same in any scene
            eye = torch.eye(3, dtype=f64, device=points.device)
            vectors += [eye[i].expand(b, s0, 3) for i in range(3)]
        feat = xyz.new_zeros(b, s0, 4, self.c_in)
        feat[:, :, 0, : len(scalars)] = torch.stack(scalars, dim=-1)
        feat[:, :, 1:, : len(vectors)] = torch.stack(vectors, dim=-1)
        frame = rot if self.grid_frame == "gripper" else torch.eye(3, dtype=f64).expand(b, 3, 3)
        return Scene(
            centre=centroid,
            scale=scale,
            gripper=rot,
            frame=frame,
            xyz=xyz,
            feat=feat.to(dtype),
            tcp=tcp,
            tie_rtol=tie_rtol,
            colour=colour,
        )
