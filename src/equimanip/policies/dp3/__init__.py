"""``dp3``: the 3D Diffusion Policy baseline (registered on import)."""

from ..base import register_policy
from .config import DP3Config
from .model import DP3Policy

register_policy("dp3")(DP3Config, DP3Policy)

__all__ = ["DP3Config", "DP3Policy"]
