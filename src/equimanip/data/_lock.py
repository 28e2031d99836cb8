"""One writer per dataset store: an exclusive ``flock`` on ``.<store name>.lock`` beside it.

The mechanism of the training run lock (``equimanip.train._lock``), at the store: the kernel
drops a ``flock`` when its process dies (``kill -9`` included), so a lock left by a killed writer
never blocks the next one; the file records who held it last (pid, host, start time, command
line), which a refused writer quotes, and is never deleted (unlinking a lock file lets two
processes lock two different files of the same name). The file is beside the store, not in it:
a new store replaces the whole directory by a rename.

Locks are re-entrant within a process (``collect`` holds its store's lock for the whole run and
each append it makes takes it again). On a network file system ``flock`` is only as good as the
server's lock support.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

__all__ = ["StoreLock", "StoreLockedError", "holder_text", "lock_path", "try_flock", "write_note"]

_held: dict[str, list[Any]] = {}  # lock file -> [fd, depth], this process's locks
_guard = threading.Lock()


class StoreLockedError(RuntimeError):
    """Another process is writing the dataset store."""


def lock_path(store: str | os.PathLike) -> Path:
    """The lock file of the store at ``store``: ``.<name>.lock`` in the same folder."""
    store = Path(os.path.abspath(store))
    return store.with_name(f".{store.name}.lock")


def holder_text(fd: int) -> str:
    """Who holds the lock file open as ``fd``, from the note its holder wrote."""
    try:
        size = os.fstat(fd).st_size
        info: dict[str, Any] = json.loads(os.pread(fd, size, 0).decode() or "{}")
    except (OSError, ValueError):
        info = {}
    if not isinstance(info, dict) or "pid" not in info:
        return "a process that has not recorded itself yet"
    return f"pid {info['pid']} on {info.get('host', '?')}, since {info.get('started', '?')}"


def try_flock(fd: int) -> bool:
    """Take an exclusive flock on ``fd`` without waiting; False when another holds it."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return False
        raise
    return True


def write_note(fd: int) -> None:
    """Record this process (pid, host, start time, command line) in the lock file ``fd``."""
    note = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "argv": sys.argv,
    }
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(note) + "\n").encode(), 0)


class StoreLock:
    """Exclusive lock on the store at ``store`` (which need not exist yet; its folder is
    created). ``acquire(wait=0)`` raises :class:`StoreLockedError` naming the holder if another
    process holds it after ``wait`` seconds. Use as ``with StoreLock(path): ...``."""

    def __init__(self, store: str | os.PathLike, *, wait: float = 0.0) -> None:
        self.store = Path(store)
        self.path = lock_path(store)
        self.wait = float(wait)
        self._mine = False

    def acquire(self, wait: float | None = None) -> StoreLock:
        if self._mine:
            raise RuntimeError(f"StoreLock {str(self.path)!r} is already held by this object")
        key = str(self.path)
        with _guard:
            if key in _held:  # this process holds it: re-entrant
                _held[key][1] += 1
                self._mine = True
                return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        deadline = time.monotonic() + (self.wait if wait is None else float(wait))
        try:
            while not try_flock(fd):
                if time.monotonic() >= deadline:
                    raise StoreLockedError(
                        f"dataset store {str(self.store)!r} is being written by "
                        f"{holder_text(fd)} (lock {key!r}): wait for that writer to end "
                        "(a collect, import or append), or choose another out"
                    )
                time.sleep(0.02)
            write_note(fd)
        except BaseException:
            os.close(fd)  # closing drops the flock if we took it
            raise
        with _guard:
            _held[key] = [fd, 1]
        self._mine = True
        return self

    def release(self) -> None:
        if not self._mine:
            return
        self._mine = False
        key = str(self.path)
        with _guard:
            entry = _held[key]
            entry[1] -= 1
            if entry[1] > 0:
                return
            del _held[key]
        fcntl.flock(entry[0], fcntl.LOCK_UN)
        os.close(entry[0])

    def __enter__(self) -> StoreLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
