"""`assert_equivariant`: check f(g·x) = g·f(x) on random group elements, in float64 and float32."""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from ..geometry import SE3, SO3, Sim3
from ._tolerances import tolerance
from ._types import TensorType

__all__ = [
    "EquivarianceReport",
    "assert_equivariant",
    "equivariance_error",
    "random_group_elements",
]

GROUPS = ("so3", "se3", "sim3")


def random_group_elements(
    group: str,
    n: int,
    *,
    seed: int = 0,
    translation_range: float = 1.0,
    scale_range: tuple[float, float] = (0.5, 2.0),
) -> list[Sim3]:
    """n single float64 elements of `group` ('so3' | 'se3' | 'sim3'), reproducible from `seed`."""
    if group not in GROUPS:
        raise ValueError(f"group must be one of {GROUPS}, got {group!r}")
    gen = torch.Generator().manual_seed(seed)
    if group == "so3":
        return [SO3.random(generator=gen) for _ in range(n)]
    if group == "se3":
        return [SE3.random(translation_range=translation_range, generator=gen) for _ in range(n)]
    return [
        Sim3.random(translation_range=translation_range, scale_range=scale_range, generator=gen)
        for _ in range(n)
    ]


@dataclass
class EquivarianceReport:
    """Worst relative error ‖f(g·x) − g·f(x)‖ / ‖g·f(x)‖ per (dtype, output)."""

    group: str
    n_elements: int
    errors: dict[torch.dtype, list[float]] = field(default_factory=dict)
    tolerances: dict[torch.dtype, float] = field(default_factory=dict)

    def worst(self, dtype: torch.dtype) -> float:
        return max(self.errors[dtype])

    @property
    def ok(self) -> bool:
        return all(self.worst(d) <= self.tolerances[d] for d in self.errors)

    def __str__(self) -> str:
        parts = []
        for d, errs in self.errors.items():
            name = str(d).replace("torch.", "")
            per = ", ".join(f"out[{i}]={e:.3g}" for i, e in enumerate(errs))
            parts.append(f"{name}: {per} (tol {self.tolerances[d]:.1g})")
        return f"{self.group} over {self.n_elements} elements: " + "; ".join(parts)


def _as_tuple(x) -> tuple:
    return tuple(x) if isinstance(x, (tuple, list)) else (x,)


def _cast(x, dtype):
    return x.to(dtype) if isinstance(x, Tensor) and x.is_floating_point() else x


def _relative_error(a: Tensor, b: Tensor) -> float:
    a, b = a.double(), b.double()
    denom = b.norm().item()
    diff = (a - b).norm().item()
    if not (diff == diff):  # NaN
        return float("inf")
    return diff / max(denom, 1e-300)


def equivariance_error(
    fn: Callable | nn.Module,
    inputs: Sequence[Tensor] | Tensor,
    in_types: Sequence[TensorType] | TensorType,
    out_types: Sequence[TensorType] | TensorType,
    *,
    group: str = "se3",
    n_elements: int = 20,
    dtypes: Sequence[torch.dtype] = (torch.float64, torch.float32),
    tol: str | float | dict = "exact",
    seed: int = 0,
    translation_range: float = 1.0,
    scale_range: tuple[float, float] = (0.5, 2.0),
) -> EquivarianceReport:
    """Measure the equivariance error without asserting (see `assert_equivariant`)."""
    inputs, in_types, out_types = _as_tuple(inputs), _as_tuple(in_types), _as_tuple(out_types)
    if len(inputs) != len(in_types):
        raise ValueError(f"{len(inputs)} inputs but {len(in_types)} in_types")
    elements = random_group_elements(
        group, n_elements, seed=seed, translation_range=translation_range, scale_range=scale_range
    )
    report = EquivarianceReport(group=group, n_elements=n_elements)
    for dtype in dtypes:
        f = fn
        if isinstance(fn, nn.Module):
            f = copy.deepcopy(fn).to(dtype).eval()
        xs = tuple(_cast(x, dtype) for x in inputs)
        with torch.no_grad():
            ys = _as_tuple(f(*xs))
            if len(ys) != len(out_types):
                raise ValueError(f"fn returned {len(ys)} outputs but {len(out_types)} out_types")
            worst = [0.0] * len(ys)
            for g in elements:
                gd = g.to(dtype)
                gx = tuple(t.apply(gd, x) for t, x in zip(in_types, xs))
                y_of_gx = _as_tuple(f(*gx))
                for i, (t, y, yg) in enumerate(zip(out_types, ys, y_of_gx)):
                    worst[i] = max(worst[i], _relative_error(yg, t.apply(gd, y)))
        for i, y in enumerate(ys):
            if y.double().norm().item() == 0.0:
                raise AssertionError(
                    f"output {i} is identically zero: the equivariance check would be vacuous"
                )
        report.errors[dtype] = worst
        report.tolerances[dtype] = tolerance(tol, dtype)
    return report


def assert_equivariant(
    fn: Callable | nn.Module,
    inputs: Sequence[Tensor] | Tensor,
    in_types: Sequence[TensorType] | TensorType,
    out_types: Sequence[TensorType] | TensorType,
    **kwargs,
) -> EquivarianceReport:
    """Assert f(g·x) = g·f(x) for random g of `group`, in each dtype, within `tol`.

    fn: an nn.Module (deep-copied and cast to each dtype, in eval mode) or a callable of tensors.
    inputs: tensors (floating ones are cast to each dtype); in_types / out_types: one
    `TensorType` per input / output saying how g acts on it. Relative error is the Frobenius
    norm of the difference over the norm of g·f(x), worst over `n_elements` elements.
    Raises AssertionError naming the worst error per output; returns the report otherwise.
    """
    report = equivariance_error(fn, inputs, in_types, out_types, **kwargs)
    if not report.ok:
        raise AssertionError(f"not equivariant: {report}")
    return report
