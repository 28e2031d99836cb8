"""DDA3D: the non-equivariant multi-task keyframe baseline in the style of 3D Diffuser Actor
(translation-equivariant relative attention, world axes). See docs/dda3d.md."""

from .attention import RelativeAttention, RotaryCode3D, TokenBlock
from .config import DDA3DConfig
from .model import DDA3DPolicy

__all__ = ["DDA3DConfig", "DDA3DPolicy", "RelativeAttention", "RotaryCode3D", "TokenBlock"]
