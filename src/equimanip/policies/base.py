"""The policy protocol, the registry, and checkpoints (re-exported from the modules that hold
them: ``_config`` (PolicyConfig, presets), ``_policy`` (Policy), ``_registry``, ``_config_json``
and ``_checkpoint``).

Every family is a :class:`PolicyConfig` subclass plus a :class:`Policy` subclass, registered
by name::

    register_policy("dp")(DPConfig, DPPolicy)
    policy = make_policy(DPConfig(obs_keys=("agent_pos",)))

Batches (from :class:`equimanip.data.SequenceDataset`), all world frame, raw units:

=================== ================================ =========================================
key                 shape                            meaning
=================== ================================ =========================================
``obs/<key>``       (b, n_obs_steps, ...)            e.g. ``obs/point_cloud`` (b, t, n, 3[+3]),
                                                     ``obs/agent_pos`` (b, t, 13)
``action``          (b, horizon, 10)                 position 3 + 6-D rotation + finger 1
=================== ================================ =========================================

Action index ``config.action_start`` (= n_obs_steps - 1) of a chunk is the action at the
current (latest observed) step. Normalization happens inside the policy (``policy.normalizer``).
"""

from __future__ import annotations

from ._checkpoint import CONFIG_FILE, WEIGHTS_FILE, load_policy, load_policy_weights, save_policy
from ._config import PolicyConfig
from ._config_json import config_from_dict, config_to_dict, setting_name
from ._policy import KNOWN_OBS_KEYS, Policy
from ._registry import (
    config_class,
    make_policy,
    policy_class,
    policy_names,
    preset_names,
    register_policy,
)
from .controller import ChunkedController

__all__ = [
    "CONFIG_FILE",
    "KNOWN_OBS_KEYS",
    "WEIGHTS_FILE",
    "ChunkedController",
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
    "setting_name",
]
