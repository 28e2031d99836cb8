"""Evaluation reports: results.json, a markdown table, a PNG bar chart."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["markdown_table", "plot_success", "write_report"]


def markdown_table(results: dict[str, Any]) -> str:
    """One row per setting: success rate, Wilson 95% interval, episodes, mean episode length."""
    lines = [
        f"**{results.get('policy', '?')}** on `{results['task']}` "
        f"(seeds {results['seed_offset']}+)",
        "",
        "| setting | success | 95% CI (Wilson) | episodes | mean steps |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, r in results["settings"].items():
        lines.append(
            f"| {name} | {100 * r['success_rate']:.0f}% ({r['successes']}/{r['episodes']}) | "
            f"{100 * r['ci_low']:.0f}–{100 * r['ci_high']:.0f}% | {r['episodes']} | "
            f"{r['mean_steps']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def plot_success(results: dict[str, Any], path: str | os.PathLike) -> Path:
    """Bar chart of the success rate per setting with Wilson 95% error bars (matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["settings"])
    rates = [results["settings"][s]["success_rate"] for s in names]
    lo = [max(0.0, r - results["settings"][s]["ci_low"]) for s, r in zip(names, rates)]
    hi = [max(0.0, results["settings"][s]["ci_high"] - r) for s, r in zip(names, rates)]
    fig, ax = plt.subplots(figsize=(1.6 + 1.2 * len(names), 3.2), dpi=100)
    colors = ["#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3"]
    ax.bar(
        names,
        rates,
        yerr=[lo, hi],
        capsize=6,
        color=[colors[i % len(colors)] for i in range(len(names))],
    )
    for i, r in enumerate(rates):
        ax.text(i, min(r + 0.03, 0.97), f"{100 * r:.0f}%", ha="center", va="bottom")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    n = max(r["episodes"] for r in results["settings"].values())
    ax.set_title(f"{results.get('policy', '?')} · {results['task']} ({n} episodes)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def write_report(results: dict[str, Any], out_dir: str | os.PathLike) -> dict[str, Path]:
    """Write ``results.json``, ``results.md`` and ``success_rate.png`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": out / "results.json",
        "table": out / "results.md",
        "chart": out / "success_rate.png",
    }
    tmp = paths["json"].with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=1))
    os.replace(tmp, paths["json"])
    paths["table"].write_text(markdown_table(results))
    plot_success(results, paths["chart"])
    return paths
