"""E3Flow (hybrid SE(3)-equivariant visuomotor flow policy, CVPR 2026) and SDP, its diffusion
baseline: one SH point encoder and one SH temporal U-Net. See docs/e3flow.md."""

from .config import (
    E3FlowConfig,
    SDPConfig,
    SphericalPolicyConfig,
)
from .encoder import SHPointEncoder, pack_sh
from .model import E3FlowPolicy, SDPPolicy, SphericalPolicy
from .unet import SHConditionalUnet1d, SHResidualBlock

__all__ = [
    "E3FlowConfig",
    "E3FlowPolicy",
    "SDPConfig",
    "SDPPolicy",
    "SHConditionalUnet1d",
    "SHPointEncoder",
    "SHResidualBlock",
    "SphericalPolicy",
    "SphericalPolicyConfig",
    "pack_sh",
]
