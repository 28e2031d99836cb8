"""``equimanip plot``: success against the tilt angle, one line per evaluated run, as a PNG.

    equimanip eval --run runs/e3flow_pick_place --settings tilt:0,tilt:10,tilt:20,tilt:30,tilt:45 \\
        --episodes 50 --out runs/e3flow_pick_place/tilt_curve
    equimanip plot --results e3flow=runs/e3flow_pick_place/tilt_curve/results.json \\
        --results dp3=runs/dp3_pick_place/tilt_curve/results.json --expert --out docs/tilt.png

Each ``--results LABEL=PATH`` is an evaluation's ``results.json``; its ``tilt:DEG`` settings
become the points of one line (success rate with its Wilson 95% band). ``--expert`` adds the
scripted expert on the same task and seeds (the ceiling an imitating policy can reach).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from equimanip.eval.curve import curve_points, plot_tilt_curve

__all__ = ["Args", "main"]


@dataclass(kw_only=True)
class Args:
    """Plot success against the tilt angle from `equimanip eval` results (tilt:DEG settings).

    results: LABEL=PATH of a results.json, once per line (repeat the flag); out: the PNG;
    expert: add the scripted expert's success on the same task and seeds; title: the plot's title.
    """

    results: list[str] = field(default_factory=list)
    out: Path = Path("tilt_curve.png")
    expert: bool = False
    title: str | None = None

    def __post_init__(self) -> None:
        if not self.results:
            raise ValueError("results: give at least one --results LABEL=PATH")
        for item in self.results:
            label, sep, path = item.partition("=")
            if not sep or not label.strip() or not path.strip():
                raise ValueError(
                    f"results={item!r} must be LABEL=PATH (e.g. e3flow=a/results.json)"
                )
        if self.out.suffix.lower() != ".png":
            raise ValueError(f"out={str(self.out)!r} must name a .png file")


def _read(path: str) -> dict[str, Any]:
    p = Path(path)
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"results file {str(p)!r} does not exist") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"results file {str(p)!r} is not JSON: {e}") from None


def _expert_line(task: str, degrees: list[float], seeds: range) -> list[tuple[float, int, int]]:
    from equimanip.envs.verify import expert_rollout

    return [
        (d, sum(expert_rollout(task, f"tilt:{d:g}", s).success for s in seeds), len(seeds))
        for d in degrees
    ]


def main(args: Args) -> int:
    lines: dict[str, list[tuple[float, int, int]]] = {}
    tasks, seeds = set(), set()
    for item in args.results:
        label, _, path = item.partition("=")
        res = _read(path.strip())
        lines[label.strip()] = curve_points(res)
        tasks.add(res.get("task"))
        off, n = int(res.get("seed_offset", 0)), int(res.get("episodes_per_setting", 0))
        seeds.add((off, n))
    if args.expert:
        if len(tasks) != 1 or len(seeds) != 1:
            raise ValueError(
                "--expert needs every result on one task and seeds; got tasks "
                f"{sorted(map(str, tasks))} and (seed_offset, episodes) {sorted(seeds)}"
            )
        (off, n), task = seeds.pop(), tasks.pop()
        degrees = sorted({p[0] for pts in lines.values() for p in pts})
        lines["expert"] = _expert_line(task, degrees, range(off, off + n))
    task = ", ".join(sorted(map(str, tasks)))
    out = plot_tilt_curve(lines, args.out, args.title or f"{task}: success against tilt")
    for label, pts in lines.items():
        print(f"{label}: " + ", ".join(f"{d:g}° {s}/{n}" for d, s, n in pts))
    print(f"wrote {out}")
    return 0
