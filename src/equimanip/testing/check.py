"""What `equimanip check` measures: build every registered layer at default sizes and measure
its equivariance.

Cases are registered in `_registry` (`@layer_case(name, group, tol, **options)`, see there) by
`_cases`; `run_cases` reports the worst relative errors (Frobenius ratio and max-abs ratio, both
held to the tolerance) over `elements` random group elements in float64 and float32, and
`format_table` is the table the command prints. The command itself (its arguments, the rows of
whole policies) is `equimanip.commands.check`: this module imports nothing above testing.
"""

from __future__ import annotations

import time

import torch

from ._equivariance import equivariance_error
from ._tolerances import tolerance

__all__ = ["format_table", "run_cases"]


def run_cases(elements: int = 20, seed: int = 0, only: str | None = None) -> list[dict]:
    from . import _cases  # noqa: F401  (registers the cases)
    from ._registry import CASES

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
