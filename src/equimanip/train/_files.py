"""Small files of a run folder, written atomically (equimanip.io: temp file, fsync, rename)."""

from __future__ import annotations

import json
import os
from typing import Any

from equimanip.io import write_text_atomic

__all__ = ["write_json_atomic", "write_text_atomic"]


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=1, default=str) + "\n")
