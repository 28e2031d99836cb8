"""The ``fit_normalizer`` scaffold of the point-cloud families.

A family's ``fit_normalizer(data)`` reads its statistics from a bounded, evenly spaced subset
of the training frames; the steps every family shares are here:

- :func:`fit_store`: ``data`` (a dataset with ``.store``, a store, or ``{key: array}``) -> the
  store, every needed key checked;
- :func:`fit_steps`: at most :data:`FIT_MAX_FRAMES` evenly spaced frame indices;
- :func:`as_float64`, :func:`check_fit_width`, :func:`check_fit_cloud`: arrays as float64
  tensors, their shapes checked naming the policy and the key;
- :func:`fit_canonical_normalizer`: fit the canonical statistics, then widen the positions'
  isotropic scales by the config's ``position_margin``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "FIT_MAX_FRAMES",
    "as_float64",
    "check_fit_cloud",
    "check_fit_width",
    "fit_canonical_normalizer",
    "fit_steps",
    "fit_store",
]

FIT_MAX_FRAMES = 4096  # frames a fit reads at most (evenly spaced: bounds its cost)


def fit_store(data: Any, keys: tuple[str, ...], policy_name: str) -> Any:
    """``data`` (a dataset with ``.store``, a store, or ``{key: array}``) -> the store;
    ValueError naming the policy if a key in ``keys`` is missing."""
    store = getattr(data, "store", data)
    for k in keys:
        if k not in store:
            raise ValueError(f"policy {policy_name!r} needs key {k!r}, which the dataset lacks")
    return store


def fit_steps(
    n: int, max_frames: int = FIT_MAX_FRAMES, *, float32_grid: bool = False
) -> np.ndarray:
    """Indices (F,) int64 of the frames a fit reads: all ``n`` when ``n <= max_frames``, else
    ``max_frames`` evenly spaced ones (first and last included). ``float32_grid``: space them
    on a float32 grid, as EquiBot's fit always has (its rounding picks a few different
    frames; kept so its refits read the same ones)."""
    if n <= max_frames:
        return np.arange(n)
    if float32_grid:
        return torch.linspace(0, n - 1, max_frames).round().long().numpy()
    return np.linspace(0, n - 1, max_frames).round().astype(np.int64)


def as_float64(x: Any) -> Tensor:
    """An array (numpy, zarr, tensor) -> a float64 tensor (the whole array)."""
    x = x if isinstance(x, Tensor) else torch.as_tensor(np.asarray(x[...]))
    return x.to(torch.float64)


def check_fit_width(
    x: Tensor, key: str, width: int, policy_name: str, *, leading: bool = False
) -> None:
    """ValueError unless ``x`` is (frames, width) (``leading``: (..., frames, width))."""
    if (x.ndim < 2 if leading else x.ndim != 2) or x.shape[-1] != width:
        raise ValueError(
            f"policy {policy_name!r} needs {key!r} of width {width}, shape (steps, {width}); "
            f"the dataset's has shape {tuple(x.shape)}"
        )


def check_fit_cloud(pc: Tensor, policy_name: str, *, leading: bool = False) -> None:
    """ValueError unless ``pc`` is (frames, n, 3[+k]) (``leading``: (..., frames, n, 3[+k]))."""
    if (pc.ndim < 3 if leading else pc.ndim != 3) or pc.shape[-1] < 3:
        raise ValueError(
            f"policy {policy_name!r} needs 'point_cloud' of shape (steps, n, 3[+k]); the "
            f"dataset's has shape {tuple(pc.shape)}"
        )


def fit_canonical_normalizer(normalizer: Any, flat: dict[str, Tensor], margin: float) -> None:
    """Fit ``normalizer`` on the canonical flat arrays ``{key: (..., D)}``, then multiply
    every "vector" segment's (isotropic) scale by ``margin``: room beyond the largest
    canonical position seen in training."""
    normalizer.fit(flat)
    stats = normalizer.get_stats()
    for key, st in stats.items():
        i = 0
        for kind, width in normalizer.layouts[key]:
            if kind == "vector":
                st["scale"][i : i + width] *= margin
            i += width
    normalizer.set_stats(stats)
