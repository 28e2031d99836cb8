"""Training configuration: run settings only (the model's settings live in the policy config)."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

__all__ = [
    "HYPERPARAMETERS",
    "RUN_SETTINGS",
    "TrainConfig",
    "hyperparameter_changes",
    "parse_override",
]

# What the optimisation trajectory depends on: a resume refuses a change unless it is overridden.
HYPERPARAMETERS = (
    "batch_size",
    "lr",
    "weight_decay",
    "betas",
    "warmup",
    "ema",
    "ema_inv_gamma",
    "ema_power",
    "ema_min",
    "ema_max",
    "grad_clip",
    "seed",
)
# How long, where and how visibly the run goes on: free to change on resume.
RUN_SETTINGS = (
    "steps",
    "minutes",
    "ckpt_every",
    "keep_checkpoints",
    "log_every",
    "eval_every",
    "eval_task",
    "eval_settings",
    "eval_episodes",
    "eval_workers",
    "num_workers",
    "device",
    "tensorboard",
    "progress",
    "find_unused_parameters",
    "calibration_steps",
    "compile",
)


@dataclass(kw_only=True)
class TrainConfig:
    """Settings of one training run; independent of the policy.

    Length: ``steps`` (optimizer steps) and/or ``minutes`` (wall clock). With both, training
    stops at whichever comes first and the learning-rate schedule spans ``steps``. With
    ``minutes`` only, the schedule spans the number of steps the measured speed predicts for the
    budget: steps/s since the first ``calibration_steps`` (start-up), re-estimated every
    ``calibration_steps`` (a shared machine's speed drifts); the length is stored in the
    checkpoint, and a resume goes on re-estimating it.

    ``compile``: run the loss (forward; backward through AOTAutograd) through ``torch.compile``.
    The first step pays the compilation (minutes on a CPU), which the ``minutes`` budget and the
    speed estimate count like any other time; the steps after it are faster (the many small ops
    of the vector-neuron U-Net fuse).

    ``batch_size`` is the global batch: under ``torchrun`` each of the ``w`` processes draws
    ``batch_size // w`` samples (it must divide).

    On resume, the fields split in two (``HYPERPARAMETERS`` / ``RUN_SETTINGS``):

    - hyperparameters, which the optimisation trajectory depends on (``batch_size``, ``lr``,
      ``weight_decay``, ``betas``, ``warmup``, ``ema`` and its ``ema_*`` schedule, ``grad_clip``,
      ``seed``): a value other than the checkpoint's is refused unless the field is named in
      ``train(..., override=...)``; an overridden value is used from the checkpoint's step on
      (the new lr through the same schedule, a new batch size in the sampler, ``ema`` on starts a
      fresh average from the resumed weights, off drops it) and recorded in
      ``<run>/overrides.json`` as ``{"step", "field", "old", "new"}``;
    - run settings (``steps``, ``minutes``, checkpoint / log / eval cadence, device, workers,
      ``compile``, ``calibration_steps``, progress, TensorBoard): free to change. A larger
      ``steps`` extends the run and its cosine; ``minutes`` is a total budget including the time
      already spent.
    """

    steps: int | None = None
    minutes: float | None = None
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    warmup: int = 500
    # EMA (Diffusion Policy's power schedule): decay = 1 - (1 + k / inv_gamma) ** -power,
    # clamped to [ema_min, ema_max]; k counts EMA updates after the first one.
    ema: bool = True
    ema_inv_gamma: float = 1.0
    ema_power: float = 0.75
    ema_min: float = 0.0
    ema_max: float = 0.9999
    grad_clip: float | None = 1.0
    ckpt_every: int = 1000
    keep_checkpoints: int = 2
    log_every: int = 50
    eval_every: int = 0
    eval_task: str | None = None
    eval_settings: tuple[str, ...] = ("canonical",)
    eval_episodes: int = 10
    eval_workers: int = 1
    seed: int = 0
    num_workers: int = 0
    device: str = "auto"
    tensorboard: bool = False
    progress: bool = True
    find_unused_parameters: bool = False
    calibration_steps: int = 20
    compile: bool = False

    def __post_init__(self) -> None:
        _check_ranges({f.name: getattr(self, f.name) for f in dataclasses.fields(self)},
                      "TrainConfig", "self.")  # fmt: skip
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"TrainConfig: {self.betas=} must be two numbers in [0, 1)")
        if not (0.0 <= self.ema_min <= self.ema_max < 1.0):
            raise ValueError(
                f"TrainConfig: need 0 <= ema_min <= ema_max < 1, got {self.ema_min=}, "
                f"{self.ema_max=}"
            )
        if not (self.ema_inv_gamma > 0 and self.ema_power > 0) or math.isinf(self.ema_inv_gamma):
            raise ValueError(
                f"TrainConfig: {self.ema_inv_gamma=} and {self.ema_power=} must be > 0"
            )
        if self.device != "auto" and not (
            self.device == "cpu" or self.device.startswith("cuda") or self.device == "mps"
        ):
            raise ValueError(f"TrainConfig: {self.device=} must be auto, cpu, cuda[:i] or mps")
        self.betas = tuple(float(b) for b in self.betas)  # type: ignore[assignment]
        self.eval_settings = tuple(self.eval_settings)

    @staticmethod
    def check_ranges(values: Mapping[str, Any], who: str = "TrainConfig", prefix: str = "") -> None:
        """ValueError naming the first numeric setting of ``values`` (a subset of the fields:
        those missing are skipped) out of its range, and its value: ``"{who}: {prefix}{name}=
        {value!r} must be ..."``; also when neither ``steps`` nor ``minutes`` is set. The
        ranges ``__post_init__`` holds every config to, for a caller that checks its own
        arguments before it builds one (``equimanip train``)."""
        _check_ranges(values, who, prefix)


# (field, smallest value) of the integer settings; None is "not set" where the field allows it
INT_MIN = (
    ("steps", 1),
    ("batch_size", 1),
    ("seed", 0),
    ("warmup", 0),
    ("ckpt_every", 0),
    ("keep_checkpoints", 1),
    ("log_every", 0),
    ("num_workers", 0),
    ("eval_every", 0),
    ("eval_episodes", 1),
    ("eval_workers", 1),
    ("calibration_steps", 1),
)
POSITIVE = ("minutes", "lr", "grad_clip")  # finite and > 0 (or None where allowed)
NON_NEGATIVE = ("weight_decay",)  # finite and >= 0


def _check_ranges(values: Mapping[str, Any], who: str, prefix: str) -> None:
    if values.get("steps") is None and values.get("minutes") is None:
        raise ValueError(f"{who} needs steps or minutes (both are unset)")
    for name, low in INT_MIN:
        value = values.get(name)
        if value is not None and value < low:
            raise ValueError(f"{who}: {prefix}{name}={value!r} must be >= {low}")
    for name in POSITIVE:
        value = values.get(name)
        if value is not None and not (value > 0 and math.isfinite(value)):
            raise ValueError(f"{who}: {prefix}{name}={value!r} must be > 0 and finite")
    for name in NON_NEGATIVE:
        if name in values and not (values[name] >= 0 and math.isfinite(values[name])):
            raise ValueError(f"{who}: {prefix}{name}={values[name]!r} must be >= 0 and finite")


def parse_override(items: Iterable[str]) -> tuple[str, ...]:
    """Hyperparameter names from ``("lr,batch-size", "seed")``-style items (commas or items;
    a flag's ``-`` reads as ``_``).

    Raises ValueError naming a field that is not a hyperparameter.
    """
    names: list[str] = []
    for item in items:
        for name in (n.strip().replace("-", "_") for n in str(item).split(",")):
            if not name:
                continue
            if name not in HYPERPARAMETERS:
                kind = "a run setting, free to change" if name in RUN_SETTINGS else "unknown"
                raise ValueError(
                    f"override: {name!r} is not a hyperparameter ({kind}); hyperparameters: "
                    f"{', '.join(HYPERPARAMETERS)}"
                )
            if name not in names:
                names.append(name)
    return tuple(names)


def _as_json(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))


def hyperparameter_changes(
    saved: Mapping[str, Any] | None, cfg: TrainConfig
) -> list[tuple[str, Any, Any]]:
    """``(field, saved value, cfg value)`` for each hyperparameter that differs from ``saved``
    (a checkpoint's ``train_config``; fields it lacks, as in older checkpoints, are skipped)."""
    if not saved:
        return []
    now = _as_json(dataclasses.asdict(cfg))
    return [
        (name, saved[name], now[name])
        for name in HYPERPARAMETERS
        if name in saved and _as_json(saved[name]) != now[name]
    ]
