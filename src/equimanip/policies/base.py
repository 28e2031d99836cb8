"""The policy protocol, the registry, and checkpoints.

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

import dataclasses
import json
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from equimanip.data.normalizer import Normalizer, default_layout
from equimanip.io import recover_dir, replace_dir, temp_sibling

from .controller import ChunkedController

__all__ = [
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
]

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
KNOWN_OBS_KEYS = ("point_cloud", "agent_pos", "wrist_rgb")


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
    """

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
            if getattr(self, f) < 1:
                raise ValueError(f"{f}={getattr(self, f)} must be >= 1")
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"n_obs_steps - 1 + n_action_steps = {self.n_obs_steps - 1 + self.n_action_steps}"
                f" must be <= {self.horizon=} (executed actions lie inside the horizon)"
            )
        if not self.obs_keys or len(set(self.obs_keys)) != len(self.obs_keys):
            raise ValueError(f"{self.obs_keys=} must be non-empty and without repeats")
        if self.point_dim not in (3, 6):
            raise ValueError(f"{self.point_dim=} must be 3 (xyz) or 6 (xyz + rgb)")

    @classmethod
    def tiny(cls, **kwargs: Any) -> PolicyConfig:
        """The smallest sensible sizes, for tests (parametrized over every registered policy).

        Families override this to shrink their networks; keyword arguments override fields."""
        return cls(**kwargs)

    @classmethod
    def cpu(cls, **kwargs: Any) -> PolicyConfig:
        """The small preset for 2-core CPU training; families override (default: defaults)."""
        return cls(**kwargs)

    @property
    def action_start(self) -> int:
        """Index in a predicted chunk of the action for the latest observation step."""
        return self.n_obs_steps - 1


