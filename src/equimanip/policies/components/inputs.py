"""Input checks every family shares: an observation tensor of the right shape, finite tensors,
a point cloud's centroid and spread, and the unit direction of gravity; and
:class:`PointCloudInputs`, the mixin that says which points of an observed cloud a network
reads and which optional keys (gravity, point colours) a policy observes.

They name the offending batch key and value (a NaN, an empty or degenerate cloud) before any
layer sees it. The centroid and spread are computed in float64, so world coordinates far from
the origin keep their precision (the networks see the cloud only after centring).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from ...nn import evenly_spaced, subset_indices

__all__ = [
    "PointCloudInputs",
    "check_finite",
    "check_keyframe_action",
    "check_point_cloud",
    "observation",
    "unit_gravity",
]

# A cloud is degenerate when its mean distance to its centroid is at most the rounding noise of
# its own coordinates (this many units in the last place of the largest coordinate, in the dtype
# the caller gave), or below 1e-9 m: its scale cannot be inverted. Relative to the cloud's
# precision, not to its distance from the origin: in float64 a 1 mm cloud 1 km away is fine.
_ULPS_DEGENERATE = 16
_ABS_DEGENERATE = 1e-9


def check_finite(x: Tensor, key: str) -> None:
    """ValueError naming batch key ``key`` if ``x`` holds NaN or inf; skipped while
    ``torch.compile`` traces (a data-dependent branch would break the graph)."""
    if torch.compiler.is_compiling():
        return
    if bool(torch.isnan(x).any()):
        raise ValueError(f"NaN in batch key {key!r}")
    if bool(torch.isinf(x).any()):
        raise ValueError(f"inf in batch key {key!r}")


def check_point_cloud(points: Tensor, k: int, name: str = "point_cloud") -> tuple[Tensor, Tensor]:
    """Validate ``(b, n, 3)`` points; return their centroid ``(b, 3)`` and mean spread ``(b,)``,
    both computed and returned in float64 (world coordinates far from the origin keep their
    precision; the network sees them only after centring).

    ValueError (naming ``name`` and the value) on a wrong shape, NaN/inf, fewer than ``k + 1``
    points, or a degenerate cloud whose spread is within the rounding noise of its coordinates
    (all points identical, or a float32 cloud too small for its distance from the origin).
    """
    if not isinstance(points, Tensor) or points.ndim != 3 or points.shape[-1] != 3:
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise ValueError(f"{name} must be (b, n, 3) xyz, got {shape}")
    if not points.is_floating_point():
        raise ValueError(f"{name} must be a float tensor, got dtype {points.dtype}")
    n = points.shape[1]
    if n < k + 1:
        raise ValueError(f"{name} has n={n} points, fewer than k + 1 = {k + 1} (k={k} neighbours)")
    check_finite(points, name)
    given = points.dtype
    eps = torch.finfo(given).eps  # the precision the caller's coordinates carry
    points = points.to(torch.float64)
    centroid = points.mean(dim=1)  # (b, 3)
    spread = (points - centroid[:, None]).norm(dim=-1).mean(dim=1)  # (b,)
    if torch.compiler.is_compiling():  # as check_finite: no data-dependent branch in the graph
        return centroid, spread
    noise = _ULPS_DEGENERATE * eps * points.abs().amax(dim=(1, 2))  # (b,)
    floor = torch.clamp_min(noise, _ABS_DEGENERATE)
    bad = spread <= floor
    if bool(bad.any()):
        i = int(bad.nonzero()[0, 0])
        hint = (
            " (all points identical?)"
            if float(spread[i]) <= _ABS_DEGENERATE
            else f"; its {str(given).replace('torch.', '')} coordinates reach "
            f"{float(points[i].abs().max()):.3g} m, so it is within their rounding noise "
            "(pass float64 coordinates)"
        )
        raise ValueError(
            f"{name}[{i}] is degenerate: mean distance to its centroid is {float(spread[i]):.3g}"
            f"{hint}, so its scale cannot be normalised"
        )
    return centroid, spread


def check_keyframe_action(batch: Mapping[str, Any]) -> Tensor:
    """A keyframe policy's training target ``batch["action"]`` (b, 1, 10) checked (shape,
    float, finite) -> (b, 10)."""
    if "action" not in batch:
        raise ValueError(f"batch needs key 'action'; got {sorted(batch)}")
    a = batch["action"]
    if not isinstance(a, Tensor) or a.ndim != 3 or a.shape[1:] != (1, 10):
        shape = tuple(a.shape) if isinstance(a, Tensor) else type(a).__name__
        raise ValueError(f"batch['action'] must be (b, 1, 10) (the next keyframe); got {shape}")
    if not a.is_floating_point():
        raise ValueError(f"batch['action'] must be float; got dtype {a.dtype}")
    check_finite(a, "action")
    return a[:, 0]


def unit_gravity(g: Tensor) -> Tensor:
    """Observed gravity (..., 3) -> its unit "down" direction (..., 3), in g's dtype;
    ValueError on a zero vector (skipped while ``torch.compile`` traces)."""
    norm = g.norm(dim=-1, keepdim=True)
    if not torch.compiler.is_compiling() and bool((norm < 1e-6).any()):
        raise ValueError(
            f"observation 'gravity' has a zero vector (norm {float(norm.min()):.3g}): "
            "it must be the direction of gravity"
        )
    return g / norm


def observation(
    obs: Mapping[str, Any],
    key: str,
    policy_name: str,
    *,
    n_steps: int,
    b: int | None = None,
    width: int | None = None,
    hint: str = "",
    integer_ok: bool = False,
    finite: bool = True,
) -> Tensor:
    """The observation ``obs["obs/<key>"]`` (or ``obs[key]``), checked: a tensor
    (b, n_steps, ...) (``b`` when given), last dimension ``width`` when given, floating point
    unless ``integer_ok``, finite when ``finite`` (and floating). ValueError names the key;
    a missing key also names the policy and appends ``hint``."""
    x = obs.get(f"obs/{key}", obs.get(key))
    if x is None:
        raise ValueError(
            f"policy {policy_name!r} needs observation key {key!r}; got {sorted(obs)}{hint}"
        )
    if not isinstance(x, Tensor):
        raise ValueError(f"observation {key!r} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim < 3 or x.shape[1] != n_steps or (b is not None and x.shape[0] != b):
        one = " (one observation step)" if n_steps == 1 else ""
        raise ValueError(
            f"observation {key!r} must be (b{'' if b is None else f'={b}'}, n_obs_steps="
            f"{n_steps}, ...){one}; got shape {tuple(x.shape)}"
        )
    if width is not None and x.shape[-1] != width:
        raise ValueError(
            f"observation {key!r} must have last dimension {width}; got {tuple(x.shape)}"
        )
    if not integer_ok and not x.is_floating_point():
        raise ValueError(f"observation {key!r} must be float; got dtype {x.dtype}")
    if finite and x.is_floating_point():
        check_finite(x, key)
    return x


class PointCloudInputs:
    """Mixin for a point-cloud policy: which points of an observed cloud its network reads,
    and whether it observes ``gravity`` and ``point_rgb`` (its ``config.obs_keys``).

    ``config.input_points`` is the count m (0: all points); ``config.random_input_points``
    (when the config has it) draws a random subset per sample in training instead of evenly
    spaced indices.
    """

    config: Any
    training: bool

    @property
    def observes_gravity(self) -> bool:
        return "gravity" in self.config.obs_keys

    @property
    def observes_rgb(self) -> bool:
        return "point_rgb" in self.config.obs_keys

    @property
    def n_input_points(self) -> int:
        return self.config.input_points

    def _subsample(self, x: Tensor) -> Tensor:
        """(..., n, d) -> (..., m, d) at evenly spaced indices when n > m (deterministic: for
        fitting and the scene's scale, as at evaluation)."""
        return evenly_spaced(x, self.n_input_points)

    def _input_indices(self, b: int, n: int, device: torch.device) -> Tensor:
        """Indices (b, m) of a cloud (b, n, d) the network reads: m evenly spaced ones (all
        when m is 0 or n <= m), or in training with ``random_input_points`` a random subset
        of as many, drawn per sample."""
        random = self.training and getattr(self.config, "random_input_points", False)
        return subset_indices(b, n, self.n_input_points, random=random, device=device)
