"""3D Diffusion Policy: DP3 point encoder (+ state MLP) per frame -> global condition ->
conditional 1-D U-Net that predicts the clean normalized action chunk; DDIM sampling.

The network is Diffusion Policy's (``components.chunk_diffusion``); DP3 differs only in its
configuration (point encoder, sample prediction, DDIM 10, U-Net widths), so the model is reused
as it is.

==================== ============================== =========================================
input                shape                          frame / units
==================== ============================== =========================================
obs/point_cloud      (b, n_obs_steps, n, 3[+3])     world, metres; sliced to point_dim
obs/agent_pos        (b, n_obs_steps, 13)           world
action (training)    (b, horizon, 10)               world: position, 6-D rotation, finger
==================== ============================== =========================================

Output of ``predict_action``: (b, horizon, 10), world frame.
"""

from __future__ import annotations

from ..components.chunk_diffusion import ChunkDiffusionPolicy
from .config import DP3Config

__all__ = ["DP3Policy"]


class DP3Policy(ChunkDiffusionPolicy):
    config_class = DP3Config
