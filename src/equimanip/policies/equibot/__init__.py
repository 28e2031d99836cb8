"""EquiBot: SIM(3)-equivariant diffusion policy (Yang et al., CoRL 2024). See docs/equibot.md."""

from ..components.canon import ACTION_COMPONENTS, AGENT_POS_COMPONENTS, Component
from .config import EquiBotConfig
from .encoder import EncoderOutput, SIM3Encoder
from .model import EquiBotPolicy
from .unet import VecConditionalUnet1d

__all__ = [
    "ACTION_COMPONENTS",
    "AGENT_POS_COMPONENTS",
    "Component",
    "EncoderOutput",
    "EquiBotConfig",
    "EquiBotPolicy",
    "SIM3Encoder",
    "VecConditionalUnet1d",
]
