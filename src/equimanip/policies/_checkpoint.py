"""Checkpoints: a policy's weights (``model.safetensors``) and config (``config.json``)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from equimanip.io import recover_dir, replace_dir, temp_sibling

from ._config_json import config_from_dict, config_to_dict
from ._policy import Policy
from ._registry import config_class, make_policy

__all__ = ["CONFIG_FILE", "WEIGHTS_FILE", "load_policy", "load_policy_weights", "save_policy"]

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"


def save_policy(
    policy: Policy, path: str | Path, *, extra: Mapping[str, Any] | None = None
) -> Path:
    """Save ``path/model.safetensors`` (weights + normalizer buffers) and ``path/config.json``
    (``{"policy": name, "config": {...}, **extra}``).

    Written to a temporary sibling directory and swapped in by renames: an interrupted save
    leaves the previous checkpoint at ``path`` intact. Returns the path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recover_dir(path, clean_temp=True)
    tmp = temp_sibling(path)
    tmp.mkdir()
    try:
        # clones: safetensors refuses tensors that share memory (tied weights)
        state = {k: v.detach().cpu().clone().contiguous() for k, v in policy.state_dict().items()}
        save_file(state, str(tmp / WEIGHTS_FILE), metadata={"policy": policy.config.name})
        doc = {"policy": policy.config.name, "config": config_to_dict(policy.config)}
        doc.update(extra or {})
        (tmp / CONFIG_FILE).write_text(json.dumps(doc, indent=1))
        replace_dir(tmp, path)
    except BaseException:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def _read_config(path: Path) -> dict[str, Any]:
    recover_dir(path)
    f = path / CONFIG_FILE
    if not f.exists():
        raise ValueError(f"checkpoint path={str(path)!r} has no {CONFIG_FILE}")
    doc = json.loads(f.read_text())
    if "policy" not in doc or "config" not in doc:
        raise ValueError(f"checkpoint {str(f)!r} lacks 'policy' or 'config'")
    return doc


def load_policy(
    path: str | Path, *, name: str | None = None, map_location: str | torch.device = "cpu"
) -> Policy:
    """Rebuild the policy saved at ``path`` (in eval mode).

    Args:
        name: if given, the expected policy name; a checkpoint of another policy raises
            ValueError naming both.
    """
    path = Path(path)
    doc = _read_config(path)
    saved = doc["policy"]
    if name is not None and saved != name:
        raise ValueError(
            f"checkpoint {str(path)!r} holds policy {saved!r}, not the requested {name!r}"
        )
    cfg = config_from_dict(config_class(saved), doc["config"])
    policy = make_policy(cfg)
    _load_weights(policy, path)
    return policy.to(map_location).eval()


def load_policy_weights(policy: Policy, path: str | Path) -> Policy:
    """Load the weights at ``path`` into an existing policy; the saved policy name must match
    ``policy.config.name`` (ValueError naming both otherwise)."""
    path = Path(path)
    doc = _read_config(path)
    if doc["policy"] != policy.config.name:
        raise ValueError(
            f"checkpoint {str(path)!r} holds policy {doc['policy']!r}, but this policy is "
            f"{policy.config.name!r}"
        )
    _load_weights(policy, path)
    return policy


def _load_weights(policy: Policy, path: Path) -> None:
    file = path / WEIGHTS_FILE
    try:
        state = load_file(str(file))
    except FileNotFoundError:
        raise FileNotFoundError(2, "checkpoint weights are missing", str(file)) from None
    except Exception as e:  # safetensors' own errors (SafetensorError) name no file
        raise ValueError(
            f"checkpoint weights {str(file)!r} are damaged or not a safetensors file "
            f"({type(e).__name__}: {e}); save or export the policy again"
        ) from e
    try:
        policy.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ValueError(
            f"checkpoint {str(path)!r} does not fit policy {policy.config.name!r}: {e}"
        ) from e
