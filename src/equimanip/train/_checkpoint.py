"""Training checkpoints: safetensors for tensors, JSON for everything else, written atomically.

Layout of ``<run>/checkpoints/``::

    step_00001000/
        model.safetensors       policy weights (normalizer statistics included: they are buffers)
        ema.safetensors         EMA copy of the policy (absent when EMA is off)
        optimizer.safetensors   optimizer tensors, keys ``state/<param index>/<name>``
        rng.safetensors         torch CPU RNG state of every rank (``torch/<rank>``, uint8)
                                and CUDA states (``cuda/<rank>``)
        state.json              step, optimizer param groups and scalar state, scheduler, EMA,
                                sampler position, python/numpy RNG, elapsed time, policy identity
    latest                      name of the newest complete checkpoint directory

A checkpoint is written into ``.tmp-step_…`` and renamed when complete; ``latest`` is replaced
with ``os.replace`` after that, so an interrupted write leaves the previous checkpoint intact and
loadable. Nothing is pickled: ``load_checkpoint`` never executes code from the files.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

__all__ = [
    "CHECKPOINT_DIR",
    "find_latest_checkpoint",
    "list_checkpoints",
    "load_checkpoint",
    "optimizer_from_flat",
    "optimizer_to_flat",
    "save_checkpoint",
]

CHECKPOINT_DIR = "checkpoints"
_STEP_RE = re.compile(r"^step_(\d+)$")


def _tensors_for_safetensors(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    # safetensors refuses shared storage and non-contiguous views: store independent copies.
    return {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}


def _write_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    save_file(_tensors_for_safetensors(tensors), str(path))


def _write_json(path: Path, obj: Any) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())


def optimizer_to_flat(state_dict: dict) -> tuple[dict[str, torch.Tensor], dict]:
    """Split ``optimizer.state_dict()`` into tensors and a JSON-serialisable remainder."""
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for idx, st in state_dict["state"].items():
        for key, value in st.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state/{idx}/{key}"] = value
            else:
                scalars.setdefault(str(idx), {})[key] = value
    groups = [
        {k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()}
        for g in state_dict["param_groups"]
    ]
    return tensors, {"param_groups": groups, "scalars": scalars}


def optimizer_from_flat(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    """Inverse of :func:`optimizer_to_flat`."""
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        _, idx, key = name.split("/", 2)
        state.setdefault(int(idx), {})[key] = value
    for idx, st in meta["scalars"].items():
        state.setdefault(int(idx), {}).update(st)
    groups = []
    for g in meta["param_groups"]:
        g = dict(g)
        if "betas" in g and isinstance(g["betas"], list):
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    return {"state": state, "param_groups": groups}


def list_checkpoints(run_dir: str | os.PathLike) -> list[tuple[int, Path]]:
    """Complete checkpoints of a run as ``(step, path)``, oldest first."""
    root = Path(run_dir) / CHECKPOINT_DIR
    if not root.is_dir():
        return []
    found = []
    for p in root.iterdir():
        m = _STEP_RE.match(p.name)
        if m and p.is_dir() and (p / "state.json").is_file():
            found.append((int(m.group(1)), p))
    return sorted(found)


def find_latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """The newest complete checkpoint of ``run_dir`` (``latest`` first, else the highest step)."""
    root = Path(run_dir) / CHECKPOINT_DIR
    latest = root / "latest"
    if latest.is_file():
        p = root / latest.read_text().strip()
        if (p / "state.json").is_file():
            return p
    found = list_checkpoints(run_dir)
    return found[-1][1] if found else None


def save_checkpoint(
    run_dir: str | os.PathLike,
    step: int,
    *,
    model: dict[str, torch.Tensor],
    ema: dict[str, torch.Tensor] | None,
    optimizer: dict,
    rng: dict[str, torch.Tensor],
    state: dict[str, Any],
    keep: int = 2,
) -> Path:
    """Write checkpoint ``step`` atomically; keep the newest ``keep`` checkpoints.

    ``model``/``ema``: state dicts; ``optimizer``: ``optimizer.state_dict()``; ``rng``: uint8
    tensors; ``state``: JSON-serialisable scalars. Returns the checkpoint directory.
    """
    root = Path(run_dir) / CHECKPOINT_DIR
    root.mkdir(parents=True, exist_ok=True)
    name = f"step_{step:08d}"
    final = root / name
    tmp = root / f".tmp-{name}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        _write_tensors(tmp / "model.safetensors", model)
        if ema is not None:
            _write_tensors(tmp / "ema.safetensors", ema)
        opt_tensors, opt_meta = optimizer_to_flat(optimizer)
        _write_tensors(tmp / "optimizer.safetensors", opt_tensors)
        _write_tensors(tmp / "rng.safetensors", rng)
        _write_json(tmp / "state.json", {**state, "step": step, "optimizer": opt_meta})
        if final.exists():  # re-saving the same step (e.g. final save == periodic save)
            old = root / f".old-{name}"
            if old.exists():
                shutil.rmtree(old)
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    latest_tmp = root / ".latest.tmp"
    latest_tmp.write_text(name)
    os.replace(latest_tmp, root / "latest")
    for _, p in list_checkpoints(run_dir)[:-keep]:
        shutil.rmtree(p, ignore_errors=True)
    return final


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint directory (or a run directory: its newest checkpoint).

    Returns ``{"path", "step", "model", "ema" (or None), "optimizer" (a state dict), "rng",
    "state"}``. Raises FileNotFoundError naming the path when there is none.
    """
    path = Path(path)
    if not (path / "state.json").is_file():
        found = find_latest_checkpoint(path)
        if found is None:
            raise FileNotFoundError(f"no complete checkpoint under {str(path)!r}")
        path = found
    with open(path / "state.json") as f:
        state = json.load(f)
    ema_file = path / "ema.safetensors"
    return {
        "path": path,
        "step": int(state["step"]),
        "model": load_file(str(path / "model.safetensors")),
        "ema": load_file(str(ema_file)) if ema_file.is_file() else None,
        "optimizer": optimizer_from_flat(
            load_file(str(path / "optimizer.safetensors")), state["optimizer"]
        ),
        "rng": load_file(str(path / "rng.safetensors")),
        "state": state,
    }
