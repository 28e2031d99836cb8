"""Vector neurons (Deng et al., ICCV 2021) and vector temporal convolution (EquiBot, CoRL 2024).

A vector-neuron feature is a stack of ``c`` 3-vectors. Layout ``(..., c, 3)``: channels, then
xyz, last (``channel_dim=-2``). Every layer here takes ``channel_dim`` so that it also runs on the
temporal layout ``(b, c, 3, T)`` of ``VecConv1d`` (``channel_dim=-3``); the xyz axis is always the
one right after the channel axis. A rotation R acts as ``v_c -> R v_c`` on every channel; a
similarity of scale s multiplies degree-1 features by s.

Equivariance of each layer (tested in tests/nn/test_vector_neurons.py):

| layer | SO(3) | scale |
|---|---|---|
| VNLinear, VecConv1d | equivariant | homogeneous of degree 1 |
| VNLeakyReLU | equivariant | positively homogeneous of degree 1 |
| VNMish | equivariant | not homogeneous (use on canonical, scale-normalised features) |
| VNMaxPool, VNMeanPool | equivariant | homogeneous of degree 1 |
| VNInvariant | invariant | homogeneous of degree 1 (the frame is unit-normalised) |

No layer has a bias or a normalisation acting on vector channels: both would break equivariance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..reps._layout import ScalarLayout

__all__ = [
    "VNLayout",
    "VNLinear",
    "VNLeakyReLU",
    "VNMish",
    "VNMaxPool",
    "VNMeanPool",
    "VNInvariant",
    "VecConv1d",
    "vn_dot",
]

# Norms below this are treated as zero (clamped): far below any feature seen in practice, so the
# clamp never changes an output and the layers stay exactly scale-homogeneous.
_EPS = 1e-12


@dataclass(frozen=True)
class VNLayout:
    """Immutable description of vector-neuron features ``(..., c, 3)``; ``repr`` ``Vec(c=16)``."""

    channels: int

    def __post_init__(self) -> None:
        _check_channels(self.channels, "channels")

    def __repr__(self) -> str:
        return f"Vec(c={self.channels})"


def _check_channels(c: int, name: str) -> None:
    if isinstance(c, bool) or not isinstance(c, int) or c < 1:
        raise ValueError(f"{name} must be a positive int, got {name}={c!r}")


def _check_input(x: Tensor, channels: int, channel_dim: int, name: str = "x") -> None:
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a tensor, got {type(x).__name__}")
    if x.ndim < -channel_dim:
        raise ValueError(f"{name} has too few dims for channel_dim={channel_dim}: {tuple(x.shape)}")
    if x.shape[channel_dim] != channels or x.shape[channel_dim + 1] != 3:
        raise ValueError(
            f"{name} must have {channels} channels on dim {channel_dim} followed by xyz (3), "
            f"got shape {tuple(x.shape)}"
        )


def _check_channel_dim(channel_dim: int) -> int:
    if not isinstance(channel_dim, int) or channel_dim >= -1:
        raise ValueError(f"channel_dim must be a negative int <= -2, got {channel_dim=!r}")
    return channel_dim


def _mix(x: Tensor, weight: Tensor, channel_dim: int) -> Tensor:
    """Linear map over the channel axis, shared by xyz and every other axis."""
    return F.linear(x.movedim(channel_dim, -1), weight).movedim(-1, channel_dim)


def vn_dot(a: Tensor, b: Tensor, channel_dim: int = -2, keepdim: bool = False) -> Tensor:
    """Per-channel inner product of two vector features (sum over the xyz axis): invariant."""
    return (a * b).sum(dim=channel_dim + 1, keepdim=keepdim)


def _init_weight(c_out: int, c_in: int) -> nn.Parameter:
    w = torch.empty(c_out, c_in)
    nn.init.uniform_(w, -1.0 / math.sqrt(c_in), 1.0 / math.sqrt(c_in))
    return nn.Parameter(w)


class VNLinear(nn.Module):
    """``(..., c_in, 3) -> (..., c_out, 3)``: ``y_o = sum_i W_oi x_i`` (no bias).

    SO(3)-equivariant and homogeneous of degree 1 in scale (SIM(3) on vector features).
    """

    def __init__(self, c_in: int, c_out: int, *, channel_dim: int = -2) -> None:
        super().__init__()
        _check_channels(c_in, "c_in")
        _check_channels(c_out, "c_out")
        self.c_in, self.c_out = c_in, c_out
        self.channel_dim = _check_channel_dim(channel_dim)
        self.rep_in, self.rep_out = VNLayout(c_in), VNLayout(c_out)
        self.weight = _init_weight(c_out, c_in)

    def forward(self, x: Tensor) -> Tensor:
        _check_input(x, self.c_in, self.channel_dim)
        return _mix(x, self.weight, self.channel_dim)

    def extra_repr(self) -> str:
        return f"{self.rep_in} -> {self.rep_out}, no bias"


class _Directional(nn.Module):
    """Base of the nonlinearities: a learned direction ``k = U x`` per channel (or one shared)."""

    def __init__(self, channels: int, share_direction: bool, channel_dim: int) -> None:
        super().__init__()
        _check_channels(channels, "channels")
        self.channels = channels
        self.share_direction = bool(share_direction)
        self.channel_dim = _check_channel_dim(channel_dim)
        self.rep_in = self.rep_out = VNLayout(channels)
        self.direction = _init_weight(1 if share_direction else channels, channels)

    def _direction(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """k = U x, <x, k> and <k, k> (clamped at 1e-24, never reached), keepdim on xyz."""
        k = _mix(x, self.direction, self.channel_dim)
        vd = self.channel_dim + 1
        return k, (x * k).sum(vd, keepdim=True), (k * k).sum(vd, keepdim=True).clamp_min(_EPS**2)


class VNLeakyReLU(_Directional):
    """Vector-neuron leaky ReLU with a learned direction (Deng et al. 2021).

    ``k = U x``; where ``<x, k> >= 0`` the vector passes, else its component along ``k`` is
    removed; the output is ``slope * x + (1 - slope) * that``. Equivariant and positively
    homogeneous of degree 1 (so SIM(3)-equivariant on vector features).
    """

    def __init__(
        self,
        channels: int,
        negative_slope: float = 0.2,
        *,
        share_direction: bool = False,
        channel_dim: int = -2,
    ) -> None:
        super().__init__(channels, share_direction, channel_dim)
        if not 0.0 <= negative_slope < 1.0:
            raise ValueError(f"negative_slope must be in [0, 1), got {negative_slope=!r}")
        self.negative_slope = float(negative_slope)

    def forward(self, x: Tensor) -> Tensor:
        _check_input(x, self.channels, self.channel_dim)
        k, xk, kk = self._direction(x)
        # where <x, k> < 0 remove the component along k: x - <x, k> / <k, k> k
        coef = torch.where(xk < 0, xk / kk, torch.zeros_like(xk)) * (1.0 - self.negative_slope)
        return x - coef * k

    def extra_repr(self) -> str:
        shared = ", shared direction" if self.share_direction else ""
        return f"{self.rep_in}, negative_slope={self.negative_slope}{shared}"


class VNMish(_Directional):
    """Smooth vector-neuron activation: the component ``d = <x, k^>`` of each vector along its
    learned unit direction ``k^`` is replaced by ``mish(d)``, the orthogonal part is kept.

    SO(3)-equivariant; NOT scale-homogeneous (mish is not): use it on canonical,
    scale-normalised features, as EquiBot's U-Net does.
    """

    def __init__(
        self, channels: int, *, share_direction: bool = False, channel_dim: int = -2
    ) -> None:
        super().__init__(channels, share_direction, channel_dim)

    def forward(self, x: Tensor) -> Tensor:
        _check_input(x, self.channels, self.channel_dim)
        k, xk, kk = self._direction(x)
        knorm = kk.sqrt()
        d = xk / knorm  # component along the unit direction k / |k|
        return x + ((F.mish(d) - d) / knorm) * k

    def extra_repr(self) -> str:
        shared = ", shared direction" if self.share_direction else ""
        return f"{self.rep_in}{shared}, not scale-homogeneous"


def _check_pool_dim(x: Tensor, dim: int, channel_dim: int) -> int:
    if not isinstance(dim, int) or dim >= channel_dim:
        raise ValueError(
            f"dim must be a negative int before channel_dim={channel_dim}, got {dim=!r}"
        )
    if x.ndim < -dim:
        raise ValueError(f"x of shape {tuple(x.shape)} has no dim {dim}")
    if x.shape[dim] < 1:
        raise ValueError(f"cannot pool over an empty dim {dim}: x shape {tuple(x.shape)}")
    return dim


class VNMeanPool(nn.Module):
    """``(..., n, c, 3) -> (..., c, 3)``: mean over the points axis ``dim`` (default -3)."""

    def __init__(self, channels: int, *, dim: int = -3, channel_dim: int = -2) -> None:
        super().__init__()
        _check_channels(channels, "channels")
        self.channels, self.dim, self.channel_dim = channels, dim, _check_channel_dim(channel_dim)
        self.rep_in = self.rep_out = VNLayout(channels)

    def forward(self, x: Tensor) -> Tensor:
        _check_input(x, self.channels, self.channel_dim)
        return x.mean(dim=_check_pool_dim(x, self.dim, self.channel_dim))

    def extra_repr(self) -> str:
        return f"{self.rep_in}, mean over dim {self.dim}"


class VNMaxPool(nn.Module):
    """``(..., n, c, 3) -> (..., c, 3)``: per channel, the vector among the ``n`` (axis ``dim``)
    with the largest projection on a learned direction ``k = U x`` (Deng et al. 2021).

    Equivariant and scale-homogeneous of degree 1 (the arg-max is invariant). Not differentiable
    with respect to the choice (gradients flow to the chosen vectors only).
    """

    def __init__(self, channels: int, *, dim: int = -3, channel_dim: int = -2) -> None:
        super().__init__()
        _check_channels(channels, "channels")
        self.channels, self.dim, self.channel_dim = channels, dim, _check_channel_dim(channel_dim)
        self.rep_in = self.rep_out = VNLayout(channels)
        self.direction = _init_weight(channels, channels)

    def forward(self, x: Tensor) -> Tensor:
        _check_input(x, self.channels, self.channel_dim)
        dim = _check_pool_dim(x, self.dim, self.channel_dim)
        score = vn_dot(x, _mix(x, self.direction, self.channel_dim), self.channel_dim, True)
        idx = score.argmax(dim=dim, keepdim=True)  # invariant choice
        shape = list(idx.shape)
        shape[self.channel_dim + 1] = 3
        idx = idx.expand(shape)
        return x.gather(dim, idx).squeeze(dim)

    def extra_repr(self) -> str:
        return f"{self.rep_in}, max along a learned direction over dim {self.dim}"


class VNInvariant(nn.Module):
    """``(..., c, 3) -> (..., c * frame)`` invariant read-out (Deng et al. 2021).

    A learned equivariant frame ``T = V x`` of ``frame`` unit vectors (default 3) is built
    from the features; the output holds the coordinates ``<x_i, T_j / |T_j|>`` (channel-major,
    ``i * frame + j``). Rotation-invariant; homogeneous of degree 1 in scale (so SE(3)-invariant,
    and SIM(3)-"invariant up to s").
    """

    def __init__(self, channels: int, frame: int = 3, *, channel_dim: int = -2) -> None:
        super().__init__()
        _check_channels(channels, "channels")
        _check_channels(frame, "frame")
        self.channels, self.frame = channels, frame
        self.channel_dim = _check_channel_dim(channel_dim)
        self.rep_in, self.rep_out = VNLayout(channels), ScalarLayout(channels * frame)
        self.frame_weight = _init_weight(frame, channels)

    def forward(self, x: Tensor) -> Tensor:
        _check_input(x, self.channels, self.channel_dim)
        cd = self.channel_dim
        xt = x.movedim((cd, cd + 1), (-2, -1))  # (..., c, 3)
        t = F.linear(xt.transpose(-1, -2), self.frame_weight).transpose(-1, -2)  # (..., f, 3)
        t = t / (t * t).sum(-1, keepdim=True).sqrt().clamp_min(_EPS)
        inv = xt @ t.transpose(-1, -2)  # (..., c, f)
        return inv.flatten(-2)

    def extra_repr(self) -> str:
        return f"{self.rep_in} -> {self.rep_out}, frame of {self.frame} learned unit vectors"


class VecConv1d(nn.Module):
    """Temporal convolution of 3-vector channels: ``(b, c_in, 3, T) -> (b, c_out, 3, T')``.

    One ``(c_out, c_in, kernel)`` weight shared by x, y and z, no bias (EquiBot's VecConv1D):
    SO(3)-equivariant and homogeneous of degree 1 in scale. Layout: channels, xyz, time
    (``channel_dim=-3`` for the other layers here). ``padding`` defaults to ``kernel // 2``
    ("same" length for odd kernels at stride 1).
    """

    def __init__(
        self, c_in: int, c_out: int, kernel: int, *, stride: int = 1, padding: int | None = None
    ) -> None:
        super().__init__()
        _check_channels(c_in, "c_in")
        _check_channels(c_out, "c_out")
        _check_channels(kernel, "kernel")
        _check_channels(stride, "stride")
        self.c_in, self.c_out, self.kernel, self.stride = c_in, c_out, kernel, stride
        self.padding = kernel // 2 if padding is None else int(padding)
        if self.padding < 0:
            raise ValueError(f"padding must be >= 0, got {padding=!r}")
        self.rep_in, self.rep_out = VNLayout(c_in), VNLayout(c_out)
        w = torch.empty(c_out, c_in, kernel)
        bound = 1.0 / math.sqrt(c_in * kernel)
        nn.init.uniform_(w, -bound, bound)
        self.weight = nn.Parameter(w)

    def forward(self, x: Tensor) -> Tensor:
        if x.ndim != 4 or x.shape[1] != self.c_in or x.shape[2] != 3:
            raise ValueError(f"x must be (b, {self.c_in}, 3, T), got shape {tuple(x.shape)}")
        # x, y and z rows go through the same 1-D convolution, as a batch of 3 b sequences
        b, c, _, t = x.shape
        y = F.conv1d(
            x.transpose(1, 2).reshape(b * 3, c, t),
            self.weight,
            stride=self.stride,
            padding=self.padding,
        )  # (3 b, c_out, T')
        return y.reshape(b, 3, self.c_out, y.shape[-1]).transpose(1, 2)

    def extra_repr(self) -> str:
        return (
            f"{self.rep_in} -> {self.rep_out}, kernel={self.kernel}, stride={self.stride}, "
            f"padding={self.padding}, layout (b, c, 3, T), no bias"
        )
