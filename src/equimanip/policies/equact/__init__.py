"""EquAct: multi-task, language-conditioned SE(3)/SIM(3)-equivariant keyframe policy (ICLR 2026).
See docs/equact.md."""

from .config import GRID_FRAMES, EquActConfig
from .embed import Scene, SceneEmbedding, crop_and_sample
from .eptu import EPTU
from .fields import RotationField, TranslationField, lattice
from .model import EquActPolicy

__all__ = [
    "EPTU",
    "GRID_FRAMES",
    "EquActConfig",
    "EquActPolicy",
    "RotationField",
    "Scene",
    "SceneEmbedding",
    "TranslationField",
    "crop_and_sample",
    "lattice",
]