class Policy(nn.Module):
    """Base class of every policy.

    Subclasses implement :meth:`compute_loss` and :meth:`predict_action`, and may override
    :meth:`key_dims` / :meth:`normalizer_layouts`. ``self.normalizer`` (a
    :class:`~equimanip.data.Normalizer` over ``obs_keys`` + ``"action"``) holds the statistics
    as buffers, so they are saved with the weights.

    Class attributes:
        config_class: the config dataclass.
        equivariance_group: None, or the group the action is exactly equivariant to.
        dataset_kind: ``"sequence"`` (action chunks, :class:`SequenceDataset`) or
            ``"keyframe"`` (:class:`KeyframeDataset`); the trainer builds the dataset from it
            and from the config's window (``n_obs_steps``, ``horizon``, ``obs_keys``).
    """

    config_class: ClassVar[type[PolicyConfig]] = PolicyConfig
    dataset_kind: ClassVar[str] = "sequence"
    # the group whose motions of the scene the policy's action follows exactly ("se3", "sim3");
    # `equimanip check` measures every family that declares one end to end
    equivariance_group: ClassVar[str | None] = None

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        if not isinstance(config, self.config_class):
            raise ValueError(
                f"{type(self).__name__} needs a {self.config_class.__name__}; got "
                f"{type(config).__name__}"
            )
        self.config = config
        self.normalizer = Normalizer(self.normalizer_layouts())

    # ---------------------------------------------------------------- to implement
    def compute_loss(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """Training loss of a batch (raw units; see module docstring) -> (loss (), metrics).

        Metrics are detached 0-dim tensors: the trainer turns them into floats only when it logs
        (a ``float()`` here would sync every step and split a compiled graph)."""
        raise NotImplementedError

    def predict_action(
        self, obs: Mapping[str, Tensor], generator: torch.Generator | None = None
    ) -> Tensor:
        """Observations ``{key or obs/key: (b, n_obs_steps, ...)}`` (world frame) -> action chunk
        (b, horizon, action_dim) in the world frame, raw units."""
        raise NotImplementedError

    def reset(self) -> None:
        """Clear any per-episode state (none by default)."""

    def forward(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """``forward`` is :meth:`compute_loss`, so that ``DistributedDataParallel(policy)(batch)``
        synchronizes gradients (DDP hooks run only through ``forward``)."""
        return self.compute_loss(batch)

    # ---------------------------------------------------------------- data
    def make_dataset(self, store: Any, episodes: Any = None) -> Any:
        """The dataset this policy trains on, built from its config's window: a
        :class:`SequenceDataset` (``dataset_kind="sequence"``) or :class:`KeyframeDataset`.
        Raises ValueError naming a key the store lacks, or a too-short episode."""
        from equimanip.data import KeyframeDataset, SequenceDataset

        c = self.config
        who = f"policy {c.name!r}"
        if self.dataset_kind == "sequence":
            return SequenceDataset(
                store,
                n_obs_steps=c.n_obs_steps,
                horizon=c.horizon,
                n_action_steps=c.n_action_steps,
                obs_keys=c.obs_keys,
                episodes=episodes,
                needed_by=who,
            )
        if self.dataset_kind == "keyframe":
            return KeyframeDataset(store, obs_keys=c.obs_keys, episodes=episodes, needed_by=who)
        raise ValueError(
            f"{type(self).__name__}.dataset_kind={self.dataset_kind!r} must be "
            "'sequence' or 'keyframe'"
        )

    # ---------------------------------------------------------------- normalization
    def key_dims(self) -> dict[str, int]:
        """Last dimension of each normalized key (obs keys and ``"action"``)."""
        dims = {
            "agent_pos": 13,
            "gravity": 3,
            "point_cloud": self.config.point_dim,
            "wrist_rgb": 3,
        }
        out = {}
        for k in self.config.obs_keys:
            if k not in dims:
                raise ValueError(
                    f"{type(self).__name__}: obs key {k!r} has no known dimension; "
                    f"override key_dims() (known: {sorted(dims)})"
                )
            out[k] = dims[k]
        out["action"] = self.config.action_dim
        return out

    def normalizer_layouts(self) -> dict[str, list[tuple[str, int]]]:
        return {k: default_layout(k, d) for k, d in self.key_dims().items()}

    def fit_normalizer(self, data: Any) -> None:
        """Fit statistics from a dataset (anything with ``.store``), a ReplayStore, or a mapping
        ``{key: array (..., D)}``. Point clouds are sliced to ``point_dim`` channels."""
        store = getattr(data, "store", data)
        arrays = {}
        for k in self.normalizer.keys():
            if k not in store:
                raise ValueError(
                    f"policy {self.config.name!r} needs key {k!r}, which the dataset lacks"
                )
            x = store[k]
            arrays[k] = x[..., : self.normalizer.dim(k)]
        self.normalizer.fit(arrays)

    def set_normalizer_stats(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        self.normalizer.set_stats(stats)

    def normalizer_stats(self) -> dict[str, dict[str, Tensor]]:
        return self.normalizer.get_stats()

    # ---------------------------------------------------------------- helpers
    def prepare_obs(self, obs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Check and normalize observations.

        Accepts ``obs/<key>`` or ``<key>`` names; returns ``{key: (b, n_obs_steps, ...)}``
        normalized and cast to the network's dtype, point clouds sliced to ``point_dim``
        channels; ``wrist_rgb`` frames pass as they are (the image encoder checks and
        normalizes them). Raises ValueError
        naming a missing key, a wrong number of steps, or a key holding NaN.
        """
        out = {}
        for k in self.config.obs_keys:
            x = obs.get(f"obs/{k}", obs.get(k))
            if x is None:
                raise ValueError(
                    f"policy {self.config.name!r} needs observation key {k!r}; got {sorted(obs)}"
                )
            if x.ndim < 3 or x.shape[1] != self.config.n_obs_steps:
                raise ValueError(
                    f"observation {k!r} must be (b, n_obs_steps={self.config.n_obs_steps}, ...);"
                    f" got shape {tuple(x.shape)}"
                )
            if k == "wrist_rgb":  # frames go as stored: the image encoder normalizes them
                out[k] = x
                continue
            if not x.is_floating_point():
                raise ValueError(
                    f"observation {k!r} must be a float tensor (world frame, metres); "
                    f"got dtype {x.dtype}"
                )
            if k == "point_cloud":
                x = x[..., : self.config.point_dim]
            # normalized in the statistics' dtype, then the network's: float64 observations
            # (a simulator's, a robot's) are accepted, not passed on to a float32 matmul
            out[k] = self.normalizer.normalize(k, x).to(self.param_dtype)
        return out

    def prepare_action(self, batch: Mapping[str, Tensor]) -> Tensor:
        """Check and normalize ``batch["action"]`` (b, horizon, action_dim)."""
        if "action" not in batch:
            raise ValueError(f"batch needs key 'action'; got {sorted(batch)}")
        a = batch["action"]
        c = self.config
        if a.ndim != 3 or a.shape[1:] != (c.horizon, c.action_dim):
            raise ValueError(
                f"batch['action'] must be (b, horizon={c.horizon}, {c.action_dim}); "
                f"got {tuple(a.shape)}"
            )
        return self.normalizer.normalize("action", a).to(self.param_dtype)

    def raw_action(self, batch: Mapping[str, Tensor]) -> Tensor:
        """Check ``batch["action"]`` (b, horizon, action_dim) world frame and return it as it is
        (families that canonicalise in float64 cast later). ValueError naming the key on a
        missing key, a wrong shape, a non-float dtype, NaN or inf (skipped while tracing)."""
        if "action" not in batch:
            raise ValueError(f"batch needs key 'action'; got {sorted(batch)}")
        a, c = batch["action"], self.config
        if a.ndim != 3 or a.shape[1:] != (c.horizon, c.action_dim):
            raise ValueError(
                f"batch['action'] must be (b, horizon={c.horizon}, {c.action_dim}); "
                f"got {tuple(a.shape)}"
            )
        if not a.is_floating_point():
            raise ValueError(f"batch['action'] must be float; got dtype {a.dtype}")
        if not torch.compiler.is_compiling() and not bool(torch.isfinite(a).all()):
            word = "NaN" if bool(torch.isnan(a).any()) else "inf"
            raise ValueError(f"{word} in batch key 'action'")
        return a

    @property
    def device(self) -> torch.device:
        return next(self.buffers()).device

    @property
    def param_dtype(self) -> torch.dtype:
        """The dtype of the network's parameters (observations are cast to it after their
        normalization)."""
        p = next(self.parameters(), None)
        return torch.get_default_dtype() if p is None else p.dtype

    def extra_repr(self) -> str:
        n = sum(p.numel() for p in self.parameters())
        return f"name={self.config.name!r}, params={n:,}"


# -------------------------------------------------------------------- registry
_REGISTRY: dict[str, tuple[type[PolicyConfig], type[Policy]]] = {}
_BUILTINS = ("dp", "dp3", "equibot", "e3flow", "equact")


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
    cls = config_class(policy)
    names = {"default", *getattr(cls, "presets", {})}
    names |= {n for n in ("tiny", "cpu", "paper") if hasattr(cls, n)}
    return tuple(sorted(names))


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


# -------------------------------------------------------------------- config <-> JSON
def config_to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a (possibly nested) config dataclass."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def config_from_dict(cls: type, d: Mapping[str, Any]) -> Any:
    """Inverse of :func:`config_to_dict`: lists become tuples where the field is a tuple, nested
    dataclasses are rebuilt. An unknown field raises ValueError naming it."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for k, v in d.items():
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
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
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


# -------------------------------------------------------------------- checkpoints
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
