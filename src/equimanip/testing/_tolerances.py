"""One tolerance table: worst relative error allowed per layer class and dtype."""

from __future__ import annotations

import torch

TOLERANCES: dict[str, dict[torch.dtype, float]] = {
    # closed-form equivariant maps: only rounding error
    "exact": {torch.float64: 1e-10, torch.float32: 1e-5},
    # maps through a finite sample grid (S2 activation): quadrature error dominates
    "grid": {torch.float64: 1e-3, torch.float32: 1e-3},
    # whole policies in float32 (long chains of layers, iterative samplers)
    "policy": {torch.float64: 1e-9, torch.float32: 1e-5},
}


def tolerance(tol: str | float | dict, dtype: torch.dtype) -> float:
    if isinstance(tol, (int, float)):
        return float(tol)
    if isinstance(tol, dict):
        return float(tol[dtype])
    if tol not in TOLERANCES:
        raise ValueError(f"tol must be a float or one of {sorted(TOLERANCES)}, got {tol!r}")
    return TOLERANCES[tol][dtype]
