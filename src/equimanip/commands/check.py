"""``equimanip check``: the equivariance table of every registered layer, then one end-to-end row
per equivariant policy family.

Policy rows: the family's ``tiny`` config fitted on the synthetic store, a batch of its
observations (float64, world frame), ``predict_action`` with the same sampler seed for ``obs``
and ``g·obs``, errors measured after mapping the moved chunk back with g⁻¹
(:func:`equimanip.policies.equivariance.policy_equivariance_error`). The float64 columns: the
float64 model, elements of the family's group (|t| <= 1 m, s in [0.5, 2]); the float32 columns:
the float32 model on the same float64 observations with the scene 1e3 m away and scaled by
0.01-100; the note gives that case's worst position error in the original scene.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass

import torch

from equimanip.testing import tolerance
from equimanip.testing.check import format_table, run_cases

__all__ = ["Args", "main", "policy_rows"]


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


FAR = dict(translation_range=1e3, scale_range=(0.01, 100.0))
POSITION_TOL_M = 1e-4  # 0.1 mm in the original scene


def policy_rows(args: Args) -> list[dict]:
    """One row per registered policy whose class declares an ``equivariance_group``."""
    from equimanip.data import make_synthetic_store
    from equimanip.policies import config_class, make_policy, policy_class, policy_names
    from equimanip.policies.equivariance import policy_equivariance_error

    store = make_synthetic_store(
        None, n_episodes=2, episode_len=20, n_points=64, wrist_rgb=(84, 84), seed=args.seed
    )
    rows = []
    for name in policy_names():
        group = getattr(policy_class(name), "equivariance_group", None)
        row_name = f"policy {name} (tiny, g·obs -> g·action)"
        if group is None or (args.only and args.only not in row_name):
            continue
        t0 = time.perf_counter()
        torch.manual_seed(args.seed)
        policy = make_policy(config_class(name).tiny())
        policy.fit_normalizer(store)
        ds = policy.make_dataset(store)
        batch = ds.get_batch([0, len(ds) // 2])
        obs = {k: v.double() if v.is_floating_point() else v for k, v in batch.items()}
        obs = {k: v for k, v in obs.items() if k.startswith("obs/")}
        n = min(args.elements, 4)
        near = policy_equivariance_error(
            policy.double().eval(), obs, group=group, n_elements=n, seed=args.seed
        )
        far = policy_equivariance_error(
            policy.float().eval(), obs, group=group, n_elements=n, seed=args.seed, **FAR
        )
        tol64, tol32 = tolerance("policy", torch.float64), tolerance("policy", torch.float32)
        rows.append(
            {
                "layer": row_name,
                "group": group,
                "err64": near.relative,
                "max64": near.relative_max,
                "err32": far.relative,
                "max32": far.relative_max,
                "tol64": tol64,
                "tol32": tol32,
                "ok": near.ok(tol64, POSITION_TOL_M) and far.ok(tol32, POSITION_TOL_M),
                "note": f"float32 @1e3 m, s 0.01-100: worst position {far.position_m * 1e3:.2g} mm",
                "seconds": round(time.perf_counter() - t0, 3),
            }
        )
    return rows


def main(args: Args) -> int:
    """Print the table of the layers and the policies; exit 1 if any row is out of tolerance,
    2 if none matches `only`."""
    rows = run_cases(args.elements, args.seed, args.only) + policy_rows(args)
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
