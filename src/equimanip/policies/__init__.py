"""equimanip.policies: the policy protocol, registry, checkpoints and rollout controller.

Families live in sub-packages (``dp``, ``dp3``, ``equibot``, ...) and register themselves on
import; :func:`policy_names` imports the built-in ones.
"""

from . import base
from .base import *  # noqa: F403  (the protocol, registry, config <-> JSON, checkpoints)
from .keyframe_controller import KeyframeController

__all__ = [*base.__all__, "KeyframeController"]
