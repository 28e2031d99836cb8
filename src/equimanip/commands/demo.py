"""``equimanip demo``: the main job, end to end on 2 CPU cores in about 15 minutes.

1. collect ``demos`` canonical demonstrations of ``task`` with the scripted expert
   (``<out>/demos.zarr``);
2. train ``dp3`` (CPU preset) for ``minutes`` minutes (``<out>/dp3``; an interrupted run resumes);
3. evaluate the EMA policy in ``settings`` (default canonical and se3) on seeds disjoint from the
   demonstrations' (``<out>/eval``: results.json, results.md, success_rate.png);
4. print the table.

Each step is skipped when its output already exists (``--force`` redoes all of them).
"""

from __future__ import annotations

import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Args", "main"]


@dataclass(kw_only=True)
class Args:
    """Collect -> train dp3 -> evaluate, skipping steps whose output exists.

    out: demo directory; task: built-in task; demos: canonical demonstrations to collect;
    n_points: point-cloud size; minutes: dp3 training budget; batch_size: training batch;
    settings: comma-separated evaluation settings; episodes: evaluation episodes per setting;
    workers: evaluation processes; seed: training seed; force: redo every step.
    """

    out: Path = Path("runs/demo")
    task: str = "pick_place"
    demos: int = 10
    n_points: int = 256
    minutes: float = 7.0
    batch_size: int = 32
    settings: str = "canonical,se3"
    episodes: int = 20
    workers: int = 2
    seed: int = 0
    force: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.demos < 1:
            raise ValueError(f"demos={self.demos} must be >= 1")
        if not self.minutes > 0:
            raise ValueError(f"minutes={self.minutes} must be > 0")
        if self.episodes < 1:
            raise ValueError(f"episodes={self.episodes} must be >= 1")
        for name in ("n_points", "batch_size", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.seed < 0:
            raise ValueError(f"seed={self.seed} must be >= 0")
        if not [s for s in self.settings.split(",") if s.strip()]:
            raise ValueError(f"settings={self.settings!r} names no setting")


def _say(msg: str) -> None:
    print(f"[demo] {msg}", file=sys.stderr, flush=True)


def main(args: Args) -> int:
    """Run the pipeline; returns 0 on success (1 when collection kept too few episodes)."""
    from equimanip.commands import train as train_cli
    from equimanip.data import collect
    from equimanip.eval import cli as eval_cli
    from equimanip.eval._report import markdown_table
    from equimanip.train import find_latest_checkpoint

    t0 = time.perf_counter()
    out = args.out
    demos, run, ev = out / "demos.zarr", out / "dp3", out / "eval"
    if args.force and out.exists():
        for p in (demos, run, ev):
            shutil.rmtree(p, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)

    # always through --resume: a complete store is kept as it is, and one a killed demo left
    # half-collected is finished (a store that merely exists may hold fewer demonstrations)
    _say(f"1/3 collect: {args.demos} canonical {args.task} demonstrations -> {demos}")
    rc = collect.main(
        collect.Args(
            task=args.task,
            setting="canonical",
            episodes=args.demos,
            out=demos,
            n_points=args.n_points,
            table_points=False,  # objects + gripper: what dp3 learns from fastest here
            wrist_rgb=False,
            progress=args.progress,
            resume=True,
        )
    )
    if rc != 0:
        _say("collect kept fewer episodes than asked; stopping")
        return rc

    if (run / "policy" / "config.json").is_file():
        _say(f"2/3 train: {run / 'policy'} exists, skipped")
    else:
        _say(f"2/3 train: dp3 (cpu preset) for {args.minutes:g} min -> {run}")
        train_cli.main(
            train_cli.Args(
                policy="dp3",
                data=demos,
                out=run,
                minutes=args.minutes,
                preset="cpu",
                batch_size=args.batch_size,
                resume=find_latest_checkpoint(run) is not None,
                device="cpu",
                seed=args.seed,
                warmup=200,
                lr=3e-4,
                ckpt_every=200,
                log_every=20,
                progress=args.progress,
            )
        )

    if (ev / "results.json").is_file():
        _say(f"3/3 eval: {ev / 'results.json'} exists, skipped")
        import json

        res = json.loads((ev / "results.json").read_text())
        print(markdown_table(res))
    else:
        _say(f"3/3 eval: {args.settings} x {args.episodes} episodes, {args.workers} workers")
        eval_cli.main(
            eval_cli.Args(
                run=run,
                task=args.task,
                settings=args.settings,
                episodes=args.episodes,
                workers=args.workers,
                out=ev,
                progress=args.progress,
            )
        )
    _say(f"done in {(time.perf_counter() - t0) / 60:.1f} min; chart: {ev / 'success_rate.png'}")
    return 0


if __name__ == "__main__":
    import tyro

    raise SystemExit(main(tyro.cli(Args)))
