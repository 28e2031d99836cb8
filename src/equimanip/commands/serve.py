"""``equimanip serve``: a trained run behind a websocket, for a robot (or ``eval --remote``).

    equimanip serve --run runs/dp3                       # ws://127.0.0.1:8765, this machine only
    EQUIMANIP_SERVE_TOKEN=s3cret equimanip serve --run runs/dp3 --host 0.0.0.0 --port 9000
    equimanip serve --run runs/dp3 --port 0 --ready-file /tmp/dp3.json   # a free port, told

Loads the run as the evaluator does (its EMA ``policy/``, its ``data.json``) and serves until
Ctrl-C or SIGTERM (exit 0). Once listening it prints ONE JSON line on stdout, ``{"event":
"listening", "host", "port", "url", "pid"}`` (nothing else is written to stdout), a line for
people on stderr, and with ``--ready-file PATH`` writes the same ``{"host", "port", "url",
"pid"}`` to PATH atomically (a reader never sees part of it; an old file at PATH is removed at
start-up, and the file on a clean stop). Each connection gets its own controller and
observation history; docs/serve.md is the protocol, ``equimanip.serve.PolicyClient`` a
client. Binds to 127.0.0.1 unless ``--host`` says otherwise; listening on another interface
without a token prints a warning.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import sys
from dataclasses import dataclass
from pathlib import Path

from ._common import at_least, in_range

__all__ = ["Args", "main"]

_LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")


@dataclass(kw_only=True)
class Args:
    """Serve a trained policy over websockets (msgpack + numpy arrays).

    Example: equimanip serve --run runs/dp3 --port 8765  (then: equimanip eval --remote
    ws://127.0.0.1:8765 --out runs/dp3/eval_remote, or equimanip.serve.PolicyClient)

    run: a training run directory (its EMA policy/) or a saved policy directory; host: the
    interface to listen on (127.0.0.1: this machine only; 0.0.0.0: every interface); port:
    0 picks a free one; token: a shared secret every client must send (default
    $EQUIMANIP_SERVE_TOKEN; prefer the variable: arguments are visible to other users);
    device: cpu or cuda[:i]; threads: torch threads for inference (default: half the cores,
    at most 4: threads that compete with other work for the cores slow every call);
    max_message_mb: larger requests are answered with an error; max_batch: the most requests
    of different connections run as one batched forward of the policy (1: each alone);
    batch_window_ms: the most a request waits for others to batch with; ready_file: once
    listening, write {"host", "port", "url", "pid"} there as JSON (atomically; removed on a
    clean stop), for a supervisor that started the server with --port 0; verbose: log every
    connection and refused request.
    """

    run: Path
    host: str = "127.0.0.1"
    port: int = 8765
    token: str | None = None
    device: str = "cpu"
    threads: int | None = None
    max_message_mb: float = 16.0
    max_batch: int = 8
    batch_window_ms: float = 5.0
    ready_file: Path | None = None
    verbose: bool = False

    def __post_init__(self) -> None:
        self.run = Path(self.run)
        if self.ready_file is not None:
            self.ready_file = Path(self.ready_file)
        in_range(self, "port", 0, 65535, "0: a free port")
        at_least(self, 1, "threads", note="or unset: the cores")
        if not self.max_message_mb * 2**20 >= 1024:
            raise ValueError(f"max_message_mb={self.max_message_mb} must be >= 0.001")
        at_least(self, 1, "max_batch", note="1: no batching")
        in_range(self, "batch_window_ms", 0, 1000)
        if self.token == "":
            raise ValueError("token='' is empty: give a secret or leave it unset")


def _check_ready_file(path: Path) -> None:
    """Refuse a ready file that could not be written, before the slow load; remove an old one
    (a supervisor polling for the file must not read a server that is gone)."""
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(2, "ready_file: no such directory", str(parent))
    if path.is_dir():
        raise IsADirectoryError(21, "ready_file: is a directory", str(path))
    path.unlink(missing_ok=True)


def _check_device(device: str) -> None:
    """ValueError naming a device this torch cannot use, before the load (moving the policy
    there failed with an AssertionError and a traceback)."""
    import torch

    kind = device.partition(":")[0]
    if kind == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            f"device={device!r}: torch {torch.__version__} has no usable CUDA device (built "
            f"{'without CUDA' if torch.version.cuda is None else 'with CUDA, none visible'}); "
            "use --device cpu"
        )
    if kind == "mps" and not (getattr(torch.backends, "mps", None) and
                              torch.backends.mps.is_available()):  # fmt: skip
        raise ValueError(f"device={device!r}: this torch or machine has no MPS (Apple GPU)")


def main(args: Args) -> int:
    """Load the run, serve until interrupted; returns 0."""
    import torch

    from equimanip.io import write_text_atomic
    from equimanip.serve import TOKEN_ENV
    from equimanip.serve.server import PolicyServer, default_threads

    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    token = args.token if args.token is not None else os.environ.get(TOKEN_ENV) or None
    _check_device(args.device)
    if args.ready_file is not None:
        _check_ready_file(args.ready_file)
    threads = args.threads or default_threads()
    torch.set_num_threads(threads)
    server = PolicyServer.from_run(
        args.run,
        device=args.device,
        token=token,
        threads=threads,
        max_message_bytes=int(args.max_message_mb * 2**20),
        max_batch=args.max_batch,
        batch_window_ms=args.batch_window_ms,
    )
    if args.host not in _LOCAL_HOSTS and token is None:
        print(
            f"equimanip serve: warning: listening on {args.host} without a token: anyone who "
            f"can reach this port can run the policy (set ${TOKEN_ENV})",
            file=sys.stderr,
        )

    def ready(url: str) -> None:
        where = {"host": args.host, "port": server.port, "url": url, "pid": os.getpid()}
        if args.ready_file is not None:
            write_text_atomic(args.ready_file, json.dumps(where) + "\n")
        print(json.dumps({"event": "listening", **where}), flush=True)  # for programs: stdout
        m = server.metadata
        print(
            f"equimanip serve: {m['policy']} from {str(args.run)!r} on {url} "
            f"(obs {', '.join(m['obs'])}; {m['n_action_steps']} of {m['horizon']} actions "
            f"per chunk; token {'required' if token else 'off'}; Ctrl-C stops)",
            file=sys.stderr,
            flush=True,
        )

    async def run() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):  # not on Windows
                loop.add_signal_handler(sig, stop.set)
        await server.serve(args.host, args.port, stop=stop, ready=ready)

    try:
        asyncio.run(run())
    except KeyboardInterrupt:
        pass
    finally:
        if args.ready_file is not None:  # no stale address left for a supervisor to read
            args.ready_file.unlink(missing_ok=True)
    print("equimanip serve: stopped", file=sys.stderr)
    return 0


if __name__ == "__main__":
    import tyro

    raise SystemExit(main(tyro.cli(Args, prog="equimanip serve")))
