"""EquiBot's SIM(3)-equivariant point-cloud encoder (vector neurons, PointNet++-style).

``SIM3Encoder(points (b, n, 3) world frame) -> EncoderOutput``:

* ``centroid`` (b, 3): mean of the points (world frame)           g·c = s R c + t
* ``scale`` (b,): mean distance to the centroid / ``ref_size``     g·scale = s · scale
* ``equivariant`` (b, c, 3): vector latent                         g·Z = R Z
* ``invariant`` (b, 3 c): invariant latent                         g·z = z

The network sees the points centred on their centroid and divided by their own mean distance to
it (unit spread), so the latents are exactly translation- and scale-invariant and only the
vector-neuron layers' SO(3) equivariance is needed. ``ref_size`` (a buffer, NaN until
:meth:`SIM3Encoder.fit_reference` is called on the first batch, saved with the policy) makes
``scale`` dimensionless: 1 for a scene of the reference size. With ``group="se3"`` the points
are divided by ``ref_size`` instead and ``scale`` is 1: rigid motions only.

Per point, the k nearest neighbours (k = 8) give edge features (neighbour − point,
point − centroid, their cross product) → VNLinear + VNLeakyReLU → mean over neighbours; then
``layers`` blocks of [feature, mean over points] → VNLinear → VNLeakyReLU; then VNLinear and
a pool over points (``pooling``: "mean", the paper's, or "max": per channel the point whose
vector projects most on a learned direction, Deng et al. 2021's VN max-pool, which a small
object's few points are not averaged away in) → the vector latent; a VNInvariant read-out of it
→ the invariant latent.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ...nn._points import gather_points, knn
from ...nn._vector_neurons import VNInvariant, VNLeakyReLU, VNLinear, VNMaxPool, VNMeanPool

__all__ = ["EncoderOutput", "GROUPS", "POOLINGS", "SIM3Encoder", "check_point_cloud"]

POOLINGS = ("mean", "max")
GROUPS = ("sim3", "se3")

# A cloud whose mean distance to its centroid is below this fraction of the centroid's distance
# to the origin (or below 1e-9 m) is degenerate: its scale cannot be inverted.
_REL_DEGENERATE = 1e-6
_ABS_DEGENERATE = 1e-9


@dataclass
class EncoderOutput:
    centroid: Tensor  # (b, 3) world frame
    scale: Tensor  # (b,) dimensionless (mean spread / ref_size)
    equivariant: Tensor  # (b, c, 3) rotates with the scene
    invariant: Tensor  # (b, 3 c)


def check_point_cloud(points: Tensor, k: int, name: str = "point_cloud") -> tuple[Tensor, Tensor]:
    """Validate ``(b, n, 3)`` points; return their centroid ``(b, 3)`` and mean spread ``(b,)``.

    ValueError (naming ``name`` and the value) on a wrong shape, NaN/inf, fewer than ``k + 1``
    points, or a degenerate cloud whose spread is zero (all points identical).
    """
    if not isinstance(points, Tensor) or points.ndim != 3 or points.shape[-1] != 3:
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise ValueError(f"{name} must be (b, n, 3) xyz, got {shape}")
    if not points.is_floating_point():
        raise ValueError(f"{name} must be a float tensor, got dtype {points.dtype}")
    n = points.shape[1]
    if n < k + 1:
        raise ValueError(f"{name} has n={n} points, fewer than k + 1 = {k + 1} (k={k} neighbours)")
    if bool(torch.isnan(points).any()):
        raise ValueError(f"NaN in batch key {name!r}")
    if bool(torch.isinf(points).any()):
        raise ValueError(f"inf in batch key {name!r}")
    centroid = points.mean(dim=1)  # (b, 3)
    spread = (points - centroid[:, None]).norm(dim=-1).mean(dim=1)  # (b,)
    floor = torch.clamp_min(_REL_DEGENERATE * centroid.norm(dim=-1), _ABS_DEGENERATE)
    bad = spread <= floor
    if bool(bad.any()):
        i = int(bad.nonzero()[0, 0])
        raise ValueError(
            f"{name}[{i}] is degenerate: mean distance to its centroid is {float(spread[i]):.3g} "
            "(all points identical?), so its scale cannot be normalised"
        )
    return centroid, spread


class SIM3Encoder(nn.Module):
    """Vector-neuron point encoder; see the module docstring.

    Args:
        hidden: vector channels of the hidden layers (paper 128).
        latent: vector channels of the equivariant latent (the invariant latent has 3x that).
        layers: number of [feature, global mean] blocks (paper 4).
        k: neighbours per point for the edge features (paper 8).
        pooling: how the latent pools over points: "mean" (paper) or "max" (VN max-pool).
        group: "sim3" (paper): the points are divided by their own spread, ``scale`` follows it;
            "se3": divided by the fixed ``ref_size`` instead, ``scale`` = 1 (rigid motions only,
            but a canonical frame whose metric does not change as the gripper moves).
    """

    def __init__(
        self,
        *,
        hidden: int = 64,
        latent: int = 32,
        layers: int = 4,
        k: int = 8,
        pooling: str = "mean",
        group: str = "sim3",
        negative_slope: float = 0.2,
    ) -> None:
        super().__init__()
        if group not in GROUPS:
            raise ValueError(f"SIM3Encoder: group={group!r} must be one of {GROUPS}")
        if pooling not in POOLINGS:
            raise ValueError(f"SIM3Encoder: pooling={pooling!r} must be one of {POOLINGS}")
        for name, v in (("hidden", hidden), ("latent", latent), ("layers", layers), ("k", k)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"SIM3Encoder: {name} must be a positive int, got {name}={v!r}")
        self.hidden, self.latent, self.layers, self.k = hidden, latent, layers, k
        self.pooling, self.group = pooling, group
        self.edge = VNLinear(3, hidden)
        self.edge_act = VNLeakyReLU(hidden, negative_slope)
        self.blocks = nn.ModuleList(VNLinear(2 * hidden, hidden) for _ in range(layers))
        self.acts = nn.ModuleList(VNLeakyReLU(hidden, negative_slope) for _ in range(layers))
        self.out = VNLinear(hidden, latent)
        self.pool = VNMaxPool(latent, dim=-3) if pooling == "max" else VNMeanPool(latent, dim=-3)
        self.readout = VNInvariant(latent, frame=3)
        self.register_buffer("ref_size", torch.tensor(float("nan"), dtype=torch.float64))

    @property
    def invariant_dim(self) -> int:
        return 3 * self.latent

    @property
    def fitted(self) -> bool:
        return bool(torch.isfinite(self.ref_size))

    @torch.no_grad()
    def fit_reference(self, points: Tensor) -> float:
        """Fix ``ref_size`` = the mean spread of the ``(b, n, 3)`` points (world metres)."""
        _, spread = check_point_cloud(points, self.k)
        self.ref_size.fill_(float(spread.double().mean()))
        return float(self.ref_size)

    def normalising_spread(self, spread: Tensor) -> Tensor:
        """(b,) measured spread -> the (b,) length canonical units are in: the spread itself
        ("sim3") or ``ref_size`` ("se3")."""
        if self.group == "sim3":
            return spread
        return self.ref_size.to(spread.dtype).expand_as(spread)

    def scale_of(self, spread: Tensor) -> Tensor:
        """(b,) measured spread -> the (b,) dimensionless scale canonicalisation divides by."""
        return self.normalising_spread(spread) / self.ref_size.to(spread.dtype)

    def forward(self, points: Tensor) -> EncoderOutput:
        """``points`` (b, n, 3) world frame -> :class:`EncoderOutput`."""
        centroid, spread = check_point_cloud(points, self.k)
        if not self.fitted:
            raise ValueError(
                "normalizer statistic for key 'point_cloud' (SIM3Encoder.ref_size) "
                "is missing: call policy.fit_normalizer(dataset) (or the encoder's "
                "fit_reference(points)) first"
            )
        unit = self.normalising_spread(spread)
        p = (points - centroid[:, None]) / unit[:, None, None]  # (b, n, 3)
        idx, _ = knn(p, p, self.k + 1)  # (b, n, k+1): the point itself first
        nbr = gather_points(p, idx[..., 1:])  # (b, n, k, 3)
        rel = nbr - p[:, :, None]  # neighbour - point
        ctr = p[:, :, None].expand_as(rel)  # point - centroid
        edge = torch.stack([rel, ctr, torch.cross(rel, ctr, dim=-1)], dim=-2)  # (b, n, k, 3, 3)
        x = self.edge_act(self.edge(edge)).mean(dim=2)  # (b, n, hidden, 3)
        for lin, act in zip(self.blocks, self.acts):
            glob = x.mean(dim=1, keepdim=True).expand_as(x)
            x = act(lin(torch.cat([x, glob], dim=-2)))  # (b, n, hidden, 3)
        z = self.pool(self.out(x))  # (b, n, latent, 3) -> (b, latent, 3)
        return EncoderOutput(
            centroid=centroid,
            scale=self.scale_of(spread),
            equivariant=z,
            invariant=self.readout(z),
        )

    def extra_repr(self) -> str:
        return (
            f"hidden={self.hidden}, latent={self.latent}, layers={self.layers}, k={self.k}, "
            f"pooling={self.pooling!r}, group={self.group!r}, "
            f"ref_size={float(self.ref_size):.4g}"
        )
