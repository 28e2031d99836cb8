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
    """Worst relative errors per (dtype, output), over the group elements tried.

    Two metrics, both held to the tolerance: `errors` is the Frobenius ratio
    ‖f(g·x) − g·f(x)‖ / ‖g·f(x)‖ (an average over entries), `errors_max` the max-abs ratio
    max|f(g·x) − g·f(x)| / max|g·f(x)| (a single entry off by much is not averaged away).
    """

    group: str
    n_elements: int
    errors: dict[torch.dtype, list[float]] = field(default_factory=dict)
    errors_max: dict[torch.dtype, list[float]] = field(default_factory=dict)
    tolerances: dict[torch.dtype, float] = field(default_factory=dict)

    def worst(self, dtype: torch.dtype) -> float:
        """Worst Frobenius ratio over outputs."""
        return max(self.errors[dtype])

    def worst_max(self, dtype: torch.dtype) -> float:
        """Worst max-abs ratio over outputs."""
        return max(self.errors_max[dtype])

    @property
    def ok(self) -> bool:
        return all(max(self.worst(d), self.worst_max(d)) <= self.tolerances[d] for d in self.errors)

    def __str__(self) -> str:
        parts = []
        for d, errs in self.errors.items():
            name = str(d).replace("torch.", "")
            per = ", ".join(
                f"out[{i}]={e:.3g} (max-abs {m:.3g})"
                for i, (e, m) in enumerate(zip(errs, self.errors_max[d]))
            )
            parts.append(f"{name}: {per} (tol {self.tolerances[d]:.1g})")
        return f"{self.group} over {self.n_elements} elements: " + "; ".join(parts)


def _as_tuple(x) -> tuple:
    return tuple(x) if isinstance(x, (tuple, list)) else (x,)


def _cast(x, dtype):
    return x.to(dtype) if isinstance(x, Tensor) and x.is_floating_point() else x


def _relative_errors(a: Tensor, b: Tensor) -> tuple[float, float]:
    """(Frobenius ratio, max-abs ratio) of a against the reference b, in float64."""
    a, b = a.double(), b.double()
    diff = a - b
    fro = diff.norm().item() / max(b.norm().item(), 1e-300)
    mx = diff.abs().max().item() / max(b.abs().max().item(), 1e-300)
    if fro != fro or mx != mx:  # NaN
        return float("inf"), float("inf")
    return fro, mx


# types whose values are coordinates (they carry the translation): `point_dtype` applies to them
_COORDINATE_TYPES = ("Point", "PointCloud")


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
    point_dtype: torch.dtype | None = None,
) -> EquivarianceReport:
    """Measure the equivariance error without asserting (see `assert_equivariant`)."""
    inputs, in_types, out_types = _as_tuple(inputs), _as_tuple(in_types), _as_tuple(out_types)
    if len(inputs) != len(in_types):
        raise ValueError(f"{len(inputs)} inputs but {len(in_types)} in_types")
    elements = random_group_elements(
        group, n_elements, seed=seed, translation_range=translation_range, scale_range=scale_range
    )
    report = EquivarianceReport(group=group, n_elements=n_elements)
    # g acts on the float64 inputs and the result is rounded once to each pass's dtype, so the
    # error measured is the function's, not the rounding of g·x in low precision
    inputs64 = tuple(_cast(x, torch.float64) for x in inputs)
    for dtype in dtypes:
        f = fn
        if isinstance(fn, nn.Module):
            f = copy.deepcopy(fn).to(dtype).eval()
        in_dtypes = [
            point_dtype
            if point_dtype is not None and type(t).__name__ in _COORDINATE_TYPES
            else dtype
            for t in in_types
        ]
        xs = tuple(_cast(x, d) for x, d in zip(inputs64, in_dtypes))
        with torch.no_grad():
            ys = _as_tuple(f(*xs))
            if len(ys) != len(out_types):
                raise ValueError(f"fn returned {len(ys)} outputs but {len(out_types)} out_types")
            fro, mx = [0.0] * len(ys), [0.0] * len(ys)
            for g in elements:
                gx = tuple(
                    _cast(t.apply(g, x), d) for t, x, d in zip(in_types, inputs64, in_dtypes)
                )
                y_of_gx = _as_tuple(f(*gx))
                for i, (t, y, yg) in enumerate(zip(out_types, ys, y_of_gx)):
                    e_fro, e_max = _relative_errors(yg, t.apply(g, _cast(y, torch.float64)))
                    fro[i], mx[i] = max(fro[i], e_fro), max(mx[i], e_max)
        for i, y in enumerate(ys):
            if y.double().norm().item() == 0.0:
                raise AssertionError(
                    f"output {i} is identically zero: the equivariance check would be vacuous"
                )
        report.errors[dtype] = fro
        report.errors_max[dtype] = mx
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
    g acts on the inputs in float64 and the result is rounded once to each dtype.
    translation_range / scale_range: the size of the group elements (e.g. 1e3 m, (0.01, 100)
    for a scene far from the origin). point_dtype: the dtype coordinate inputs (`Point`,
    `PointCloud`) keep in every pass (torch.float64 to check float32 features with float64
    coordinates: no float32 coordinate can place a 1 cm cloud 1 km away better than ~6e-5 m).
    Both the Frobenius ratio and the max-abs ratio (see `EquivarianceReport`) must be within
    `tol`. Raises AssertionError naming the worst errors per output; returns the report.
    """
    report = equivariance_error(fn, inputs, in_types, out_types, **kwargs)
    if not report.ok:
        raise AssertionError(f"not equivariant: {report}")
    return report
