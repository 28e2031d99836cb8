"""`equimanip <command> [options]`: one entry point, each command a module with `Args` + `main`.

Commands are imported lazily so that `equimanip check` does not pay for MuJoCo or zarr.

Errors. tyro reports bad arguments (including a ValueError from an `Args.__post_init__`) with
its own message and exit code 2. Once a command runs:
- an expected error -- bad input or a failed environment the user can act on: ValueError,
  OSError (FileNotFoundError, PermissionError, disk full), KeyError (a key missing from user
  data), MemoryError / torch's OutOfMemoryError, or any exception class defined in equimanip
  itself (e.g. `equimanip.eval.EvaluationError`) -- prints `equimanip <command>: error: <message>`
  on stderr and exits 2;
- any other exception is a bug in equimanip: its full traceback is printed, then
  `equimanip <command>: internal error: ...` asking for a report, and the exit code is 1;
- Ctrl-C prints `equimanip <command>: interrupted` and exits 130.
`equimanip --debug <command> ...` (or EQUIMANIP_DEBUG=1) prints the full traceback in every case.
"""

from __future__ import annotations

import importlib
import os
import sys
import traceback

# command -> (module under equimanip.commands exposing a dataclass `Args` and
# `main(args) -> int`, what it does)
_COMMANDS = {
    "check": ("check", "equivariance table of every layer and equivariant policy"),
    "collect": ("collect", "run a scripted expert, write demos to a zarr store"),
    "render": ("render", "GIF of an expert rollout"),
    "train": ("train", "train a registered policy on a zarr store"),
    "import": ("dataset_import", "a LeRobot v3 / robomimic / zarr dataset -> a zarr store"),
    "export": ("dataset_export", "a zarr store -> a LeRobot v3.0 dataset"),
    "eval": ("eval", "evaluate a run under canonical / se3 / sim3 / tilt"),
    "plot": ("plot", "success against the tilt angle from eval results (PNG)"),
    "serve": ("serve", "serve a run to robots over websockets (msgpack + numpy)"),
    "view": ("view", "3-D viewer of a store's episodes (browser, PNG, HTML)"),
    "demo": (
        "demo",
        "the main job: collect, train dp3 and EquiBot side by side, evaluate, table and GIFs",
    ),
}
_BENCHES = {
    "ops": ("bench_ops", "time equivariant ops (SO(2) conv vs tensor product, ...)"),
    "env": ("bench_env", "control steps per second of the benchmark tasks"),
    "policies": ("bench_policies", "inference latency per chunk, policies side by side"),
    "device": (
        "bench_device",
        "every family's paper size trained and run on a GPU (steps/s, memory, latency)",
    ),
}
# command -> (its module, what it does)
COMMANDS: dict[str, tuple[str, str]] = {
    k: (f"equimanip.commands.{m}", doc) for k, (m, doc) in _COMMANDS.items()
}
BENCHES: dict[str, tuple[str, str]] = {
    k: (f"equimanip.commands.{m}", doc) for k, (m, doc) in _BENCHES.items()
}


def _usage() -> str:
    lines = ["usage: equimanip [--debug] <command> [--help]", "", "commands:"]
    lines += [f"  {name:<9} {doc}" for name, (_, doc) in COMMANDS.items()]
    lines += [f"  bench {name:<3} {doc}" for name, (_, doc) in BENCHES.items()]
    lines += ["", "--debug (or EQUIMANIP_DEBUG=1): show the full traceback of an error"]
    return "\n".join(lines)


_EXPECTED = (ValueError, OSError, KeyError, MemoryError)


def _is_expected(err: BaseException) -> bool:
    """An error a user can act on (bad input, a failed environment), not a bug in equimanip."""
    kind = type(err)
    return (
        isinstance(err, _EXPECTED)
        or kind.__name__ == "OutOfMemoryError"  # torch.cuda.OutOfMemoryError, without torch
        or kind.__module__.partition(".")[0] == "equimanip"  # the project's own error classes
    )


def _message(err: BaseException) -> str:
    if isinstance(err, KeyError) and len(err.args) == 1:
        key = err.args[0]  # str(KeyError) is the key's repr: say what it is
        return key if isinstance(key, str) and " " in key else f"missing key {key!r}"
    if isinstance(err, OSError) and err.strerror and err.filename is not None:
        return f"{err.strerror}: {str(err.filename)!r}"  # without "[Errno 2]"
    return str(err) or type(err).__name__


def _report(prog: str, err: BaseException, debug: bool) -> int:
    """Print ``err`` for a user; the exit code (2 expected error, 1 bug, 130 interrupted)."""
    if isinstance(err, KeyboardInterrupt):
        if debug:
            traceback.print_exception(err, file=sys.stderr)
        print(f"equimanip {prog}: interrupted", file=sys.stderr)
        return 130
    if _is_expected(err):
        if debug:
            traceback.print_exception(err, file=sys.stderr)
        print(f"equimanip {prog}: error: {_message(err)}", file=sys.stderr)
        if not debug:
            print(f"(equimanip --debug {prog} ... shows the traceback)", file=sys.stderr)
        return 2
    traceback.print_exception(err, file=sys.stderr)
    print(
        f"equimanip {prog}: internal error: {type(err).__name__}: {err}\n"
        "This is a bug in equimanip: please report it with the traceback above.",
        file=sys.stderr,
    )
    return 1


def _debug_env() -> bool:
    return os.environ.get("EQUIMANIP_DEBUG", "").strip().lower() in ("1", "true", "yes", "on")


def _run(module_name: str, prog: str, argv: list[str], debug: bool = False) -> int:
    import tyro

    try:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name and module_name.startswith(err.name):
                print(
                    f"equimanip: '{prog}' is not available in this build ({module_name})",
                    file=sys.stderr,
                )
                return 2
            raise
        # tyro's own argument errors are SystemExit (not caught here): they keep their output
        args = tyro.cli(module.Args, args=argv, prog=f"equimanip {prog}")
        return int(module.main(args) or 0)
    except (Exception, KeyboardInterrupt) as err:
        return _report(prog, err, debug)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # headless rendering (wrist camera, GIFs) needs EGL; must be set before mujoco is imported
    os.environ.setdefault("MUJOCO_GL", "egl")
    debug = _debug_env()
    while argv and argv[0] == "--debug":  # global flags come before the command
        debug, argv = True, argv[1:]
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd == "bench":
        if not rest or rest[0] not in BENCHES:
            print(f"equimanip bench: choose one of {sorted(BENCHES)}", file=sys.stderr)
            return 2
        return _run(BENCHES[rest[0]][0], f"bench {rest[0]}", rest[1:], debug)
    if cmd not in COMMANDS:
        print(f"equimanip: unknown command {cmd!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    return _run(COMMANDS[cmd][0], cmd, rest, debug)


if __name__ == "__main__":
    raise SystemExit(main())
