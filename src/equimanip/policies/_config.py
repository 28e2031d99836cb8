"""``PolicyConfig``: the fields every policy shares, and the presets mechanism of every family.

A family's config class declares its presets as a table of field overrides::

    presets: ClassVar[dict[str, dict[str, Any]]] = {
        "tiny": dict(horizon=8, scheduler=dict(num_inference_steps=4)),
        "cpu": dict(...),
    }

and ``Config.preset("cpu", **overrides)`` builds one ("default" = the field defaults). A dict
given for a nested config field (``scheduler=dict(...)``) overrides only the fields it names,
on top of the field's default, then the preset's, then the caller's.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

from ._config_json import upgrade_names
from ._validate import check_int

__all__ = ["PolicyConfig"]

C = TypeVar("C", bound="PolicyConfig")


@dataclass(kw_only=True)
class PolicyConfig:
    """Fields every policy shares. Subclasses set ``name``'s default to their registered name.

    Attributes:
        name: registered policy name.
        n_obs_steps: observation frames the policy sees, (b, n_obs_steps, ...).
        horizon: predicted action steps, (b, horizon, 10).
        n_action_steps: actions executed per prediction (from ``action_start``).
        obs_keys: store keys the policy observes.
        action_dim: 10 (position 3 + 6-D rotation + finger).
        point_dim: channels of the point cloud the policy uses (3 = xyz, 6 = xyz + rgb);
            a store with more channels is sliced.

    Class attributes:
        presets: preset name -> field overrides ("default", the field defaults, is implied).
        renamed_fields: old field name -> new; saved configs, presets' overrides and settings
            under an old name still load, with a DeprecationWarning.
    """

    presets: ClassVar[Mapping[str, Mapping[str, Any]]] = {}
    renamed_fields: ClassVar[Mapping[str, str]] = {}

    name: str = "base"
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    obs_keys: tuple[str, ...] = ("agent_pos",)
    action_dim: int = 10
    point_dim: int = 3

    def __post_init__(self) -> None:
        self.obs_keys = tuple(self.obs_keys)
        if not self.name:
            raise ValueError(f"{self.name=} must be a non-empty policy name")
        for f in ("n_obs_steps", "horizon", "n_action_steps", "action_dim"):
            check_int(type(self).__name__, f, getattr(self, f))
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"n_obs_steps - 1 + n_action_steps = {self.n_obs_steps - 1 + self.n_action_steps}"
                f" must be <= {self.horizon=} (executed actions lie inside the horizon)"
            )
        if not self.obs_keys or len(set(self.obs_keys)) != len(self.obs_keys):
            raise ValueError(f"{self.obs_keys=} must be non-empty and without repeats")
        if self.point_dim not in (3, 6):
            raise ValueError(f"{self.point_dim=} must be 3 (xyz) or 6 (xyz + rgb)")

    # ---------------------------------------------------------------- presets
    @classmethod
    def preset_names(cls) -> tuple[str, ...]:
        """The names :meth:`preset` accepts, sorted ("default" included)."""
        return tuple(sorted({"default", *cls.presets}))

    @classmethod
    def preset(cls: type[C], name: str = "default", **overrides: Any) -> C:
        """The config of preset ``name`` with field ``overrides`` (old field names accepted with
        a DeprecationWarning). ValueError naming the policy, the bad name and the valid ones on
        an unknown preset, and naming the field on an unknown field."""
        if name != "default" and name not in cls.presets:
            policy = cls.__dataclass_fields__["name"].default
            raise ValueError(
                f"policy {policy!r} ({cls.__name__}) has no preset {name!r}; presets: "
                f"{', '.join(cls.preset_names())}"
            )
        overrides = upgrade_names(cls, overrides, f"an override of preset {name!r}")
        fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
        bad = sorted(set(overrides) - set(fields))
        if bad:
            raise ValueError(f"{cls.__name__} has no field(s) {bad}")
        kwargs: dict[str, Any] = {}
        for layer in (cls.presets.get(name, {}), overrides):
            for k, v in layer.items():
                if k in kwargs:
                    current = kwargs[k]
                elif k in fields:
                    current = _field_default(fields[k])
                else:
                    raise ValueError(f"{cls.__name__}.presets[{name!r}] sets no field {k!r}")
                kwargs[k] = _merged(current, v)
        return cls(**kwargs)

    @classmethod
    def tiny(cls: type[C], **overrides: Any) -> C:
        """``preset("tiny", ...)``: the smallest sensible sizes, for tests."""
        return cls.preset("tiny", **overrides)

    @classmethod
    def cpu(cls: type[C], **overrides: Any) -> C:
        """``preset("cpu", ...)``: the small preset for 2-core CPU training."""
        return cls.preset("cpu", **overrides)

    @classmethod
    def paper(cls: type[C], **overrides: Any) -> C:
        """``preset("paper", ...)``: the paper's sizes."""
        return cls.preset("paper", **overrides)

    @property
    def action_start(self) -> int:
        """Index in a predicted chunk of the action for the latest observation step."""
        return self.n_obs_steps - 1


def _field_default(f: dataclasses.Field) -> Any:
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None if f.default is dataclasses.MISSING else f.default


def _merged(current: Any, value: Any) -> Any:
    """``value`` over ``current``: a mapping over a nested config replaces only the fields it
    names (recursively); anything else replaces ``current``."""
    if isinstance(value, Mapping) and dataclasses.is_dataclass(current):
        value = upgrade_names(type(current), value, "a preset")
        names = {f.name for f in dataclasses.fields(current) if f.init}
        bad = sorted(set(value) - names)
        if bad:
            raise ValueError(f"{type(current).__name__} has no field(s) {bad}")
        kw = {k: _merged(getattr(current, k), v) for k, v in value.items()}
        return dataclasses.replace(current, **kw)
    return value
