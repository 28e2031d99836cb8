"""``dp``: the Diffusion Policy baseline (registered on import)."""

from ..base import register_policy
from .config import DPConfig
from .model import DPPolicy

register_policy("dp")(DPConfig, DPPolicy)

__all__ = ["DPConfig", "DPPolicy"]
