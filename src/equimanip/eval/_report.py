"""Evaluation reports: results.json, a markdown table, a PNG bar chart.

A partial evaluation (it stopped at a failed episode) is written to ``results.partial.*``, so
that a complete ``results.json`` from an earlier run is not replaced by fewer episodes, and a
step that skips work when ``results.json`` exists does not take a partial run for a finished one.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from equimanip.io import temp_sibling

__all__ = ["markdown_table", "plot_success", "report_paths", "write_report"]


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.0f}"


def markdown_table(results: dict[str, Any]) -> str:
    """One row per setting: success rate, Wilson 95% interval, episodes, mean episode length;
    a header line for a run evaluated on another task, a footer for a partial evaluation."""
    head = f"**{results.get('policy', '?')}** on `{results['task']}`"
    if results.get("other_task"):
        head += f" (trained on `{results['trained_task']}`)"
    lines = [
        f"{head} (seeds {results['seed_offset']}+)",
        "",
        "| setting | success | 95% CI (Wilson) | episodes | mean steps |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, r in results["settings"].items():
        if r["episodes"] == 0:
            lines.append(f"| {name} | – (0/0) | – | 0 | – |")
            continue
        lines.append(
            f"| {name} | {_pct(r['success_rate'])}% ({r['successes']}/{r['episodes']}) | "
            f"{_pct(r['ci_low'])}–{_pct(r['ci_high'])}% | {r['episodes']} | "
            f"{r['mean_steps']:.1f} |"
        )
    agreement = _seed_agreement(results["settings"])
    if agreement:
        lines += ["", agreement]
    if results.get("partial"):
        f = results.get("failure") or {}
        at = (
            f"setting {f.get('setting')!r}, seed {f.get('seed')}"
            if f.get("seed") is not None
            else "start-up"
        )
        lines += ["", f"**PARTIAL**: the evaluation stopped at {at}: {f.get('reason', '?')}"]
    return "\n".join(lines) + "\n"


def _seed_agreement(settings: dict[str, Any]) -> str:
    """ "Same outcome as `canonical`, seed by seed: se3 43/50, ..." over the seeds both settings
    ran (the first setting is the reference); "" with fewer than two settings with episodes.
    An exactly equivariant policy in an exactly symmetric benchmark can still differ on a seed
    (a discrete choice with a near-tie); this line says on how many."""
    outcome = {
        name: {e["seed"]: bool(e["success"]) for e in r.get("results", [])}
        for name, r in settings.items()
    }
    names = [n for n, o in outcome.items() if o]
    if len(names) < 2:
        return ""
    ref, parts = outcome[names[0]], []
    for name in names[1:]:
        seeds = ref.keys() & outcome[name].keys()
        same = sum(ref[s] == outcome[name][s] for s in seeds)
        parts.append(f"{name} {same}/{len(seeds)}")
    return f"Same outcome as `{names[0]}`, seed by seed: " + ", ".join(parts) + "."


def plot_success(results: dict[str, Any], path: str | os.PathLike) -> Path:
    """Bar chart of the success rate per setting with Wilson 95% error bars (matplotlib Agg);
    a setting with no finished episode is drawn empty and labelled n/a."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(results["settings"])
    rows = [results["settings"][s] for s in names]
    rates = [r["success_rate"] or 0.0 for r in rows]
    lo = [0.0 if r["ci_low"] is None else max(0.0, p - r["ci_low"]) for r, p in zip(rows, rates)]
    hi = [0.0 if r["ci_high"] is None else max(0.0, r["ci_high"] - p) for r, p in zip(rows, rates)]
    fig, ax = plt.subplots(figsize=(1.6 + 1.2 * len(names), 3.2), dpi=100)
    colors = ["#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3"]
    ax.bar(
        names,
        rates,
        yerr=[lo, hi],
        capsize=6,
        color=[colors[i % len(colors)] for i in range(len(names))],
    )
    for i, (r, p) in enumerate(zip(rows, rates)):
        label = "n/a" if r["success_rate"] is None else f"{100 * p:.0f}%"
        ax.text(i, min(p + 0.03, 0.97), label, ha="center", va="bottom")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate")
    n = max(r["episodes"] for r in rows)
    partial = " — PARTIAL" if results.get("partial") else ""
    ax.set_title(f"{results.get('policy', '?')} · {results['task']} ({n} episodes){partial}")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, format="png")
    plt.close(fig)
    return path


def report_paths(out_dir: str | os.PathLike, partial: bool = False) -> dict[str, Path]:
    """Where ``write_report`` puts a complete (or a partial) evaluation's files."""
    out, stem = Path(out_dir), "results.partial" if partial else "results"
    chart = "success_rate.partial.png" if partial else "success_rate.png"
    return {"json": out / f"{stem}.json", "table": out / f"{stem}.md", "chart": out / chart}


def _atomic(path: Path, write: Callable[[Path], object]) -> None:
    tmp = temp_sibling(path)  # a fresh name: two writers never share one
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_report(results: dict[str, Any], out_dir: str | os.PathLike) -> dict[str, Path]:
    """Write ``results.json``, ``results.md`` and ``success_rate.png`` into ``out_dir`` (each
    atomically); a partial evaluation goes to ``results.partial.*`` instead, and a complete one
    removes the partial files of an earlier failed run."""
    partial = bool(results.get("partial"))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = report_paths(out, partial)
    _atomic(paths["json"], lambda p: p.write_text(json.dumps(results, indent=1)))
    _atomic(paths["table"], lambda p: p.write_text(markdown_table(results)))
    _atomic(paths["chart"], lambda p: plot_success(results, p))
    if not partial:
        for stale in report_paths(out, partial=True).values():
            stale.unlink(missing_ok=True)
    return paths
