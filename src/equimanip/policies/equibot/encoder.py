"""EquiBot's SIM(3)-equivariant point-cloud encoder (vector neurons, PointNet++-style).

``SIM3Encoder(points (b, n, 3) world frame) -> EncoderOutput``:

* ``centroid`` (b, 3) float64: mean of the points (world frame)   g·c = s R c + t
* ``scale`` (b,) float64: mean distance to the centroid / ``ref_size``  g·scale = s · scale
* ``equivariant`` (b, c + K, 3): vector latent (+ K keypoints)   g·Z = R Z
* ``invariant`` (b, 3 (c + K)): invariant latent                   g·z = z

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

``context`` m > 0 (not in the paper) lets the encoder see m vectors besides the points, given to
:meth:`SIM3Encoder.forward` as world-frame ``positions`` (e.g. the gripper; canonicalised like
the points) and ``directions`` (e.g. gravity, the gripper's axes; unchanged): they join every
point's edge features and every block's input as extra vector channels. Without them the
vector neurons have no direction but the cloud's own to measure against, so "height above the
table" or "the point nearest the gripper" cannot be computed; with them they can, and the
encoder stays equivariant (the context moves with the scene).

``keypoints`` K > 0 adds K attention keypoints to the vector latent (not in the paper): per
point, invariant features (inner products of [its hidden vectors minus their mean over the
points, the point itself] with a linear mix of them; LayerNorm) → an MLP → K logits; a softmax
over the points gives K weightings and each keypoint is the weighted mean of the (centred,
unit-spread) point coordinates. A mean over all points blurs a small object into the large
ones; a keypoint can put all its weight on the block, so the policy can read off where the
block is (Levine et al.'s spatial-softmax keypoints, made equivariant: invariant weights
times equivariant coordinates).

``point_features`` f > 0 (not in the paper) gives every point f invariant scalars besides its
position (e.g. its colour, which a rigid or similarity motion of the scene leaves unchanged),
``features`` (b, n, f) in :meth:`SIM3Encoder.forward`. They enter where an invariant may: a
per-channel gate 2·sigmoid(W f) on each point's edge-layer vectors (1 at initialisation), and
the keypoints' logits (beside the quadratic invariants), so a keypoint can pick out "the dark
handle" by colour rather than by shape alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ...nn._points import gather_points, knn
from ...nn._vector_neurons import (
    VNInvariant,
    VNLeakyReLU,
    VNLinear,
    VNMaxPool,
    VNMeanPool,
    vn_dot,
)
from ..components.inputs import check_point_cloud

__all__ = [
    "EncoderOutput",
    "GROUPS",
    "POOLINGS",
    "SIM3Encoder",
]

POOLINGS = ("mean", "max")
GROUPS = ("sim3", "se3")


@dataclass
class EncoderOutput:
    centroid: Tensor  # (b, 3) world frame, float64
    scale: Tensor  # (b,) dimensionless (mean spread / ref_size), float64
    equivariant: Tensor  # (b, c, 3) rotates with the scene
    invariant: Tensor  # (b, 3 c)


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
        keypoints: int = 0,
        context: int = 0,
        point_features: int = 0,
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
        for name, v in (
            ("keypoints", keypoints),
            ("context", context),
            ("point_features", point_features),
        ):
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"SIM3Encoder: {name} must be an int >= 0, got {name}={v!r}")
        self.hidden, self.latent, self.layers, self.k = hidden, latent, layers, k
        self.keypoints, self.context, self.point_features = keypoints, context, point_features
        self.pooling, self.group = pooling, group
        self.edge = VNLinear(3 + context, hidden)
        self.edge_act = VNLeakyReLU(hidden, negative_slope)
        if point_features:  # 2·sigmoid(0) = 1: the gate starts as the identity
            self.feature_gate = nn.Linear(point_features, hidden)
            nn.init.zeros_(self.feature_gate.weight)
            nn.init.zeros_(self.feature_gate.bias)
        self.blocks = nn.ModuleList(VNLinear(2 * hidden + context, hidden) for _ in range(layers))
        self.acts = nn.ModuleList(VNLeakyReLU(hidden, negative_slope) for _ in range(layers))
        self.out = VNLinear(hidden, latent)
        self.pool = VNMaxPool(latent, dim=-3) if pooling == "max" else VNMeanPool(latent, dim=-3)
        if keypoints:
            self.point_query = VNLinear(hidden + 1, hidden + 1)
            # LayerNorm: the quadratic invariants are tiny at init and would give ~flat softmaxes
            self.keypoint_logits = nn.Sequential(
                nn.LayerNorm(hidden + 1 + point_features),
                nn.Linear(hidden + 1 + point_features, hidden),
                nn.Mish(),
                nn.Linear(hidden, keypoints),
            )
        self.readout = VNInvariant(latent + keypoints, frame=3)
        self.register_buffer("ref_size", torch.tensor(float("nan"), dtype=torch.float64))

    @property
    def invariant_dim(self) -> int:
        return 3 * self.vector_dim

    @property
    def vector_dim(self) -> int:
        """Vector channels of the equivariant latent: ``latent`` + ``keypoints``."""
        return self.latent + self.keypoints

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

    def forward(
        self,
        points: Tensor,
        positions: Tensor | None = None,
        directions: Tensor | None = None,
        features: Tensor | None = None,
    ) -> EncoderOutput:
        """``points`` (b, n, 3) world frame -> :class:`EncoderOutput`; with ``context`` m > 0,
        ``positions`` (b, m_p, 3) world frame and ``directions`` (b, m_d, 3), m_p + m_d = m;
        with ``point_features`` f > 0, ``features`` (b, n, f) invariant scalars per point."""
        centroid, spread = check_point_cloud(points, self.k)
        b, n = points.shape[:2]
        features = self._check_features(features, b, n)
        given = [x for x in (positions, directions) if x is not None]
        m = sum(x.shape[1] for x in given)
        if m != self.context or any(x.ndim != 3 or x.shape[::2] != (b, 3) for x in given):
            shapes = [None if x is None else tuple(x.shape) for x in (positions, directions)]
            raise ValueError(
                f"SIM3Encoder(context={self.context}) needs positions + directions of "
                f"(b={b}, m, 3) with {self.context} vectors in all; got shapes {shapes}"
            )
        if not torch.compiler.is_compiling() and not self.fitted:
            raise ValueError(
                "normalizer statistic for key 'point_cloud' (SIM3Encoder.ref_size) "
                "is missing: call policy.fit_normalizer(dataset) (or the encoder's "
                "fit_reference(points)) first"
            )
        # centre and scale in float64, then cast: the network's dtype only ever holds
        # coordinates of unit spread around the origin, wherever the scene is
        dtype = self.edge.weight.dtype
        unit = self.normalising_spread(spread)[:, None, None]  # (b, 1, 1) float64
        p = ((points.to(torch.float64) - centroid[:, None]) / unit).to(dtype)  # (b, n, 3)
        ctx = []  # the context in the same canonical units: (b, m, 3)
        if positions is not None:
            ctx.append(((positions.to(torch.float64) - centroid[:, None]) / unit).to(dtype))
        if directions is not None:
            ctx.append(directions.to(dtype))
        idx, _ = knn(p, p, self.k + 1)  # (b, n, k+1): the point itself first
        nbr = gather_points(p, idx[..., 1:])  # (b, n, k, 3)
        rel = nbr - p[:, :, None]  # neighbour - point
        ctr = p[:, :, None].expand_as(rel)  # point - centroid
        edge = torch.stack([rel, ctr, torch.cross(rel, ctr, dim=-1)], dim=-2)  # (b, n, k, 3, 3)
        n = p.shape[1]
        if ctx:  # the same m context vectors on every edge: (b, n, k, 3 + m, 3)
            ctx_t = torch.cat(ctx, dim=1)  # (b, m, 3)
            edge = torch.cat([edge, ctx_t[:, None, None].expand(b, n, self.k, -1, 3)], dim=-2)
        x = self.edge_act(self.edge(edge)).mean(dim=2)  # (b, n, hidden, 3)
        if features is not None:  # invariant per-channel gate: equivariance is kept
            x = x * (2 * torch.sigmoid(self.feature_gate(features)))[..., None]
        for lin, act in zip(self.blocks, self.acts):
            feats = [x, x.mean(dim=1, keepdim=True).expand_as(x)]
            if ctx:
                feats.append(ctx_t[:, None].expand(b, n, self.context, 3))
            x = act(lin(torch.cat(feats, dim=-2)))  # (b, n, hidden, 3)
        z = self.pool(self.out(x))  # (b, n, latent, 3) -> (b, latent, 3)
        if self.keypoints:
            # per-point invariants <y_c, (W y)_c> of y = [x - its mean over points, the point]:
            # smooth (a normalised frame is not, near 0), and without the part every point
            # shares (the global means mixed in), which would flatten the softmax
            y = torch.cat([x - x.mean(dim=1, keepdim=True), p[:, :, None]], dim=-2)
            inv = vn_dot(y, self.point_query(y))  # (b, n, hidden + 1)
            if features is not None:
                inv = torch.cat([inv, features], dim=-1)  # (b, n, hidden + 1 + f)
            w = self.keypoint_logits(inv).softmax(dim=1)  # (b, n, K)
            z = torch.cat([z, torch.einsum("bnk,bnd->bkd", w, p)], dim=1)  # (b, latent + K, 3)
        return EncoderOutput(
            centroid=centroid,
            scale=self.scale_of(spread),
            equivariant=z,
            invariant=self.readout(z),
        )

    def _check_features(self, features: Tensor | None, b: int, n: int) -> Tensor | None:
        f = self.point_features
        if features is None and not f:
            return None
        if features is None or features.shape != (b, n, f):
            got = None if features is None else tuple(features.shape)
            raise ValueError(
                f"SIM3Encoder(point_features={f}) needs features of (b={b}, n={n}, {f}) "
                f"per point; got {got}"
            )
        if not bool(torch.isfinite(features).all()):
            raise ValueError("SIM3Encoder: NaN or inf in the per-point features")
        return features.to(self.edge.weight.dtype)

    def extra_repr(self) -> str:
        return (
            f"hidden={self.hidden}, latent={self.latent}, layers={self.layers}, k={self.k}, "
            f"pooling={self.pooling!r}, group={self.group!r}, keypoints={self.keypoints}, "
            f"context={self.context}, point_features={self.point_features}, "
            f"ref_size={float(self.ref_size):.4g}"
        )
