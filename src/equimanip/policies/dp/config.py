"""Diffusion Policy (Chi et al., RSS 2023) configuration."""

from __future__ import annotations

from dataclasses import dataclass

from ..components.chunk_diffusion import ChunkDiffusionConfig

__all__ = ["DPConfig"]


@dataclass(kw_only=True)
class DPConfig(ChunkDiffusionConfig):
    """``dp``: state (``agent_pos``), wrist-camera (``wrist_rgb``, Diffusion Policy's standard
    image input) or point-cloud observations, DDPM 100 steps, epsilon.

    Sub-configs: ``unet`` (paper widths 256/512/1024; :meth:`cpu` uses 64/128/256),
    ``encoder``, ``scheduler``.
    """

    name: str = "dp"
