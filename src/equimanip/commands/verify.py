"""``python -m equimanip.commands.verify [symmetry|tilt]``: the checks behind the benchmark's
claims (``make repro-envs``), as tables: exact scene symmetry and expert success per task, or
expert success and at-rest motion against the tilt angle (``equimanip.envs.verify``).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from equimanip.envs import TASKS
from equimanip.envs.base import TILT_MAX_DEG, parse_setting
from equimanip.envs.verify import symmetry_table, tilt_table

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m equimanip.commands.verify",
        description="Symmetry and expert checks of the benchmark (no argument: symmetry + expert "
        "success in canonical / se3 / sim3; 'tilt': expert success and at-rest motion against "
        "the tilt angle, gravity kept world -z).",
    )
    ap.add_argument("what", nargs="?", choices=("symmetry", "tilt"), default="symmetry")
    ap.add_argument("--seeds", type=int, default=100, help="episodes per row (seeds 0..N-1)")
    ap.add_argument("--degrees", default="0,15,30,45", help="tilt angles, comma-separated")
    ap.add_argument("--tasks", default=",".join(TASKS), help="tasks, comma-separated")
    a = ap.parse_args(argv)
    if a.seeds < 1:
        ap.error(f"--seeds must be >= 1, got {a.seeds}")
    if a.what == "symmetry":
        return 0 if symmetry_table(n_seeds=a.seeds) else 1
    tasks = [t.strip() for t in a.tasks.split(",") if t.strip()]
    bad = [t for t in tasks if t not in TASKS]
    if bad or not tasks:
        ap.error(f"--tasks: {bad or a.tasks!r} not among {sorted(TASKS)}")
    try:
        degrees = [float(d) for d in a.degrees.split(",") if d.strip()]
        for d in degrees:
            parse_setting(f"tilt:{d:g}")
    except ValueError as e:
        ap.error(f"--degrees={a.degrees!r}: {e}")
    print(f"tilt setting: gravity world -z; default largest tilt {TILT_MAX_DEG:g}°")
    tilt_table(tasks, degrees, range(a.seeds))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
