"""`equimanip check`: build every registered layer at default sizes and measure its equivariance.

A case is registered with `@layer_case(name, group, tol)` on a builder returning
`(fn, inputs, in_types, out_types)` built in float64; the table reports the worst relative error
over `--elements` random group elements in float64 and float32.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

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


CASES: list[LayerCase] = []


def layer_case(name: str, group: str, tol: str = "exact") -> Callable[[Builder], Builder]:
    def deco(build: Builder) -> Builder:
        CASES.append(LayerCase(name, group, tol, build))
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
        )
        rows.append(
            {
                "layer": case.name,
                "group": case.group,
                "err64": rep.worst(torch.float64),
                "err32": rep.worst(torch.float32),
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


def main(args: Args) -> int:
    rows = run_cases(args.elements, args.seed, args.only)
    if not rows:
        print(f"no layer matches only={args.only!r}", file=sys.stderr)
        return 2
    if args.json:
        print(
            json.dumps(
                [{k: r[k] for k in ("layer", "group", "err64", "err32", "ok")} for r in rows],
                indent=1,
            )
        )
    else:
        w = max(len(r["layer"]) for r in rows)
        print(f"{'layer':<{w}}  group  {'float64 err':>11}  {'float32 err':>11}  result")
        for r in rows:
            status = "pass" if r["ok"] else f"FAIL (tol {r['tol64']:.0e}/{r['tol32']:.0e})"
            print(
                f"{r['layer']:<{w}}  {r['group']:<5}  {r['err64']:>11.2e}  {r['err32']:>11.2e}  "
                f"{status}"
            )
        n_ok = sum(r["ok"] for r in rows)
        print(
            f"\n{n_ok}/{len(rows)} layers within tolerance "
            f"({args.elements} random group elements each)"
        )
    return 0 if all(r["ok"] for r in rows) else 1
