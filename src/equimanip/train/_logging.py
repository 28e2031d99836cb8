"""Run logs: a JSONL file (one record per logged step) and an optional TensorBoard writer."""

from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path
from typing import Any

from ._files import write_text_atomic

__all__ = ["RunLogger", "read_log"]


def _clean(value: Any) -> Any:
    if hasattr(value, "item") and getattr(value, "numel", lambda: 1)() == 1:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def _ends_a_line(path: Path) -> bool:
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() == 0:
            return True
        f.seek(-1, os.SEEK_END)
        return f.read(1) == b"\n"


def read_log(path: str | Path) -> list[dict]:
    """Records of a JSONL log (``<run>/log.jsonl``).

    A last line that does not parse is the record a killed process was writing: it is dropped
    with a warning. Any other line that does not parse raises ValueError naming ``path:line``.
    """
    with open(path, errors="replace") as f:  # a cut can split a character too
        lines = f.read().split("\n")
    while lines and not lines[-1].strip():
        lines.pop()
    records = []
    for i, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as e:
            if i == len(lines):
                warnings.warn(
                    f"{path}: line {i} is incomplete (a write cut short): dropped ({line[:60]!r})",
                    stacklevel=2,
                )
                break
            raise ValueError(f"{path}:{i}: not a JSON record ({e}): {line[:80]!r}") from e
    return records


class RunLogger:
    """Appends records to ``<run>/log.jsonl``; mirrors scalars to TensorBoard when asked.

    ``truncate_after``: drop the records of steps after it (the trainer passes the step it
    starts from: 0 for a fresh run, the checkpoint's step on resume; later records belong to an
    interrupted run and are about to be recomputed). The log is rewritten atomically, which also
    drops a last line cut short by a killed process, so appending starts on a line of its own.
    """

    def __init__(
        self, run_dir: Path, *, tensorboard: bool = False, truncate_after: int | None = None
    ) -> None:
        self.path = run_dir / "log.jsonl"
        if self.path.is_file() and (truncate_after is not None or not _ends_a_line(self.path)):
            last = math.inf if truncate_after is None else truncate_after
            kept = [r for r in read_log(self.path) if r.get("step", 0) <= last]
            write_text_atomic(self.path, "".join(json.dumps(r) + "\n" for r in kept))
        self._file = open(self.path, "a")
        self._tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(run_dir / "tb"))
            except ImportError:
                warnings.warn(
                    "tensorboard is not installed: TensorBoard logging is off", stacklevel=2
                )

    def log(self, record: dict[str, Any]) -> None:
        record = {k: _clean(v) for k, v in record.items()}
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        if self._tb is not None:
            step = record.get("step", 0)
            for k, v in record.items():
                if k != "step" and isinstance(v, (int, float)) and not isinstance(v, bool):
                    self._tb.add_scalar(k, v, step)

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()
