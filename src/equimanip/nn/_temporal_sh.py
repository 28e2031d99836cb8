"""1-D temporal convolutions of SH features, per degree, weights independent of m (E3Flow eq. 12).

``SHTemporalConv1d`` (stride 1 keeps the length, stride 2 halves it, rounding up) and
``SHTemporalConvTranspose1d`` (multiplies the length by its stride, cropped to the skip's
length) compose a temporal U-Net over an action chunk::

    down = SHTemporalConv1d(lmax, c, c, kernel_size=3, stride=2)      # t -> ceil(t / 2)
    up = SHTemporalConvTranspose1d(lmax, c, c, kernel_size=4, stride=2)
    y = up(down(x), length=x.shape[-3])                                # back to t exactly

so 16 -> 8 -> 4 -> 8 -> 16 (and 7 -> 4 -> 7). Every row of degree l shares one
``(c_out, c_in, kernel)`` weight and biases sit on l = 0 only, so each map commutes with the
block-diagonal Wigner-D action exactly (Schur's lemma).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from ..reps import SHLayout, degree_of_row
from ._linear import _check_pos_int, check_sh_features


def _rows_to_channels(x: Tensor) -> tuple[Tensor, tuple[int, ...]]:
    """``(..., t, M, c)`` -> ``(b, M c, t)`` (conv1d layout) and the flattened leading dims."""
    if x.ndim < 3:
        raise ValueError(f"x must have shape (b, t, M, c), got {tuple(x.shape)}")
    lead, (t, m, c) = x.shape[:-3], x.shape[-3:]
    return x.reshape(-1, t, m, c).permute(0, 2, 3, 1).reshape(-1, m * c, t), lead


def _channels_to_rows(y: Tensor, lead: tuple[int, ...], m: int, c: int, bias: Tensor | None):
    """``(b, M c, t)`` -> ``(..., t, M, c)``, adding ``bias`` on the l = 0 row only."""
    t = y.shape[-1]
    y = y.reshape(-1, m, c, t).permute(0, 3, 1, 2)  # (b, t, M, c)
    if bias is not None:
        y = torch.cat([y[..., :1, :] + bias, y[..., 1:, :]], dim=-2)
    return y.reshape(*lead, t, m, c)


class _SHTemporalBase(nn.Module):
    def __init__(
        self, lmax: int, c_in: int, c_out: int, kernel_size: int, stride: int, bias: bool
    ) -> None:
        super().__init__()
        _check_pos_int("c_in", c_in)
        _check_pos_int("c_out", c_out)
        _check_pos_int("kernel_size", kernel_size)
        _check_pos_int("stride", stride)
        self.lmax, self.c_in, self.c_out = lmax, c_in, c_out
        self.kernel_size, self.stride = kernel_size, stride
        self.rep_in = SHLayout(lmax, c_in)
        self.rep_out = SHLayout(lmax, c_out)
        self.bias = nn.Parameter(torch.zeros(c_out)) if bias else None
        self.register_buffer("degree_of_row", degree_of_row(lmax), persistent=False)

    def extra_repr(self) -> str:
        return (
            f"{self.rep_in} -> {self.rep_out}, kernel_size={self.kernel_size}, "
            f"stride={self.stride}, bias={self.bias is not None}"
        )


class SHTemporalConv1d(_SHTemporalBase):
    """``y_l[s] = sum_k x_l[stride s + k - k//2] @ W_l[k] (+ b on l = 0)``; zero padding k//2.

    Features ``(b, t, M, c_in)`` (time second; any leading dims before ``t`` are flattened),
    output ``(b, ceil(t / stride), M, c_out)``: stride 1 is 'same', stride 2 halves an even
    length (a U-Net's down-sampling; kernel 3 as in Diffusion Policy's ``Downsample1d``). All
    rows of degree l share ``W_l (c_out, c_in, kernel_size)``. One grouped ``conv1d``
    (groups = M) per call.
    """

    def __init__(
        self,
        lmax: int,
        c_in: int,
        c_out: int,
        kernel_size: int,
        bias: bool = True,
        stride: int = 1,
    ) -> None:
        super().__init__(lmax, c_in, c_out, kernel_size, stride, bias)
        if kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd (padding k//2), got {kernel_size=}")
        bound = 1.0 / math.sqrt(c_in * kernel_size)
        self.weight = nn.Parameter(
            torch.empty(lmax + 1, c_out, c_in, kernel_size).uniform_(-bound, bound)
        )

    def forward(self, x: Tensor) -> Tensor:
        check_sh_features(x, self.lmax, self.c_in)
        xb, lead = _rows_to_channels(x)  # (b, M c_in, t)
        m = x.shape[-2]
        w = self.weight[self.degree_of_row].reshape(m * self.c_out, self.c_in, self.kernel_size)
        y = nn.functional.conv1d(
            xb, w, stride=self.stride, padding=self.kernel_size // 2, groups=m
        )  # (b, M c_out, ceil(t / stride))
        return _channels_to_rows(y, lead, m, self.c_out, self.bias)


class SHTemporalConvTranspose1d(_SHTemporalBase):
    """Transposed per-degree temporal convolution: a U-Net's up-sampling (Diffusion Policy's
    ``Upsample1d`` is kernel 4, stride 2, padding 1).

    Features ``(b, t, M, c_in)`` -> ``(b, stride t, M, c_out)``, or ``(b, length, M, c_out)``
    with ``length`` in ``(stride (t - 1), stride t]`` (the skip connection's length: the
    trailing steps are cropped, so ``ceil(t_skip / stride)`` comes back to ``t_skip``). Padding
    is ``(kernel_size - stride) / 2`` on each side, which must be a whole number. Row weights
    ``W_l (c_in, c_out, kernel_size)`` shared over m; bias on l = 0 only.
    """

    def __init__(
        self,
        lmax: int,
        c_in: int,
        c_out: int,
        kernel_size: int = 4,
        stride: int = 2,
        bias: bool = True,
    ) -> None:
        super().__init__(lmax, c_in, c_out, kernel_size, stride, bias)
        if kernel_size < stride or (kernel_size - stride) % 2:
            raise ValueError(
                f"kernel_size - stride must be even and >= 0 (output = stride * input), got "
                f"{kernel_size=}, {stride=}"
            )
        # each output step sums about kernel_size / stride input steps
        bound = 1.0 / math.sqrt(c_in * max(1, kernel_size // stride))
        self.weight = nn.Parameter(
            torch.empty(lmax + 1, c_in, c_out, kernel_size).uniform_(-bound, bound)
        )

    def forward(self, x: Tensor, length: int | None = None) -> Tensor:
        check_sh_features(x, self.lmax, self.c_in)
        xb, lead = _rows_to_channels(x)  # (b, M c_in, t)
        t, m = x.shape[-3], x.shape[-2]
        full = self.stride * t
        if length is not None and not (
            isinstance(length, int) and full - self.stride < length <= full
        ):
            raise ValueError(
                f"length must be an int in ({full - self.stride}, {full}] for an input of "
                f"{t} steps and stride {self.stride}, got {length=}"
            )
        w = self.weight[self.degree_of_row].reshape(m * self.c_in, self.c_out, self.kernel_size)
        pad = (self.kernel_size - self.stride) // 2
        y = nn.functional.conv_transpose1d(
            xb, w, stride=self.stride, padding=pad, groups=m
        )  # (b, M c_out, stride t)
        if length is not None and length < full:
            y = y[..., :length]
        return _channels_to_rows(y, lead, m, self.c_out, self.bias)
