"""Run logs: a JSONL file (one record per logged step) and an optional TensorBoard writer."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Any

__all__ = ["RunLogger", "read_log"]


def _clean(value: Any) -> Any:
    if hasattr(value, "item") and getattr(value, "numel", lambda: 1)() == 1:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def read_log(path: str | Path) -> list[dict]:
    """Records of a JSONL log (``<run>/log.jsonl``)."""
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


class RunLogger:
    """Appends records to ``<run>/log.jsonl``; mirrors scalars to TensorBoard when asked.

    ``truncate_after``: on resume, drop the records of steps after the checkpoint (they belong
    to the interrupted run and are about to be recomputed).
    """

    def __init__(
        self, run_dir: Path, *, tensorboard: bool = False, truncate_after: int | None = None
    ) -> None:
        self.path = run_dir / "log.jsonl"
        if truncate_after is not None and self.path.is_file():
            kept = [r for r in read_log(self.path) if r.get("step", 0) <= truncate_after]
            tmp = self.path.with_suffix(".jsonl.tmp")
            tmp.write_text("".join(json.dumps(r) + "\n" for r in kept))
            tmp.replace(self.path)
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
