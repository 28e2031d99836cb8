"""``Policy``: the base class of every family (the protocol, its data, normalization and
observation checks)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from equimanip.data.normalizer import Normalizer, default_layout

from ._config import PolicyConfig

__all__ = ["KNOWN_OBS_KEYS", "Policy"]

KNOWN_OBS_KEYS = ("point_cloud", "agent_pos", "wrist_rgb")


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
