"""equimanip.policies: the policy protocol, registry, checkpoints and rollout controller.

Families live in sub-packages (``dp``, ``dp3``, ``equibot``, ...) and register themselves on
import; :func:`policy_names` imports the built-in ones.
"""

from .base import (
    Policy,
    PolicyConfig,
    config_class,
    config_from_dict,
    config_to_dict,
    load_policy,
    load_policy_weights,
    make_policy,
    policy_class,
    policy_names,
    preset_names,
    register_policy,
    save_policy,
)
from .controller import ChunkedController
from .keyframe_controller import KeyframeController

__all__ = [
    "ChunkedController",
    "KeyframeController",
    "Policy",
    "PolicyConfig",
    "config_class",
    "config_from_dict",
    "config_to_dict",
    "load_policy",
    "load_policy_weights",
    "make_policy",
    "policy_class",
    "policy_names",
    "preset_names",
    "register_policy",
    "save_policy",
]
