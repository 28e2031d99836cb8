"""Training checkpoints: safetensors for tensors, JSON for everything else, written atomically.

Layout of ``<run>/checkpoints/``::

    step_00001000/
        model.safetensors       policy weights (normalizer statistics included: they are buffers)
        ema.safetensors         EMA copy of the policy (absent when EMA is off)
        optimizer.safetensors   optimizer tensors, keys ``state/<param index>/<name>``
        rng.safetensors         torch CPU RNG state of every rank (``torch/<rank>``, uint8)
                                and CUDA states (``cuda/<rank>``)
        state.json              step, optimizer param groups and scalar state, scheduler, EMA,
                                sampler position, python/numpy RNG, elapsed time, policy identity,
                                and the size and sha256 of each file above (``files``)
    latest                      name of the newest complete checkpoint directory
    .damaged-step_…             a damaged checkpoint a resume stepped over, kept for inspection

A checkpoint is written into ``.tmp-step_…`` and renamed when complete; ``latest`` is replaced
with ``os.replace`` after that, so an interrupted write leaves the previous checkpoint intact and
loadable. Nothing is pickled: ``load_checkpoint`` never executes code from the files. A file that
is truncated, unreadable or differs from its recorded sha256 raises :class:`CheckpointError`
naming it; :func:`load_resume_checkpoint` then steps back to the newest intact checkpoint.
"""

from __future__ import annotations

import hashlib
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
    "CheckpointError",
    "find_latest_checkpoint",
    "list_checkpoints",
    "load_checkpoint",
    "load_resume_checkpoint",
    "optimizer_from_flat",
    "optimizer_to_flat",
    "quarantine_checkpoint",
    "save_checkpoint",
]

CHECKPOINT_DIR = "checkpoints"
_STEP_RE = re.compile(r"^step_(\d+)$")
_DAMAGED = ".damaged-"
_TENSOR_FILES = ("model", "ema", "optimizer", "rng")


class CheckpointError(ValueError):
    """A checkpoint file is damaged (truncated, unreadable, or not the bytes that were saved)."""


def _file_record(path: Path) -> dict[str, Any]:
    digest = hashlib.sha256()  # hashlib.file_digest is 3.11+; the project supports 3.10
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return {"bytes": path.stat().st_size, "sha256": digest.hexdigest()}


def _verify_file(path: Path, record: dict[str, Any] | None) -> None:
    if not path.is_file():
        raise CheckpointError(f"checkpoint file {str(path)!r} is missing")
    if record is None:  # checkpoints older than the ``files`` record: safetensors checks sizes
        return
    size = path.stat().st_size
    if size != record["bytes"]:
        raise CheckpointError(
            f"checkpoint file {str(path)!r} has {size} bytes, {record['bytes']} were saved "
            "(truncated or overwritten)"
        )
    if _file_record(path)["sha256"] != record["sha256"]:
        raise CheckpointError(f"checkpoint file {str(path)!r} differs from its saved sha256")


def _load_tensors(path: Path, record: dict[str, Any] | None) -> dict[str, torch.Tensor]:
    _verify_file(path, record)
    try:
        return load_file(str(path))
    except Exception as e:  # safetensors' own errors name no file
        raise CheckpointError(f"checkpoint file {str(path)!r} is damaged: {e}") from e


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
        files = {
            p.name: _file_record(p)
            for p in (tmp / f"{k}.safetensors" for k in _TENSOR_FILES)
            if p.is_file()
        }
        _write_json(
            tmp / "state.json", {**state, "step": step, "optimizer": opt_meta, "files": files}
        )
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
    """Read a checkpoint directory (or a run directory: its newest checkpoint, as it is).

    Returns ``{"path", "step", "model", "ema" (or None), "optimizer" (a state dict), "rng",
    "state"}``. Raises FileNotFoundError naming the path when there is none, and
    :class:`CheckpointError` naming the file when one is damaged.
    """
    path = Path(path)
    if not (path / "state.json").is_file():
        found = find_latest_checkpoint(path)
        if found is None:
            raise FileNotFoundError(f"no complete checkpoint under {str(path)!r}")
        path = found
    state_file = path / "state.json"
    try:
        state = json.loads(state_file.read_text())
        step = int(state["step"])
        opt_meta = state["optimizer"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"checkpoint file {str(state_file)!r} is damaged: {e!r}") from e
    records = state.get("files") or {}

    def tensors(name: str) -> dict[str, torch.Tensor]:
        file = f"{name}.safetensors"
        return _load_tensors(path / file, records.get(file))

    has_ema = (path / "ema.safetensors").is_file() or "ema.safetensors" in records
    opt_tensors = tensors("optimizer")
    try:
        optimizer = optimizer_from_flat(opt_tensors, opt_meta)
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise CheckpointError(
            f"checkpoint file {str(state_file)!r}: bad optimizer state: {e!r}"
        ) from e
    return {
        "path": path,
        "step": step,
        "model": tensors("model"),
        "ema": tensors("ema") if has_ema else None,
        "optimizer": optimizer,
        "rng": tensors("rng"),
        "state": state,
    }


def _resume_candidates(run_dir: Path) -> list[Path]:
    """``latest`` first (it is what an uninterrupted run would load), then newest to oldest."""
    found = [p for _, p in reversed(list_checkpoints(run_dir))]
    latest = find_latest_checkpoint(run_dir)
    if latest is not None and latest in found:
        found.remove(latest)
        found.insert(0, latest)
    return found


def load_resume_checkpoint(
    run_dir: str | os.PathLike,
) -> tuple[dict[str, Any] | None, list[tuple[Path, str]]]:
    """The newest intact checkpoint of ``run_dir`` and the damaged ones stepped over.

    Returns ``(checkpoint or None when the run has none, [(damaged path, reason), ...])``.
    Raises :class:`CheckpointError` listing every checkpoint when none is intact. Reads only.
    """
    skipped: list[tuple[Path, str]] = []
    for path in _resume_candidates(Path(run_dir)):
        try:
            return load_checkpoint(path), skipped
        except CheckpointError as e:
            skipped.append((path, str(e)))
    if skipped:
        reasons = "; ".join(reason for _, reason in skipped)
        raise CheckpointError(
            f"no intact checkpoint under {str(run_dir)!r} to resume from: {reasons}"
        )
    return None, []


def quarantine_checkpoint(path: str | os.PathLike) -> Path:
    """Move a damaged checkpoint directory aside as ``.damaged-<name>`` (no longer listed,
    kept for inspection); returns the new path."""
    path = Path(path)
    target = path.with_name(f"{_DAMAGED}{path.name}")
    n = 1
    while target.exists():
        n += 1
        target = path.with_name(f"{_DAMAGED}{path.name}-{n}")
    os.replace(path, target)
    return target
