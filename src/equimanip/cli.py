"""`equimanip <command> [options]`: one entry point, each command a module with `Args` + `main`.

Commands are imported lazily so that `equimanip check` does not pay for MuJoCo or zarr.
"""

from __future__ import annotations

import importlib
import os
import sys

# command -> module exposing a dataclass `Args` and `main(args) -> int`
COMMANDS: dict[str, tuple[str, str]] = {
    "check": ("equimanip.testing.check", "equivariance table of every registered layer"),
    "collect": ("equimanip.data.collect", "run a scripted expert, write demos to a zarr store"),
    "render": ("equimanip.envs.render", "GIF of an expert rollout"),
    "train": ("equimanip.commands.train", "train a registered policy on a zarr store"),
    "eval": ("equimanip.eval.cli", "evaluate a run under canonical / se3 / sim3"),
    "demo": (
        "equimanip.commands.demo",
        "the main job: collect, train dp3, evaluate, print the table",
    ),
}
BENCHES: dict[str, tuple[str, str]] = {
    "ops": ("equimanip.bench.ops", "time equivariant ops (SO(2) conv vs tensor product, ...)"),
    "env": ("equimanip.bench.env", "control steps per second of the benchmark tasks"),
    "policies": ("equimanip.bench.policies", "inference latency per chunk, policies side by side"),
}


def _usage() -> str:
    lines = ["usage: equimanip <command> [--help]", "", "commands:"]
    lines += [f"  {name:<9} {doc}" for name, (_, doc) in COMMANDS.items()]
    lines += [f"  bench {name:<3} {doc}" for name, (_, doc) in BENCHES.items()]
    return "\n".join(lines)


def _run(module_name: str, prog: str, argv: list[str]) -> int:
    import tyro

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
    args = tyro.cli(module.Args, args=argv, prog=f"equimanip {prog}")
    return int(module.main(args) or 0)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # headless rendering (wrist camera, GIFs) needs EGL; must be set before mujoco is imported
    os.environ.setdefault("MUJOCO_GL", "egl")
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd == "bench":
        if not rest or rest[0] not in BENCHES:
            print(f"equimanip bench: choose one of {sorted(BENCHES)}", file=sys.stderr)
            return 2
        return _run(BENCHES[rest[0]][0], f"bench {rest[0]}", rest[1:])
    if cmd not in COMMANDS:
        print(f"equimanip: unknown command {cmd!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    return _run(COMMANDS[cmd][0], cmd, rest)


if __name__ == "__main__":
    raise SystemExit(main())
