"""`equimanip check`: build every registered layer at default sizes and measure its equivariance.

A case is registered with `@layer_case(name, group, tol, **options)` on a builder returning
`(fn, inputs, in_types, out_types)` built in float64; the table reports the worst relative errors
(Frobenius ratio and max-abs ratio, both held to the tolerance) over `--elements` random group
elements in float64 and float32. `options` go to `equivariance_error` (e.g. `translation_range=1e3,
point_dtype=torch.float64` for a scene 1 km from the origin). Higher layers add rows of their own
(whole policies) through `main(args, extra_rows=...)`: this module imports nothing above testing.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from ._equivariance import equivariance_error
from ._tolerances import tolerance

Builder = Callable[[torch.Generator], tuple]


@dataclass(frozen=True)
class LayerCase:
    name: str
    group: str
    tol: str
    build: Builder
    options: dict = field(default_factory=dict)


CASES: list[LayerCase] = []


def layer_case(
    name: str, group: str, tol: str = "exact", **options
) -> Callable[[Builder], Builder]:
    def deco(build: Builder) -> Builder:
        CASES.append(LayerCase(name, group, tol, build, dict(options)))
        return build

    return deco


def run_cases(elements: int = 20, seed: int = 0, only: str | None = None) -> list[dict]:
    from . import _cases  # noqa: F401  (registers the cases)

    rows = []
    for case in CASES:
        if only and only not in case.name:
            continue
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        t0 = time.perf_counter()
        fn, inputs, in_types, out_types = case.build(gen)
        rep = equivariance_error(
            fn,
            inputs,
            in_types,
            out_types,
            group=case.group,
            n_elements=elements,
            tol=case.tol,
            seed=seed,
            **case.options,
        )
        rows.append(
            {
                "layer": case.name,
                "group": case.group,
                "err64": rep.worst(torch.float64),
                "err32": rep.worst(torch.float32),
                "max64": rep.worst_max(torch.float64),
                "max32": rep.worst_max(torch.float32),
                "tol64": tolerance(case.tol, torch.float64),
                "tol32": tolerance(case.tol, torch.float32),
                "ok": rep.ok,
                "seconds": round(time.perf_counter() - t0, 3),
            }
        )
    return rows


@dataclass(kw_only=True)
class Args:
    """Measure the equivariance error of every registered layer."""

    elements: int = 20
    """random group elements per layer"""
    seed: int = 0
    json: bool = False
    """print one JSON object per layer instead of the table"""
    only: str | None = None
    """run only layers whose name contains this string"""

    def __post_init__(self) -> None:
        if self.elements < 1:
            raise ValueError(f"elements must be >= 1, got {self.elements}")


def format_table(rows: list[dict]) -> str:
    """The table `equimanip check` prints: per row, the Frobenius / max-abs ratios per dtype."""
    w = max(len(r["layer"]) for r in rows)
    lines = [
        f"{'layer':<{w}}  group  {'float64 (fro / max-abs)':>23}  "
        f"{'float32 (fro / max-abs)':>23}  result"
    ]
    for r in rows:
        status = "pass" if r["ok"] else f"FAIL (tol {r['tol64']:.0e}/{r['tol32']:.0e})"
        e64 = f"{r['err64']:.2e} / {r['max64']:.2e}"
        e32 = f"{r['err32']:.2e} / {r['max32']:.2e}"
        note = f"  {r['note']}" if r.get("note") else ""
        lines.append(f"{r['layer']:<{w}}  {r['group']:<5}  {e64:>23}  {e32:>23}  {status}{note}")
    return "\n".join(lines)


def main(args: Args, extra_rows: Callable[[Args], list[dict]] | None = None) -> int:
    """Print the table; exit 1 if any row is out of tolerance, 2 if none matches `only`.

    extra_rows(args) -> rows with the keys of `run_cases`' rows (a higher layer's cases)."""
    rows = run_cases(args.elements, args.seed, args.only)
    if extra_rows is not None:
        rows += extra_rows(args)
    if not rows:
        print(f"no layer matches only={args.only!r}", file=sys.stderr)
        return 2
    if args.json:
        keys = ("layer", "group", "err64", "err32", "max64", "max32", "ok")
        print(json.dumps([{k: r[k] for k in keys} for r in rows], indent=1))
    else:
        print(format_table(rows))
        n_ok = sum(r["ok"] for r in rows)
        print(
            f"\n{n_ok}/{len(rows)} rows within tolerance "
            f"({args.elements} random group elements per layer; whole policies fewer)"
        )
    return 0 if all(r["ok"] for r in rows) else 1
