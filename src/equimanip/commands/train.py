"""``equimanip train``: build a registered policy, its dataset from the policy's window, fit the
normalizer, train with the one trainer.

    equimanip train --policy dp3 --data demos.zarr --out runs/dp3 --minutes 5 --preset cpu
    torchrun --nproc_per_node 2 -m equimanip.cli train ...        # data parallel (gloo / nccl)

The run directory receives ``policy/`` (the EMA policy, ``load_policy`` reads it),
``checkpoints/``, ``log.jsonl``, ``train_config.json``, ``policy.json``, ``data.json``,
``overrides.json`` (hyperparameters changed on resume) and ``.lock`` (the writer's lock).

A refused command (bad number, an unknown evaluation task or setting, a device this torch
cannot use, run folder in use, checkpoints present without ``--resume``, other data or
hyperparameters on resume) writes nothing into the run folder, and creates none.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from dataclasses import MISSING
from pathlib import Path
from typing import Annotated, Any, get_type_hints

import torch
import tyro

from equimanip.data import ReplayStore
from equimanip.policies import (
    PolicyConfig,
    config_class,
    config_from_dict,
    config_to_dict,
    make_policy,
    preset_names,
    setting_name,
)
from equimanip.train import TrainConfig, ensure_unlocked, list_checkpoints, parse_override, train

from ._common import note

__all__ = ["Args", "build_policy_config", "main"]

# Each option's help (tyro shows it under the option). The options marked TrainConfig are its
# fields: their types, defaults and range checks are TrainConfig's, not copies of them here.
_POLICY, _DATA, _OUT = (
    "registered policy name: dp, dp3, equibot, e3flow, equact, ...",
    "the demonstration store (zarr, the diffusion_policy layout)",
    "the run directory (policy/, checkpoints/, log.jsonl, ...)",
)
_FROM_CONFIG = "TrainConfig"
# (name, type or _FROM_CONFIG, default (MISSING: required), help), in the order of the options
_OPTIONS: tuple[tuple[str, Any, Any, str], ...] = (
    ("policy", str, MISSING, _POLICY),
    ("data", Path, MISSING, _DATA),
    ("out", Path, MISSING, _OUT),
    ("steps", _FROM_CONFIG, None,
     "training steps (at least one of steps / minutes; with both, whichever ends first)"),
    ("minutes", _FROM_CONFIG, None,
     "a wall-clock budget in minutes, the time already spent on resume included"),
    ("batch_size", _FROM_CONFIG, None, "samples per step, over all processes"),
    ("preset", str, "default",
     "policy sizes: default (the field defaults, the paper's), paper (where it differs), cpu "
     "(the small CPU preset), tiny (test sizes); each family's list: its config's presets"),
    ("set", tyro.conf.UseAppendAction[tuple[tuple[str, ...], ...]], (),
     "policy-config overrides key=value (JSON values; nested fields with dots, e.g. "
     "unet.down_dims=[64,128,256]); every --set adds to the list: --set a=1 --set b=2, or\n"
     "--set a=1 b=2"),
    ("resume", bool, False, "continue the run in out exactly (its saved policy config is used)"),
    ("device", _FROM_CONFIG, None,
     "auto (cuda when available, else cpu), cpu, cuda, cuda:i or mps"),
    ("seed", _FROM_CONFIG, None, "seed of the weights, the sampler and the noise"),
    ("lr", _FROM_CONFIG, None, "peak learning rate (AdamW, cosine schedule after the warm-up)"),
    ("weight_decay", _FROM_CONFIG, None, "AdamW weight decay"),
    ("warmup", _FROM_CONFIG, None, "learning-rate warm-up steps"),
    ("grad_clip", _FROM_CONFIG, None, "clip the gradient norm to this (None: no clipping)"),
    ("ema", _FROM_CONFIG, None, "keep an EMA of the weights; policy/ is the EMA policy"),
    ("ckpt_every", _FROM_CONFIG, None, "steps between checkpoints (0: only at the end)"),
    ("log_every", _FROM_CONFIG, None, "steps between log.jsonl records (0: none)"),
    ("num_workers", _FROM_CONFIG, None, "data-loader worker processes"),
    ("tensorboard", _FROM_CONFIG, None, "also write TensorBoard events into out"),
    ("progress", _FROM_CONFIG, None, "show a progress bar"),
    ("eval_every", _FROM_CONFIG, None,
     "steps between rollouts of the EMA policy in the simulator (0: none)"),
    ("eval_task", _FROM_CONFIG, None,
     "the benchmark task of those rollouts (default: the store's task)"),
    ("eval_settings", _FROM_CONFIG, None, "their settings: canonical, se3, sim3, tilt or tilt:DEG"),
    ("eval_episodes", _FROM_CONFIG, None, "episodes per setting of each evaluation"),
    ("eval_workers", _FROM_CONFIG, None, "evaluation worker processes"),
    ("compile", _FROM_CONFIG, None,
     "torch.compile the loss (the first step pays minutes of compilation, counted in minutes)"),
    ("override", tuple[str, ...], (),
     "on resume, the hyperparameters to change (--override lr, or --override lr,batch_size):\n"
     "they apply from the checkpoint's step on and are recorded in <out>/overrides.json"),
)  # fmt: skip
# the TrainConfig fields that are options of train (the others keep TrainConfig's defaults)
TRAIN_FIELDS = tuple(name for name, kind, _, _ in _OPTIONS if kind is _FROM_CONFIG)
HELP = {name: text for name, _, _, text in _OPTIONS}


def _fields() -> list[tuple[str, Any, Any]]:
    hints = get_type_hints(TrainConfig)
    config = {f.name: f for f in dataclasses.fields(TrainConfig)}
    out = []
    for name, kind, default, text in _OPTIONS:
        if kind is _FROM_CONFIG:
            kind, default = hints[name], config[name].default
        spec = dataclasses.field() if default is MISSING else dataclasses.field(default=default)
        out.append((name, Annotated[kind, tyro.conf.arg(help=text)], spec))
    return out


def _post_init(self) -> None:
    self.data, self.out = Path(self.data), Path(self.out)
    presets = preset_names(self.policy)  # an unknown policy is named here
    if self.preset not in presets:
        raise ValueError(f"preset={self.preset!r} must be one of {presets} ({self.policy!r})")
    # flat: the command line gives one tuple per --set, callers may pass strings
    self.set = tuple(v for item in self.set for v in ((item,) if isinstance(item, str) else item))
    for item in self.set:
        if "=" not in item:
            raise ValueError(f"set: {item!r} must be key=value")
    TrainConfig.check_ranges({name: getattr(self, name) for name in TRAIN_FIELDS}, "train")
    self.override = parse_override(self.override)
    if self.override and not self.resume:
        raise ValueError(
            f"override={self.override} needs resume (it changes a resumed run's hyperparameters)"
        )


def _train_config(self, **changes: Any) -> TrainConfig:
    """The TrainConfig of these arguments (``changes``: fields resolved later, e.g. eval_task)."""
    return TrainConfig(**{**{name: getattr(self, name) for name in TRAIN_FIELDS}, **changes})


Args = dataclasses.make_dataclass(
    "Args",
    _fields(),
    kw_only=True,
    namespace={
        "__doc__": """Train a policy on a demonstration store.

    Example: equimanip train --policy dp3 --data demos.zarr --out runs/dp3 --steps 3000
    --preset cpu  (then: equimanip eval --run runs/dp3)

    On resume, the hyperparameters (batch_size, lr, weight_decay, warmup, grad_clip, ema, seed)
    must equal the run's recorded ones: pass the same values, or name the ones to change in
    --override. Run settings (steps, minutes, ckpt_every, log_every, eval_*, device,
    num_workers, compile, progress, tensorboard) change freely: --steps / --minutes extend a run.
    """,
        "__post_init__": _post_init,
        "train_config": _train_config,
    },
)
Args.__module__ = __name__


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def build_policy_config(
    name: str, preset: str = "default", overrides: tuple[str, ...] = ()
) -> PolicyConfig:
    """The config of policy ``name`` at ``preset`` with ``key=value`` overrides applied."""
    cls = config_class(name)
    doc = config_to_dict(cls.preset(preset))  # an unknown preset is named with the valid ones
    for item in overrides:
        key, _, value = item.partition("=")
        key = setting_name(cls, key.strip())  # an old field name: warned, then the new one
        node = doc
        *parents, leaf = key.split(".")
        for p in parents:
            if not isinstance(node.get(p), dict):
                raise ValueError(f"set: {key!r}: {p!r} is not a nested config of {name!r}")
            node = node[p]
        if leaf not in node:
            raise ValueError(f"set: {name!r} config has no field {key!r}")
        node[leaf] = _parse_value(value)
    return config_from_dict(cls, doc)


def _make_eval_fn(args: Args, task: str, data_info: dict):
    # The trainer is below the evaluator in the layer order: it only receives this callable.
    from equimanip.eval import EvaluationError, evaluate

    def eval_fn(policy, step):
        try:
            res = evaluate(
                policy,
                task,
                settings=args.eval_settings,
                episodes=args.eval_episodes,
                workers=args.eval_workers,
                run_info=data_info,  # observe the clouds of the store (size, table, gripper)
                progress=False,
                out_dir=args.out / "evals" / f"step_{step:08d}",
            )
        except EvaluationError as err:  # a crashed rollout must not end a long training
            print(f"equimanip train: evaluation at step {step} failed: {err}", file=sys.stderr)
            return {}
        return {f"{s}/success": r["success_rate"] for s, r in res["settings"].items()}

    return eval_fn


# what makes two stores the same training data; the path may change (a moved store)
_DATA_FIELDS = (
    "episodes",
    "samples",
    "task",
    "setting",
    "n_points",
    "table_points",
    "gripper_points",
    "point_rgb",
)


def _check_same_data(saved_path: Path, data_info: dict) -> None:
    """A resumed run must train on the data it started on (its data.json is not overwritten).
    Reads only."""
    if not saved_path.is_file():
        return
    saved = json.loads(saved_path.read_text())
    for key in _DATA_FIELDS:
        if key in saved and saved[key] != data_info[key]:
            raise ValueError(
                f"resume: {key}={data_info[key]!r} in data {data_info['data']!r}, but the run "
                f"started on {key}={saved[key]!r} ({saved.get('data')!r}): resume with the run's "
                "own data, or train into a new out"
            )


def _check_device(device: str) -> None:
    """ValueError naming ``device`` when this torch cannot use it (it failed inside the trainer
    with an AssertionError and a traceback)."""
    kind, _, index = device.partition(":")
    if device in ("auto", "cpu"):
        return
    if kind == "cuda" and (not index or index.isdigit()):
        if not torch.cuda.is_available():
            why = f"this torch ({torch.__version__}) is built without CUDA"
            if torch.version.cuda is not None:
                why = (
                    f"torch {torch.__version__} sees no CUDA device (driver, CUDA_VISIBLE_DEVICES)"
                )
            raise ValueError(f"device={device!r}: {why}; use --device cpu (or auto)")
        n = torch.cuda.device_count()
        if index and int(index) >= n and "LOCAL_RANK" not in os.environ:
            raise ValueError(
                f"device={device!r}: only {n} CUDA device{'s' if n != 1 else ''} visible "
                f"(cuda:0 to cuda:{n - 1})"
            )
        return
    if device == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise ValueError(f"device={device!r}: this torch or machine has no MPS (Apple GPU)")
        return
    raise ValueError(f"device={device!r} must be auto, cpu, cuda, cuda:i or mps")


def _check_eval_args(args: Args) -> None:
    """ValueError naming an evaluation task or setting the simulator does not have, before
    anything is written (the first in-run evaluation failed on it, the run folder left)."""
    if args.eval_every == 0 and args.eval_task is None and args.eval_settings == ("canonical",):
        return
    from equimanip.envs import SETTINGS, TASKS, invalid_settings

    if args.eval_task is not None and args.eval_task not in TASKS:
        raise ValueError(
            f"eval_task={args.eval_task!r} is not a benchmark task: one of {sorted(TASKS)}"
        )
    if not args.eval_settings:
        raise ValueError("eval_settings is empty")
    bad = invalid_settings(args.eval_settings)
    if bad:
        raise ValueError(f"eval_settings: {bad} are not in {SETTINGS} (or 'tilt:DEG')")


def _refuse_early(args: Args) -> None:
    """The refusals that need no data, before the slow start (the trainer checks them again,
    with everything else, before its first write). Reads only."""
    ensure_unlocked(args.out)
    if not args.resume and list_checkpoints(args.out):
        raise ValueError(
            f"out={str(args.out)!r} already holds checkpoints: pass --resume to continue the "
            "run, or choose another out"
        )


def main(args: Args) -> int:
    """Train; returns 0 on success."""
    main_rank = os.environ.get("RANK", "0") == "0"  # under torchrun only rank 0 writes
    _check_device(args.device)  # every rank: each one uses a device
    _check_eval_args(args)
    if main_rank:  # another rank may already be inside train(), holding the lock
        _refuse_early(args)
    saved = args.out / "policy.json"
    if args.resume and saved.is_file():
        doc = json.loads(saved.read_text())
        name = doc.get("name")
        if name != args.policy:
            raise ValueError(
                f"resume: run {str(args.out)!r} trained policy {name!r}, not {args.policy!r}"
            )
        config = config_from_dict(config_class(name), doc["config"])
    else:
        config = build_policy_config(args.policy, args.preset, args.set)
    store = ReplayStore.open(args.data)
    torch.manual_seed(args.seed)
    policy = make_policy(config)
    dataset = policy.make_dataset(store)  # the window and keys come from the policy's config
    policy.fit_normalizer(dataset)  # on resume, the checkpoint's statistics replace these

    attrs = dict(getattr(store, "attrs", {}) or {})
    data_info = {
        "data": str(args.data),
        "episodes": store.n_episodes,
        "samples": len(dataset),
        "task": attrs.get("task"),
        "setting": attrs.get("setting"),
        "n_points": attrs.get("n_points"),
        "table_points": attrs.get("table_points", True),
        "gripper_points": attrs.get("gripper_points", True),
        "point_rgb": attrs.get("point_rgb", False),
        # the rate the demonstrations were recorded at: collect's control_hz, a LeRobot
        # import's fps (the policy server's metadata reports it; None: the store does not say)
        "control_hz": attrs.get("control_hz", attrs.get("fps")),
    }
    task = args.eval_task or attrs.get("task")
    eval_fn = None
    if args.eval_every > 0:
        from equimanip.envs import TASKS

        if task not in TASKS:  # None, "multi", or a task recorded elsewhere (robomimic's Lift)
            raise ValueError(
                f"eval_every={args.eval_every} needs eval_task, a benchmark task (the store's "
                f"task is {task!r}, not one of {sorted(TASKS)})"
            )
        eval_fn = _make_eval_fn(args, task, data_info)
    cfg = args.train_config(eval_task=task)
    if args.resume:
        _check_same_data(args.out / "data.json", data_info)
    n_params = sum(p.numel() for p in policy.parameters())
    if main_rank:
        note(
            "train",
            f"{config.name} ({n_params:,} parameters) on {len(dataset)} samples from "
            f"{store.n_episodes} episodes -> {str(args.out)!r}",
        )
    # data.json is written by the trainer, with its own records, once every check passed
    res = train(
        policy,
        dataset,
        cfg,
        args.out,
        resume=args.resume,
        override=args.override,
        eval_fn=eval_fn,
        run_files={"data.json": data_info},
    )
    if main_rank:
        loss = "n/a" if res.final_loss is None else f"{res.final_loss:.4g}"
        note(
            "train",
            f"{res.steps} steps in {res.elapsed_s:.0f} s, final loss {loss}; policy saved to "
            f"{str(args.out / 'policy')!r}",
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main(tyro.cli(Args)))
