"""The registry of policy families: names -> (config class, policy class)."""

from __future__ import annotations

from collections.abc import Callable

from ._config import PolicyConfig
from ._policy import Policy

__all__ = [
    "config_class",
    "make_policy",
    "policy_class",
    "policy_names",
    "preset_names",
    "register_policy",
]

_REGISTRY: dict[str, tuple[type[PolicyConfig], type[Policy]]] = {}
_BUILTINS = ("dp", "dp3", "equibot", "e3flow", "equact", "dda3d")


def register_policy(name: str) -> Callable[[type[PolicyConfig], type[Policy]], type[Policy]]:
    """``register_policy("dp")(DPConfig, DPPolicy)``: make a family available by name."""
    if not name or not isinstance(name, str):
        raise ValueError(f"register_policy: name={name!r} must be a non-empty string")

    def register(config_cls: type[PolicyConfig], policy_cls: type[Policy]) -> type[Policy]:
        if not (isinstance(config_cls, type) and issubclass(config_cls, PolicyConfig)):
            raise ValueError(f"register_policy({name!r}): {config_cls!r} is not a PolicyConfig")
        if not (isinstance(policy_cls, type) and issubclass(policy_cls, Policy)):
            raise ValueError(f"register_policy({name!r}): {policy_cls!r} is not a Policy")
        old = _REGISTRY.get(name)
        if (
            old is not None
            and old != (config_cls, policy_cls)
            and (old[1].__qualname__ != policy_cls.__qualname__)
        ):
            raise ValueError(f"register_policy: name {name!r} is already taken by {old[1]}")
        default_name = config_cls.__dataclass_fields__["name"].default
        if default_name != name:
            raise ValueError(
                f"register_policy({name!r}): {config_cls.__name__}.name defaults to "
                f"{default_name!r}; it must default to {name!r}"
            )
        policy_cls.config_class = config_cls
        _REGISTRY[name] = (config_cls, policy_cls)
        return policy_cls

    return register


def _import_builtins() -> None:
    import importlib

    for mod in _BUILTINS:
        full = f"equimanip.policies.{mod}"
        try:
            importlib.import_module(full)
        except ModuleNotFoundError as e:  # family not written yet; real import errors surface
            if e.name not in (full, f"{full}.model", f"{full}.config"):
                raise


def policy_names() -> list[str]:
    """Names of all registered policies (built-in families are imported first)."""
    _import_builtins()
    return sorted(_REGISTRY)


def _entry(name: str) -> tuple[type[PolicyConfig], type[Policy]]:
    if name not in _REGISTRY:
        _import_builtins()
    if name not in _REGISTRY:
        raise ValueError(f"unknown policy name={name!r}; registered: {sorted(_REGISTRY)}")
    return _REGISTRY[name]


def preset_names(policy: str) -> tuple[str, ...]:
    """The preset names of policy ``policy`` (sorted; "default" = the config's field defaults)."""
    return config_class(policy).preset_names()


def config_class(name: str) -> type[PolicyConfig]:
    return _entry(name)[0]


def policy_class(name: str) -> type[Policy]:
    return _entry(name)[1]


def make_policy(config: PolicyConfig) -> Policy:
    """Build the registered policy of ``config.name``."""
    cfg_cls, pol_cls = _entry(config.name)
    if not isinstance(config, cfg_cls):
        raise ValueError(
            f"make_policy: config.name={config.name!r} needs a {cfg_cls.__name__}; got "
            f"{type(config).__name__}"
        )
    return pol_cls(config)
