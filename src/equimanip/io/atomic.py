"""Atomic replacement of a directory (datasets, checkpoints).

The new content is built in a sibling temporary directory; it then replaces the destination by
two renames (``dst -> dst.old-<id>``, ``tmp -> dst``) and the old copy is deleted. An interruption
before the first rename leaves ``dst`` untouched; between the two renames, ``recover_dir`` (called
by every writer and reader) puts the old copy back.
"""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

_OLD = ".old-"
_TMP = ".tmp-"


def temp_sibling(dst: str | os.PathLike) -> Path:
    """A fresh (not yet created) temporary path next to ``dst``, on the same file system."""
    dst = Path(dst)
    return dst.with_name(f"{dst.name}{_TMP}{uuid.uuid4().hex[:8]}")


def recover_dir(dst: str | os.PathLike, *, clean_temp: bool = False) -> None:
    """Undo an interrupted swap: if ``dst`` is missing but a ``dst.old-*`` copy exists, restore it.

    With ``clean_temp`` (writers only), leftover temporary directories ``dst.tmp-*`` are removed.
    """
    dst = Path(dst)
    parent = dst.parent if str(dst.parent) else Path(".")
    if not parent.is_dir():
        return
    olds = sorted(parent.glob(f"{dst.name}{_OLD}*"), key=lambda p: p.stat().st_mtime)
    if not dst.exists() and olds:
        os.rename(olds[-1], dst)
        olds = olds[:-1]
    for p in olds:
        shutil.rmtree(p, ignore_errors=True)
    if clean_temp:
        for p in parent.glob(f"{dst.name}{_TMP}*"):
            shutil.rmtree(p, ignore_errors=True)


def replace_dir(tmp: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Replace directory ``dst`` by the complete directory ``tmp`` (both on one file system)."""
    tmp, dst = Path(tmp), Path(dst)
    if not tmp.is_dir():
        raise ValueError(f"replace_dir: tmp={str(tmp)!r} is not a directory")
    if dst.exists():
        old = dst.with_name(f"{dst.name}{_OLD}{uuid.uuid4().hex[:8]}")
        os.rename(dst, old)
        os.rename(tmp, dst)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, dst)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Replace the file ``path`` by ``data`` in one rename: a reader sees the old or the new
    content, never a part (the temporary file is removed if the write fails)."""
    path = Path(path)
    tmp = temp_sibling(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())  # the bytes are on disk before the rename makes them current
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """``write_bytes_atomic`` of ``text`` (UTF-8)."""
    write_bytes_atomic(path, text.encode())
