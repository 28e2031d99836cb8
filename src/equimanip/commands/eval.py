"""``equimanip eval``: roll out a trained run (or a saved policy) in the benchmark settings.

    equimanip eval --run runs/dp3 --task pick_place --settings canonical,se3,sim3 --episodes 20
    equimanip eval --remote ws://127.0.0.1:8765 --out runs/dp3/eval_remote --episodes 20

Writes ``results.json``, ``results.md`` and ``success_rate.png`` to ``--out`` (default
``<run>/eval/<task>``) and prints the table. A task other than the run's own (its data.json) is
refused without ``--allow-other-task``. An evaluation that stops at a failed episode (a worker
that died, raised or timed out) writes what finished to ``results.partial.*``, prints that
partial table and fails with an error naming the episode.

``--remote ws://HOST:PORT`` (instead of ``--run``) evaluates the policy served there by
``equimanip serve``: the episodes run through the server (each worker its own connection, the
episode seed sent with each reset), so the network path is tested on the benchmark; the
server's run supplies the task and the cloud settings. The token comes from
``$EQUIMANIP_SERVE_TOKEN`` (or ``--token``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from equimanip.eval import (
    EVAL_SEED_OFFSET,
    EvaluationError,
    evaluate,
    markdown_table,
    read_run_info,
)

from ._common import note, pick

__all__ = ["Args", "main"]


@dataclass(kw_only=True)
class Args:
    """Evaluate a policy.

    run: a training run directory (its EMA policy/) or a saved policy directory; task: task name
    (default: the run's training task); settings: comma-separated (canonical, se3, sim3, tilt,
    tilt:DEG; see docs/benchmark.md);
    episodes: per setting; seed_offset: first evaluation seed (disjoint from demonstration
    seeds, which start at 0); workers: parallel processes; out: report directory; gifs: record
    the first N episodes of each setting; max_steps: cap episode length (default: the task's);
    n_points: cloud size (default: the run's); allow_other_task: evaluate on a task other than
    the run's own (recorded in the results); episode_timeout: seconds one episode may take
    before its worker is killed and the evaluation fails (runs episodes in worker processes).
    remote: ws://HOST:PORT of an `equimanip serve` to evaluate instead of --run (needs --out);
    token: the server's token (default $EQUIMANIP_SERVE_TOKEN).
    gravity_obs: what a policy reading ``gravity`` sees: "world" (the physical gravity: world
    -z in the tilt settings) or "workspace" (the workspace's down axis, as the robot's base
    frame gives it; equal to gravity in canonical / se3 / sim3).
    """

    run: Path | None = None
    task: str | None = None
    settings: str = "canonical,se3,sim3"
    episodes: int = 20
    seed_offset: int = EVAL_SEED_OFFSET
    workers: int = 1
    out: Path | None = None
    gifs: int = 0
    max_steps: int | None = None
    n_points: int | None = None
    allow_other_task: bool = False
    episode_timeout: float | None = None
    progress: bool = True
    remote: str | None = None
    token: str | None = None
    gravity_obs: str = "world"

    def __post_init__(self) -> None:
        if (self.run is None) == (self.remote is None):
            raise ValueError(
                "give exactly one of --run DIR (a local run) and --remote ws://HOST:PORT "
                f"(a served policy); got run={self.run}, remote={self.remote!r}"
            )
        if self.remote is not None:
            if not self.remote.startswith(("ws://", "wss://")):
                raise ValueError(f"remote={self.remote!r} must be a URL ws://HOST:PORT")
            if self.out is None:
                raise ValueError("--remote needs --out DIR (there is no run directory to write to)")
        else:
            self.run = Path(self.run)
        if not [s for s in self.settings.split(",") if s.strip()]:
            raise ValueError(f"settings={self.settings!r} names no setting")
        if self.gravity_obs not in ("world", "workspace"):
            raise ValueError(f"gravity_obs={self.gravity_obs!r} must be 'world' or 'workspace'")
        for name, low in (("episodes", 1), ("workers", 1), ("seed_offset", 0), ("gifs", 0)):
            if getattr(self, name) < low:
                raise ValueError(f"{name}={getattr(self, name)} must be >= {low}")
        for name in ("max_steps", "n_points"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1 (or unset)")
        if self.episode_timeout is not None and not self.episode_timeout > 0:
            raise ValueError(f"episode_timeout={self.episode_timeout} must be > 0 (or unset)")


def main(args: Args) -> int:
    """Evaluate and print the markdown table; returns 0. A partial evaluation prints its table
    and raises ``EvaluationError``."""
    if args.remote is not None:
        from equimanip.serve import RemotePolicy

        with RemotePolicy(args.remote, args.token) as remote:
            return _main(args, remote, remote.info.get("task"), f"server {args.remote}")
    return _main(args, args.run, read_run_info(args.run).get("task"), f"run {str(args.run)!r}")


def _main(args: Args, source: object, own_task: str | None, what: str) -> int:
    settings = tuple(s.strip() for s in args.settings.split(",") if s.strip())
    task = args.task or own_task
    if not task:
        raise ValueError(f"task is required: {what} does not name its task")
    out = args.out if args.out is not None else args.run / "eval" / task
    try:
        res = evaluate(
            source,
            task,
            settings=settings,
            out_dir=out,
            **pick(args, "episodes", "seed_offset", "workers", "gifs", "max_steps", "n_points",
                   "allow_other_task", "episode_timeout", "progress", "gravity_obs"),
        )  # fmt: skip
    except EvaluationError as err:
        print(markdown_table(err.results))  # what finished, marked PARTIAL
        raise
    print(markdown_table(res))
    files = res["files"]
    note(
        "eval",
        f"wrote {files['json']}, {files['table']}, {files['chart']} ({res['seconds']:.0f} s)",
    )
    return 0


if __name__ == "__main__":
    import tyro

    raise SystemExit(main(tyro.cli(Args)))
