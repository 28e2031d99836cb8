"""Where a run starts from, and what it may change: read-only checks before the first write."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from ._checkpoint import CHECKPOINT_DIR, list_checkpoints, load_resume_checkpoint
from ._files import write_json_atomic

__all__ = [
    "OVERRIDES_FILE",
    "RESERVED_FILES",
    "check_run_files",
    "record_overrides",
    "refuse_changes",
    "resume_point",
    "run_signature",
]

OVERRIDES_FILE = "overrides.json"
# files of the run folder the trainer writes itself; ``run_files`` may not name them
RESERVED_FILES = frozenset(
    {"train_config.json", "policy.json", "log.jsonl", OVERRIDES_FILE, CHECKPOINT_DIR, "policy"}
)

Change = tuple[str, Any, Any]  # (field, value in the checkpoint, value now)


def resume_point(
    run_dir: Path, resume: bool
) -> tuple[dict[str, Any] | None, list[tuple[Path, str]]]:
    """The checkpoint to start from (None: a fresh run) and the damaged ones stepped over.

    Without ``resume`` a run folder holding checkpoints is refused (intact or not: they are
    somebody's training). Reads only.
    """
    if not resume:
        if list_checkpoints(run_dir):
            raise ValueError(
                f"out_dir={str(run_dir)!r} already holds checkpoints: pass resume=True to "
                "continue the run, or choose another out_dir"
            )
        return None, []
    return load_resume_checkpoint(run_dir)


def run_signature(run_dir: Path) -> tuple[Any, ...]:
    """What the checks above read, to see that nobody changed it before the lock was taken."""
    latest = run_dir / CHECKPOINT_DIR / "latest"
    try:
        latest_text = latest.read_text()
    except OSError:
        latest_text = None
    return tuple(p.name for _, p in list_checkpoints(run_dir)), latest_text


def _fmt(changes: Iterable[Change]) -> str:
    return ", ".join(f"{name}: {old!r} -> {new!r}" for name, old, new in changes)


def refuse_changes(changes: list[Change], overridable: Iterable[str], ckpt: Mapping) -> None:
    """ValueError naming each changed hyperparameter not in ``overridable``."""
    allowed = set(overridable)
    refused = [c for c in changes if c[0] not in allowed]
    if refused:
        names = ",".join(name for name, _, _ in refused)
        raise ValueError(
            f"resume: hyperparameters differ from checkpoint {str(ckpt['path'])!r} (step "
            f"{ckpt['step']}): {_fmt(refused)}. Pass the run's values to continue it as it was, "
            f"or override them (override=({names!r},), --override {names}) to change them from "
            f"step {ckpt['step']} on"
        )


def record_overrides(run_dir: Path, step: int, changes: list[Change]) -> list[str]:
    """Update ``<run>/overrides.json``: entries of steps before ``step`` are kept (the resumed
    checkpoint includes them), later ones belonged to an abandoned continuation, and this
    start's changes are appended. Returns one line per change for the user. Writes only when
    the list changes."""
    path = run_dir / OVERRIDES_FILE
    old: list[dict[str, Any]] = []
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except ValueError as e:
            raise ValueError(f"{str(path)!r} is not valid JSON: {e}") from e
    new = [o for o in old if int(o.get("step", 0)) < step]
    new += [{"step": step, "field": f, "old": a, "new": b} for f, a, b in changes]
    if new != old:
        write_json_atomic(path, new)
    return [f"resume: override {f}: {a!r} -> {b!r} from step {step}" for f, a, b in changes]


def check_run_files(run_files: Mapping[str, Any] | None) -> dict[str, Any]:
    """``run_files`` of ``train``: plain file names in the run folder, none of the trainer's."""
    files = dict(run_files or {})
    for name in files:
        if os.path.basename(name) != name or name.startswith(".") or name in RESERVED_FILES:
            raise ValueError(
                f"run_files: {name!r} must be a plain file name, not one of the trainer's "
                f"{sorted(RESERVED_FILES)}"
            )
    return files
