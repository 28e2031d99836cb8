"""The registry of layer cases that `equimanip check` measures.

A case is registered with `@layer_case(name, group, tol, **options)` on a builder returning
`(fn, inputs, in_types, out_types)` built in float64. `options` go to `equivariance_error`
(e.g. `translation_range=1e3, point_dtype=torch.float64` for a scene 1 km from the origin).
`_cases` registers the cases, `check` runs them: neither imports the other's module.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch

__all__ = ["CASES", "Builder", "LayerCase", "layer_case"]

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
