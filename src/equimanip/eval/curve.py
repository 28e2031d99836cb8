"""Success against the tilt angle: the points of an evaluation's ``tilt:DEG`` settings and their
plot (one line per evaluated run, Wilson 95% bands). ``equimanip plot`` is
``equimanip.commands.plot``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ._stats import wilson_interval

__all__ = ["curve_points", "plot_tilt_curve"]


def curve_points(results: dict[str, Any]) -> list[tuple[float, int, int]]:
    """(degrees, successes, episodes) for each ``tilt:DEG`` setting of an evaluation's results,
    sorted by angle; ValueError when it has none."""
    pts = []
    for name, row in results.get("settings", {}).items():
        kind, sep, deg = name.partition(":")
        if kind == "tilt" and sep:
            pts.append((float(deg), int(row["successes"]), int(row["episodes"])))
    if not pts:
        raise ValueError(
            f"results of {results.get('policy', '?')!r} have no tilt:DEG setting (has "
            f"{sorted(results.get('settings', {}))}); evaluate with --settings tilt:0,tilt:15,..."
        )
    return sorted(pts)


def plot_tilt_curve(
    lines: dict[str, list[tuple[float, int, int]]], path: str | Path, title: str = ""
) -> Path:
    """One line per label of (degrees, successes, episodes) points with Wilson 95% bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.6, 3.6), dpi=110)
    for label, pts in lines.items():
        x = [p[0] for p in pts]
        y = [p[1] / p[2] for p in pts]
        ci = [wilson_interval(p[1], p[2]) for p in pts]
        style = dict(color="0.4", linestyle="--") if label == "expert" else {}
        ax.plot(x, y, marker="o", label=label, **style)
        ax.fill_between(x, [c[0] for c in ci], [c[1] for c in ci], alpha=0.15, **(
            {"color": "0.4"} if label == "expert" else {}))  # fmt: skip
    ax.set_xlabel("tilt of the workspace (degrees), gravity world −z")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        fig.savefig(tmp, format="png")
        tmp.replace(path)  # never a half-written picture in place of a good one
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return path
