"""equimanip.nn."""
from ._vector_neurons import (  # noqa: E402  (engineer C: vector neurons)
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
from ._activation import (  # noqa: E402  (engineer A: SH nonlinearities)
    NormGate,
    S2Activation,
    SeparableS2Activation,
    default_s2_resolution,
    s2_activation_equivariance_error,
)
from ._film import EFiLM, iFiLM  # noqa: E402  (engineer A)
from ._linear import EquivariantLinear, check_sh_features  # noqa: E402  (engineer A)
from ._norm import EquivariantLayerNorm, EquivariantRMSNorm  # noqa: E402  (engineer A)
from ._spherical_conv import SphericalConv  # noqa: E402  (engineer A)
from ._temporal_sh import SHTemporalConv1d  # noqa: E402  (engineer A)
from ._points import farthest_point_sampling, gather_points, knn  # noqa: E402  (engineer B)
from ._pool import SHMaxPool, SHUpsample  # noqa: E402  (engineer B)
from ._so2_conv import (  # noqa: E402  (engineer B: eSCN convolution)
    EdgeFrame,
    SO2Convolution,
    edge_frame,
    edge_rotation,
)
from ._attention import GaussianRBF, GraphAttentionBlock  # noqa: E402  (engineer B)
