"""What a run folder holds, to show that a refused command wrote nothing into it."""

from __future__ import annotations

import hashlib
from pathlib import Path


def snapshot(run: Path) -> dict[str, tuple[str, int]]:
    """``relative path -> (sha256 or "dir", mtime_ns)`` of everything under ``run``: a file
    rewritten with the same bytes, or a temporary file created and removed, changes it too."""
    out = {}
    for p in sorted(run.rglob("*")):
        digest = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
        out[str(p.relative_to(run))] = (digest, p.stat().st_mtime_ns)
    return out
