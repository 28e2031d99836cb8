"""Whole-policy equivariance: feed g·obs, compare with g·action, measured in the original scene.

A policy is equivariant to a group when ``predict_action(g·obs, same seed) = g·predict_action(obs)``
(stochastic samplers draw their noise in a frame that moves with the scene, so the same seed
gives the same chunk up to g). Errors are measured after mapping the moved prediction back with
g⁻¹, in float64: relative to the original chunk (a translation of 1 km would otherwise make any
error look small next to the 1 km positions), and as the worst position error in metres.

The observations are float64 by default (world coordinates as a simulator or a robot gives them);
the policy keeps its own dtype (float32) and must centre in float64 before casting.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor

from equimanip.geometry import Sim3
from equimanip.testing import AgentPos, Direction, Invariant, PointCloud, random_group_elements

__all__ = ["OBS_TYPES", "PolicyEquivariance", "policy_equivariance_error"]

# how a scene motion acts on each observation key a policy may read
OBS_TYPES = {
    "point_cloud": PointCloud(),
    "agent_pos": AgentPos(),
    "gravity": Direction(),
    "point_rgb": Invariant(),
    "wrist_rgb": Invariant(),  # the camera rides on the gripper: its image does not change
}


@dataclass(frozen=True)
class PolicyEquivariance:
    """Worst errors over the group elements tried (see the module docstring)."""

    relative: float  # ‖g⁻¹·f(g·obs) − f(obs)‖ / ‖f(obs)‖ (Frobenius)
    relative_max: float  # max-abs ratio of the same
    position_m: float  # worst |Δ position| of any action step, original scene, metres
    n_elements: int

    def ok(self, tol: float = 1e-5, position_tol_m: float = 1e-4) -> bool:
        return max(self.relative, self.relative_max) <= tol and self.position_m <= position_tol_m


def _key(obs: Mapping[str, Tensor], k: str) -> str:
    return f"obs/{k}" if f"obs/{k}" in obs else k


def transform_obs(g: Sim3, obs: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """g·obs for every key of ``OBS_TYPES`` the mapping holds (others unchanged), computed in
    float64 and returned in each value's dtype."""
    out = dict(obs)
    g = g.to(torch.float64)
    for name, kind in OBS_TYPES.items():
        k = _key(obs, name)
        if k in obs:
            x = obs[k]
            out[k] = kind.apply(g, x.to(torch.float64)).to(x.dtype) if x.is_floating_point() else x
    return out


@torch.no_grad()
def policy_equivariance_error(
    policy: torch.nn.Module,
    obs: Mapping[str, Tensor],
    *,
    group: str = "sim3",
    n_elements: int = 4,
    seed: int = 0,
    sample_seed: int = 7,
    translation_range: float = 1.0,
    scale_range: tuple[float, float] = (0.5, 2.0),
) -> PolicyEquivariance:
    """Measure ``policy.predict_action`` against random elements of ``group``.

    Args:
        policy: anything with ``predict_action(obs, generator) -> (b, horizon, 10)`` world frame.
        obs: ``{key or obs/key: (b, n_obs_steps, ...)}`` world frame, any float dtype.
        translation_range, scale_range: size of the elements (1e3 m and (0.01, 100) put the
            scene far from the origin and at extreme scales).
    """

    def act(o: Mapping[str, Tensor]) -> Tensor:
        gen = torch.Generator().manual_seed(sample_seed)  # the same noise for obs and g·obs
        return policy.predict_action(o, gen).to(torch.float64)

    y = act(obs)
    if not bool(torch.isfinite(y).all()) or float(y.norm()) == 0.0:
        raise AssertionError("the policy's action is not finite or identically zero")
    rel = rel_max = pos = 0.0
    elements = random_group_elements(
        group, n_elements, seed=seed, translation_range=translation_range, scale_range=scale_range
    )
    for g in elements:
        back = g.inverse().apply_action(act(transform_obs(g, obs)))
        diff = back - y
        rel = max(rel, float(diff.norm() / y.norm()))
        rel_max = max(rel_max, float(diff.abs().max() / y.abs().max()))
        pos = max(pos, float(diff[..., :3].norm(dim=-1).max()))
    if rel != rel or pos != pos:  # NaN
        rel = rel_max = pos = float("inf")
    return PolicyEquivariance(rel, rel_max, pos, n_elements)
