"""Degree-major layout of real spherical-harmonic (SH) features.

A feature of maximal degree ``lmax`` has ``M = (lmax + 1) ** 2`` rows, degree-major: row
``l**2 + (m + l)`` holds degree ``l``, order ``m`` (``m = -l..l``). Channels come last:
``(..., M, c)``. See ``docs/conventions.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

LMAX_SUPPORTED = 6


def num_sh(lmax: int) -> int:
    """Number of SH rows up to degree ``lmax``: ``(lmax + 1) ** 2``."""
    _check_lmax(lmax, "lmax")
    return (lmax + 1) ** 2


def sh_slice(l: int) -> slice:
    """Rows of degree ``l`` in the degree-major layout: ``slice(l**2, (l+1)**2)``."""
    if not isinstance(l, int) or l < 0:
        raise ValueError(f"l must be a non-negative int, got {l=!r}")
    return slice(l * l, (l + 1) * (l + 1))


def degree_of_row(lmax: int, device: torch.device | str | None = None) -> torch.Tensor:
    """``(M,)`` long tensor: the degree ``l`` of every row."""
    _check_lmax(lmax, "lmax")
    return torch.repeat_interleave(
        torch.arange(lmax + 1, device=device), torch.arange(lmax + 1, device=device) * 2 + 1
    )


def order_of_row(lmax: int, device: torch.device | str | None = None) -> torch.Tensor:
    """``(M,)`` long tensor: the order ``m`` (``-l..l``) of every row."""
    _check_lmax(lmax, "lmax")
    return torch.cat([torch.arange(-l, l + 1, device=device) for l in range(lmax + 1)])


def _check_lmax(lmax: int, name: str, maximum: int | None = None) -> None:
    if isinstance(lmax, bool) or not isinstance(lmax, int) or lmax < 0:
        raise ValueError(f"{name} must be a non-negative int, got {name}={lmax!r}")
    if maximum is not None and lmax > maximum:
        raise ValueError(f"{name} must be <= {maximum}, got {name}={lmax!r}")


@dataclass(frozen=True)
class SHLayout:
    """Immutable description of a degree-major SH feature ``(..., (lmax+1)**2, c)``.

    ``repr`` reads ``SH(lmax=3, c=32)``; modules keep one as ``rep_in`` / ``rep_out``.
    ``channels`` may be ``None`` when only the row layout matters.
    """

    lmax: int
    channels: int | None = None

    def __post_init__(self) -> None:
        _check_lmax(self.lmax, "lmax")
        if self.channels is not None and (
            isinstance(self.channels, bool)
            or not isinstance(self.channels, int)
            or self.channels < 1
        ):
            raise ValueError(f"channels must be a positive int or None, got {self.channels=!r}")

    def __repr__(self) -> str:
        c = "" if self.channels is None else f", c={self.channels}"
        return f"SH(lmax={self.lmax}{c})"

    @property
    def dim(self) -> int:
        """``M = (lmax + 1) ** 2``."""
        return (self.lmax + 1) ** 2

    @property
    def slices(self) -> tuple[slice, ...]:
        """One row slice per degree ``l = 0..lmax``."""
        return tuple(sh_slice(l) for l in range(self.lmax + 1))

    def degree_of_row(self, device: torch.device | str | None = None) -> torch.Tensor:
        """``(M,)`` long tensor of row degrees."""
        return degree_of_row(self.lmax, device)

    def order_of_row(self, device: torch.device | str | None = None) -> torch.Tensor:
        """``(M,)`` long tensor of row orders ``m``."""
        return order_of_row(self.lmax, device)


@dataclass(frozen=True)
class ScalarLayout:
    """Invariant features ``(..., c)``; ``repr`` reads ``Scalar(c=64)``."""

    channels: int

    def __repr__(self) -> str:
        return f"Scalar(c={self.channels})"


@dataclass(frozen=True)
class SO3FourierLayout:
    """SO(3) Fourier coefficients ``(..., K, c)``, ``K = sum_l (2l+1)^2`` (flat blocks)."""

    lmax: int
    channels: int | None = None

    def __repr__(self) -> str:
        c = "" if self.channels is None else f", c={self.channels}"
        return f"SO3Fourier(lmax={self.lmax}{c})"

    @property
    def dim(self) -> int:
        return (self.lmax + 1) * (2 * self.lmax + 1) * (2 * self.lmax + 3) // 3
