"""Config dataclasses <-> JSON-ready dicts (what a run's ``config.json`` holds).

A config class may declare ``renamed_fields = {"old": "new"}``: a saved dict (or a setting)
under an old field name still loads, with a DeprecationWarning naming both.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
import warnings
from collections.abc import Mapping
from typing import Any

__all__ = ["config_from_dict", "config_to_dict", "setting_name", "upgrade_names"]


def config_to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a (possibly nested) config dataclass."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def upgrade_names(cls: type, d: Mapping[str, Any], where: str = "a saved config") -> dict[str, Any]:
    """``d`` with the old field names of ``cls`` (its ``renamed_fields``) replaced by the new
    ones, each with a DeprecationWarning naming old, new and ``where``. Both names at once raise
    ValueError."""
    renamed: Mapping[str, str] = getattr(cls, "renamed_fields", {})
    out = dict(d)
    for old, new in renamed.items():
        if old not in out:
            continue
        if new in out:
            raise ValueError(f"{cls.__name__}: {where} sets both {old!r} and its new name {new!r}")
        warnings.warn(
            f"{cls.__name__} field {old!r} is now {new!r} ({where}); the old name will be "
            "dropped in a later version",
            DeprecationWarning,
            stacklevel=3,
        )
        out[new] = out.pop(old)
    return out


def setting_name(cls: type, key: str) -> str:
    """The dotted field name ``key`` of a setting (``--set encoder.knn_k=8``) with old field
    names replaced by the new ones at every level (DeprecationWarning naming both); a level
    that is not a nested config is left as it is (the caller reports unknown fields)."""
    parts, tp = [], cls
    for part in key.split("."):
        if tp is not None:
            part = next(iter(upgrade_names(tp, {part: None}, f"setting {key!r}")))
        parts.append(part)
        hints = typing.get_type_hints(tp) if dataclasses.is_dataclass(tp) else {}
        tp = hints.get(part)
        tp = tp if dataclasses.is_dataclass(tp) else None
    return ".".join(parts)


def config_from_dict(cls: type, d: Mapping[str, Any]) -> Any:
    """Inverse of :func:`config_to_dict`: lists become tuples where the field is a tuple, nested
    dataclasses are rebuilt, old field names are upgraded (:func:`upgrade_names`). An unknown
    field raises ValueError naming it."""
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for k, v in upgrade_names(cls, d).items():
        if k not in fields:
            raise ValueError(f"{cls.__name__} has no field {k!r} (from a saved config)")
        kwargs[k] = _from_json(hints.get(k), v)
    return cls(**kwargs)


def _from_json(tp: Any, v: Any) -> Any:
    if v is None or tp is None:
        return v
    if dataclasses.is_dataclass(tp) and isinstance(v, Mapping):
        return config_from_dict(tp, v)
    origin = typing.get_origin(tp)
    if origin is tuple and isinstance(v, list):
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_json(args[0], x) for x in v)
        if args and len(args) == len(v):
            return tuple(_from_json(a, x) for a, x in zip(args, v))
        return tuple(v)
    if origin in (typing.Union, types.UnionType):
        for a in typing.get_args(tp):
            if a is type(None):
                continue
            try:
                return _from_json(a, v)
            except (TypeError, ValueError):
                continue
    if isinstance(v, list):
        return tuple(v) if origin is tuple else v
    return v
