"""Equivariant layers. Features are plain tensors; each module carries `rep_in` / `rep_out`.

SH features are `(..., (lmax+1)**2, c)` (degree-major, e3nn's real basis: docs/conventions.md);
vector-neuron features are `(..., c, 3)`; points are `(b, n, 3)`.
"""

from ._activation import (
    NormGate,
    S2Activation,
    SeparableS2Activation,
    default_s2_resolution,
    s2_activation_equivariance_error,
)
from ._attention import FILMS, GaussianRBF, GraphAttentionBlock
from ._fem import FeatureEnhancement
from ._film import DegreeScaleFiLM, EFiLM, iFiLM
from ._linear import EquivariantLinear, check_sh_features
from ._norm import EquivariantLayerNorm, EquivariantRMSNorm
from ._points import (
    evenly_spaced,
    evenly_spaced_indices,
    farthest_point_sampling,
    fps_tie_rtol,
    gather_points,
    knn,
    subset_indices,
)
from ._pool import SHMaxPool, SHUpsample
from ._so2_conv import EdgeFrame, SO2Convolution, edge_frame, edge_rotation
from ._spherical_conv import SphericalConv
from ._temporal_sh import SHTemporalConv1d, SHTemporalConvTranspose1d
from ._vector_neurons import (
    VecConv1d,
    VNInvariant,
    VNLayout,
    VNLeakyReLU,
    VNLinear,
    VNMaxPool,
    VNMeanPool,
    VNMish,
    vn_dot,
)

__all__ = [
    "FILMS",
    "DegreeScaleFiLM",
    "EdgeFrame",
    "EFiLM",
    "EquivariantLayerNorm",
    "EquivariantLinear",
    "EquivariantRMSNorm",
    "FeatureEnhancement",
    "GaussianRBF",
    "GraphAttentionBlock",
    "NormGate",
    "S2Activation",
    "SeparableS2Activation",
    "SHMaxPool",
    "SHTemporalConv1d",
    "SHTemporalConvTranspose1d",
    "SHUpsample",
    "SO2Convolution",
    "SphericalConv",
    "VecConv1d",
    "VNInvariant",
    "VNLayout",
    "VNLeakyReLU",
    "VNLinear",
    "VNMaxPool",
    "VNMeanPool",
    "VNMish",
    "check_sh_features",
    "default_s2_resolution",
    "edge_frame",
    "edge_rotation",
    "evenly_spaced",
    "evenly_spaced_indices",
    "farthest_point_sampling",
    "fps_tie_rtol",
    "gather_points",
    "iFiLM",
    "knn",
    "s2_activation_equivariance_error",
    "subset_indices",
    "vn_dot",
]
