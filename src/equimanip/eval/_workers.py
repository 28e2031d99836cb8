"""Jobs in worker processes, with no way for a dead or stuck worker to hang the parent.

``multiprocessing.Pool`` loses the task of a worker that dies (segfault, out-of-memory kill) and
waits for its result forever. Here each worker has its own pipe, the parent knows the job each
worker is running, and it waits on all pipes at once: a worker's death closes its pipe, so it is
seen at once, and a worker past its time limit is killed. Either fails the run, naming the job.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any

__all__ = ["RemoteTraceback", "WorkerFailed", "run_in_workers"]


class RemoteTraceback(Exception):
    """A worker's traceback, as text (set as the ``__cause__`` of the error it led to)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class WorkerFailed(Exception):
    """A worker died, timed out or raised; ``job`` is what it was running (``None``: start-up)."""

    def __init__(self, job: Any, reason: str) -> None:
        super().__init__(reason)
        self.job, self.reason = job, reason


def _worker_main(
    conn: Connection, initializer: Callable[..., None], initargs: tuple, fn: Callable[[Any], Any]
) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's; it stops the workers
    try:
        initializer(*initargs)
        conn.send(("ready", None))
        while (job := conn.recv()) is not None:
            conn.send(("done", fn(job)))
    except EOFError:  # the parent is gone
        return
    except BaseException:
        try:
            conn.send(("failed", traceback.format_exc()))
        except OSError:
            pass


@dataclass
class _Worker:
    proc: Any  # multiprocessing.Process
    conn: Connection
    job: Any = None
    busy: bool = False  # starting up, or running ``job``
    deadline: float | None = None


def _death(proc: Any) -> str:
    proc.join(timeout=5)
    code = proc.exitcode
    if code is not None and code < 0:
        name = signal.Signals(-code).name
        hint = " (often the kernel's out-of-memory killer)" if name == "SIGKILL" else ""
        return f"worker process {proc.pid} was killed by {name}{hint}"
    return f"worker process {proc.pid} exited (exit code {code})"


def run_in_workers(
    jobs: Iterable[Any],
    fn: Callable[[Any], Any],
    *,
    processes: int,
    initializer: Callable[..., None],
    initargs: tuple = (),
    timeout: float | None = None,
    startup_timeout: float | None = None,
    on_result: Callable[[Any, Any], None],
) -> None:
    """Run ``fn(job)`` for every job in ``processes`` spawned workers; ``on_result(job, out)``
    in the parent as each finishes (any order).

    ``initializer(*initargs)`` runs once in each worker first; ``fn``, ``initializer`` and the
    jobs must be picklable (module-level functions). ``timeout``: seconds a worker may spend on
    one job; ``startup_timeout``: on its start-up (spawn, imports, ``initializer``). Raises
    ``WorkerFailed(job, reason)`` as soon as a worker dies, raises or times out (its traceback,
    if any, as the ``__cause__``); the other workers are then killed. Results already passed to
    ``on_result`` stay with the caller.
    """
    ctx = mp.get_context("spawn")
    pending = deque(jobs)
    workers: list[_Worker] = []
    finished = False

    def deadline(limit: float | None) -> float | None:
        return None if limit is None else time.monotonic() + limit

    try:
        for _ in range(min(processes, len(pending))):
            parent_end, child_end = ctx.Pipe()
            proc = ctx.Process(
                target=_worker_main, args=(child_end, initializer, initargs, fn), daemon=True
            )
            proc.start()
            child_end.close()  # the child holds the only other end: its death closes the pipe
            workers.append(_Worker(proc, parent_end, busy=True, deadline=deadline(startup_timeout)))
        while any(w.busy for w in workers):
            busy = [w for w in workers if w.busy]
            ends = [w.deadline for w in busy if w.deadline is not None]
            wait_s = max(0.0, min(ends) - time.monotonic()) if ends else None
            wait([w.conn for w in busy], timeout=wait_s)
            for w in busy:
                if w.conn.poll():
                    try:
                        kind, payload = w.conn.recv()
                    except (EOFError, OSError):
                        raise WorkerFailed(w.job, _death(w.proc)) from None
                    if kind == "failed":
                        last = payload.strip().splitlines()[-1]  # "ValueError: ..."
                        raise WorkerFailed(
                            w.job, f"worker process {w.proc.pid} raised {last}"
                        ) from RemoteTraceback(payload)
                    if kind == "done":
                        on_result(w.job, payload)
                    w.job, w.busy, w.deadline = None, False, None
                    if pending:
                        w.job, w.busy, w.deadline = pending.popleft(), True, deadline(timeout)
                        w.conn.send(w.job)
                elif w.deadline is not None and time.monotonic() > w.deadline:
                    limit, what = (
                        (startup_timeout, "start-up") if w.job is None else (timeout, "one job")
                    )
                    raise WorkerFailed(
                        w.job, f"worker process {w.proc.pid} took more than {limit:g} s on {what}"
                    )
        finished = True
    finally:
        for w in workers:
            if finished:
                try:
                    w.conn.send(None)  # a clean stop
                except OSError:
                    pass
            else:
                w.proc.kill()
        for w in workers:
            w.proc.join(timeout=10)
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join()
            w.conn.close()
