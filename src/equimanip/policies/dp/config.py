"""Diffusion Policy (Chi et al., RSS 2023) configuration."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from ..components.chunk_diffusion import ChunkDiffusionConfig
from ..components.presets import CHUNK_DIFFUSION_PRESETS

__all__ = ["DPConfig"]


@dataclass(kw_only=True)
class DPConfig(ChunkDiffusionConfig):
    """``dp``: state (``agent_pos``), wrist-camera (``wrist_rgb``, Diffusion Policy's standard
    image input) or point-cloud observations, DDPM 100 steps, epsilon.

    Sub-configs: ``unet`` (paper widths 256/512/1024; the "cpu" preset 64/128/256),
    ``encoder``, ``scheduler``. Presets: "tiny" (tests), "cpu".
    """

    presets: ClassVar[dict[str, dict[str, Any]]] = CHUNK_DIFFUSION_PRESETS

    name: str = "dp"
