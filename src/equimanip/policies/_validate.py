"""Range checks of config fields, shared by every family's ``__post_init__``.

Each raises ValueError naming the config class, the field and its value::

    check_int("EquActConfig", "knn_k", 0)  # EquActConfig.knn_k=0 must be an int >= 1
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

__all__ = [
    "check_bool",
    "check_choice",
    "check_instance",
    "check_int",
    "check_ints",
    "check_number",
    "check_obs_keys",
    "check_unet",
    "is_int",
]


def is_int(v: Any, lo: int = 1) -> bool:
    """``v`` is an int (not a bool) >= ``lo``."""
    return not isinstance(v, bool) and isinstance(v, int) and v >= lo


def check_int(owner: str, name: str, v: Any, lo: int = 1, note: str = "") -> None:
    """``owner.name`` must be an int >= ``lo``; ``note`` follows the message (e.g. "(0 = all)")."""
    if not is_int(v, lo):
        raise ValueError(f"{owner}.{name}={v!r} must be an int >= {lo}{' ' + note if note else ''}")


def check_ints(owner: str, name: str, v: Iterable[Any], lo: int = 1, min_len: int = 1) -> None:
    """``owner.name`` must hold at least ``min_len`` ints, each >= ``lo``."""
    v = tuple(v)
    if len(v) < min_len or not all(is_int(i, lo) for i in v):
        raise ValueError(f"{owner}.{name}={v!r} must hold >= {min_len} ints, each >= {lo}")


def check_number(owner: str, name: str, v: Any, lo: float = 0.0, *, strict: bool = True) -> None:
    """``owner.name`` must be a finite number > ``lo`` (``strict``) or >= ``lo``."""
    ok = (
        not isinstance(v, bool)
        and isinstance(v, (int, float))
        and math.isfinite(v)
        and (v > lo if strict else v >= lo)
    )
    if not ok:
        op = ">" if strict else ">="
        raise ValueError(f"{owner}.{name}={v!r} must be a finite number {op} {lo}")


def check_bool(owner: str, name: str, v: Any) -> None:
    if not isinstance(v, bool):
        raise ValueError(f"{owner}.{name}={v!r} must be a bool")


def check_choice(owner: str, name: str, v: Any, choices: Iterable[Any]) -> None:
    choices = tuple(choices)
    if v not in choices:
        raise ValueError(f"{owner}.{name}={v!r} must be one of {choices}")


def check_instance(owner: str, name: str, v: Any, cls: type) -> None:
    if not isinstance(v, cls):
        raise ValueError(f"{owner}.{name} must be a {cls.__name__}, got {v!r}")


def check_obs_keys(
    owner: str,
    obs_keys: Iterable[str],
    allowed: Iterable[str],
    policy: str,
    required: tuple[str, ...] = ("point_cloud", "agent_pos"),
) -> None:
    """A point-cloud policy's ``obs_keys`` must contain every ``required`` key and only
    ``allowed`` ones (``policy``, its registered name, is named in the message)."""
    obs_keys, allowed = tuple(obs_keys), tuple(allowed)
    if not set(required) <= set(obs_keys):
        need = " and ".join(repr(k) for k in required)
        raise ValueError(f"{owner}.obs_keys={obs_keys!r} must contain {need}")
    if not set(obs_keys) <= set(allowed):
        raise ValueError(f"{owner}.obs_keys={obs_keys!r}: {policy} observes only {allowed}")


def check_unet(owner: str, config: Any, widths: str, embed_dim: str) -> None:
    """A temporal U-Net's fields: ``horizon`` halves once per level of ``widths`` but the last,
    ``kernel_size`` is odd, the time embedding ``embed_dim`` is even and >= 4."""
    levels = len(getattr(config, widths))
    if config.horizon % 2 ** (levels - 1):
        raise ValueError(
            f"{owner}: horizon={config.horizon} must be divisible by 2**(len({widths})-1) = "
            f"{2 ** (levels - 1)}"
        )
    if config.kernel_size % 2 != 1:
        raise ValueError(f"{owner}.kernel_size={config.kernel_size} must be odd")
    dim = getattr(config, embed_dim)
    if dim % 2 or dim < 4:
        raise ValueError(f"{owner}.{embed_dim}={dim} must be even and >= 4")
