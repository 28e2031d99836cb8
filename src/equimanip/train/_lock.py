"""One writer per run folder: an exclusive, non-blocking ``flock`` on ``<run>/.lock``.

The mechanism is the dataset store's (``equimanip.data._lock``). The kernel drops a ``flock``
when its process dies (``kill -9`` included), so a lock file left by a killed run never blocks
the next one: the file is only a name to lock plus a note of who held it last (pid, host, start
time, command line), which a refused writer quotes. The file is never
deleted: unlinking a lock file lets two processes lock two different files of the same name.
On a network file system ``flock`` is only as good as the server's lock support.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from ..data._lock import holder_text, try_flock, write_note

__all__ = ["LOCK_FILE", "RunLock", "RunLockedError", "ensure_unlocked"]

LOCK_FILE = ".lock"


class RunLockedError(RuntimeError):
    """Another process is writing the run folder."""


def _refusal(path: Path, fd: int) -> RunLockedError:
    return RunLockedError(
        f"run {str(path.parent)!r} is being written by {holder_text(fd)} (lock {str(path)!r}): "
        "wait for that run to end, or choose another out"
    )


class RunLock:
    """Exclusive lock on the run folder ``run_dir`` (created if missing when acquired).

    ``acquire()`` never waits: it raises :class:`RunLockedError` naming the holder. Two opens of
    the lock conflict even inside one process. Use as ``with RunLock(run): ...`` or
    ``acquire()`` / ``release()``.
    """

    def __init__(self, run_dir: str | os.PathLike) -> None:
        self.path = Path(run_dir) / LOCK_FILE
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> RunLock:
        if self._fd is not None:
            raise RuntimeError(f"RunLock {str(self.path)!r} is already held by this object")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            if not try_flock(fd):
                raise _refusal(self.path, fd)
            write_note(fd)
        except BaseException:
            os.close(fd)  # closing drops the flock if we took it
            raise
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def ensure_unlocked(run_dir: str | os.PathLike) -> None:
    """Raise :class:`RunLockedError` if another writer holds ``run_dir``; creates and writes
    nothing (a command checks this before its slow start, then takes the lock for real)."""
    path = Path(run_dir) / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDWR)
    except FileNotFoundError:
        return
    try:
        if not try_flock(fd):
            raise _refusal(path, fd)
    finally:
        os.close(fd)  # drops the probe's flock
