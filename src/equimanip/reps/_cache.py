"""A cache for functions that build constant tensors (bases, grids, fitted kernels)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TypeVar

import torch

__all__ = ["tensor_cache"]

F = TypeVar("F", bound=Callable)


def tensor_cache(maxsize: int | None = None) -> Callable[[F], F]:
    """``functools.lru_cache`` whose entries are built outside ``torch.inference_mode``: a
    tensor first built under it would be an inference tensor, and every later autograd use of
    the cached value would fail ("Inference tensors cannot be saved for backward")."""

    def wrap(fn: F) -> F:
        cached = functools.lru_cache(maxsize=maxsize)(fn)

        @functools.wraps(fn)
        def call(*args):
            with torch.inference_mode(False):
                return cached(*args)

        call.cache_clear = cached.cache_clear  # type: ignore[attr-defined]
        return call  # type: ignore[return-value]

    return wrap
