"""``equimanip eval``: roll out a trained run (or a saved policy) in the benchmark settings.

    equimanip eval --run runs/dp3 --task pick_place --settings canonical,se3,sim3 --episodes 20

Writes ``results.json``, ``results.md`` and ``success_rate.png`` to ``--out`` (default
``<run>/eval/<task>``) and prints the table.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from ._evaluate import EVAL_SEED_OFFSET, evaluate, load_for_eval
from ._report import markdown_table

__all__ = ["Args", "main"]


@dataclass(kw_only=True)
class Args:
    """Evaluate a policy.

    run: a training run directory (its EMA policy/) or a saved policy directory; task: task name
    (default: the run's training task); settings: comma-separated (canonical, se3, sim3);
    episodes: per setting; seed_offset: first evaluation seed (disjoint from demonstration
    seeds, which start at 0); workers: parallel processes; out: report directory; gifs: record
    the first N episodes of each setting; max_steps: cap episode length (default: the task's).
    """

    run: Path
    task: str | None = None
    settings: str = "canonical,se3,sim3"
    episodes: int = 20
    seed_offset: int = EVAL_SEED_OFFSET
    workers: int = 1
    out: Path | None = None
    gifs: int = 0
    max_steps: int | None = None
    n_points: int | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        self.run = Path(self.run)
        if not [s for s in self.settings.split(",") if s.strip()]:
            raise ValueError(f"settings={self.settings!r} names no setting")


def main(args: Args) -> int:
    """Evaluate and print the markdown table; returns 0."""
    settings = tuple(s.strip() for s in args.settings.split(",") if s.strip())
    _, info = load_for_eval(args.run)
    task = args.task or info.get("task")
    if not task:
        raise ValueError(f"task is required: run {str(args.run)!r} does not name its task")
    out = args.out if args.out is not None else args.run / "eval" / task
    res = evaluate(
        args.run,
        task,
        settings=settings,
        episodes=args.episodes,
        seed_offset=args.seed_offset,
        workers=args.workers,
        out_dir=out,
        gifs=args.gifs,
        max_steps=args.max_steps,
        n_points=args.n_points,
        progress=args.progress,
    )
    print(markdown_table(res))
    print(
        f"eval: wrote {res['files']['json']}, {res['files']['table']}, "
        f"{res['files']['chart']} ({res['seconds']:.0f} s)",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    import tyro

    raise SystemExit(main(tyro.cli(Args)))
