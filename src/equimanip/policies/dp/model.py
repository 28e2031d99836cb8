"""Diffusion Policy: observation encoder -> global condition -> conditional 1-D U-Net denoiser
of the normalized action chunk (DDPM, epsilon prediction): the shared
``components.chunk_diffusion`` network under Diffusion Policy's configuration.

==================== ============================== =========================================
input                shape                          frame / units
==================== ============================== =========================================
obs/agent_pos        (b, n_obs_steps, 13)           world, metres (+ rotation, opening)
obs/point_cloud      (b, n_obs_steps, n, 3[+3])     world, metres (only if in obs_keys)
obs/wrist_rgb        (b, n_obs_steps, H, W, 3)      uint8 (only if in obs_keys)
action (training)    (b, horizon, 10)               world: position, 6-D rotation, finger
==================== ============================== =========================================

Output of ``predict_action``: (b, horizon, 10), world frame; the 6-D rotation is not
re-orthonormalized (use ``rotation_6d_to_matrix``).
"""

from __future__ import annotations

from ..components.chunk_diffusion import ChunkDiffusionPolicy
from .config import DPConfig

__all__ = ["DPPolicy"]


class DPPolicy(ChunkDiffusionPolicy):
    config_class = DPConfig
