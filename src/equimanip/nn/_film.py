"""FiLM conditioning of SH features: iFiLM (EquAct), DegreeScaleFiLM, and EFiLM (E3Flow eq. 13).

- ``iFiLM`` and ``DegreeScaleFiLM`` multiply every degree-l block by an invariant per-(l, c)
  scale and shift only l = 0: exactly equivariant because the condition enters through
  invariants (an invariant vector; for ``DegreeScaleFiLM`` also the l = 0 values and per-degree
  norms of an SH condition).
- ``EFiLM`` is E3Flow's eq. 13, ``h_l' = (gamma_l^T h_l) h_l / |h_l| + beta_l``, with
  ``gamma_l``, ``beta_l`` equivariant (type-l) linear maps of an SH condition: it shifts every
  degree, by an equivariant vector.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..reps import SHLayout, degree_of_row, num_sh
from ._linear import EquivariantLinear, _check_pos_int, check_sh_features
from ._points import check_finite


def _mlp(d_in: int, hidden: int, d_out: int) -> nn.Sequential:
    mlp = nn.Sequential(nn.Linear(d_in, hidden), nn.SiLU(), nn.Linear(hidden, d_out))
    nn.init.zeros_(mlp[-1].weight)  # starts as the identity modulation
    nn.init.zeros_(mlp[-1].bias)
    return mlp


def _check_cond(cond: Tensor, dim: int, name: str = "cond") -> None:
    if not isinstance(cond, Tensor) or cond.ndim < 1 or cond.shape[-1] != dim:
        shape = tuple(cond.shape) if isinstance(cond, Tensor) else type(cond).__name__
        raise ValueError(f"{name} must have shape (..., {dim}), got {shape}")
    if not torch.compiler.is_compiling():
        check_finite(name, cond)


class iFiLM(nn.Module):  # noqa: N801 - the paper's name
    """Invariant FiLM: ``MLP(cond) -> (gamma, beta)`` for l = 0 and ``alpha_l`` for l > 0.

    ``y_0 = (1 + gamma) * x_0 + beta``; ``y_l = (1 + alpha_l) * x_l`` (per channel). With
    ``scalars_only`` it is plain FiLM on the invariant part (``alpha_l = 0``: the l > 0 features
    pass unchanged), EquAct's "iFiLM -> FiLM" ablation.
    x: ``(..., M, c)``; cond: ``(..., cond_dim)`` invariant (e.g. a language embedding) whose
    leading dims broadcast against x's leading dims (unsqueeze a per-batch cond to ``(b, 1, d)``
    for ``x (b, n, M, c)``). The MLP's last layer starts at zero (identity).
    """

    def __init__(
        self,
        lmax: int,
        channels: int,
        cond_dim: int,
        hidden: int | None = None,
        *,
        scalars_only: bool = False,
    ) -> None:
        super().__init__()
        _check_pos_int("channels", channels)
        _check_pos_int("cond_dim", cond_dim)
        self.lmax, self.channels, self.cond_dim = lmax, channels, cond_dim
        self.scalars_only = bool(scalars_only)
        self.rep_in = self.rep_out = SHLayout(lmax, channels)
        n_scales = 1 if scalars_only else lmax + 1
        self.mlp = _mlp(cond_dim, hidden or max(cond_dim, channels), (n_scales + 1) * channels)
        # row -> index into (scale rows 0..lmax): row 0 uses gamma (index 0), degree l uses l
        self.register_buffer("scale_row", degree_of_row(lmax), persistent=False)

    def extra_repr(self) -> str:
        extra = ", scalars_only=True" if self.scalars_only else ""
        return f"{self.rep_in}, cond_dim={self.cond_dim}{extra}"

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        check_sh_features(x, self.lmax, self.channels)
        _check_cond(cond, self.cond_dim)
        if self.scalars_only:
            gamma, beta = self.mlp(cond).unflatten(-1, (2, self.channels)).unbind(-2)
            y0 = (1.0 + gamma[..., None, :]) * x[..., :1, :] + beta[..., None, :]
            return torch.cat([y0, x[..., 1:, :]], dim=-2)
        p = self.mlp(cond).unflatten(-1, (self.lmax + 2, self.channels))  # (..., lmax+2, c)
        scale = 1.0 + p[..., : self.lmax + 1, :]  # gamma (l=0), alpha_1..alpha_lmax
        beta = p[..., self.lmax + 1 :, :]  # (..., 1, c)
        y = x * scale[..., self.scale_row, :]
        return torch.cat([y[..., :1, :] + beta, y[..., 1:, :]], dim=-2)


class DegreeScaleFiLM(nn.Module):
    """FiLM from invariants: scale per (degree l, channel), shift on l = 0 only (not eq. 13;
    see ``EFiLM`` for E3Flow's operator).

    ``y_l = (1 + s_l) * x_l``, ``y_0 += b``, ``(s, b) = MLP(invariants)``; invariants are the
    scalar condition ``cond (..., cond_dim)`` and, when ``cond_lmax`` is given, the l = 0 values
    and per-degree norms ``|c_l|`` of an SH condition ``cond_sh (..., (cond_lmax+1)**2,
    cond_channels)`` (e.g. the observation encoder's equivariant features). x: ``(..., M, c)``;
    conditions broadcast against x's leading dims. Exact.
    """

    def __init__(
        self,
        lmax: int,
        channels: int,
        cond_dim: int = 0,
        cond_lmax: int | None = None,
        cond_channels: int = 0,
        hidden: int | None = None,
        eps: float = 1e-12,
    ) -> None:
        super().__init__()
        _check_pos_int("channels", channels)
        if cond_dim < 0:
            raise ValueError(f"cond_dim must be >= 0, got {cond_dim=}")
        if cond_lmax is not None:
            _check_pos_int("cond_channels", cond_channels)
        n_inv = cond_dim + (0 if cond_lmax is None else (cond_lmax + 1) * cond_channels)
        if n_inv == 0:
            raise ValueError(
                "DegreeScaleFiLM needs cond_dim > 0 or cond_lmax with cond_channels > 0"
            )
        self.lmax, self.channels, self.cond_dim = lmax, channels, cond_dim
        self.cond_lmax, self.cond_channels, self.eps = cond_lmax, cond_channels, eps
        self.rep_in = self.rep_out = SHLayout(lmax, channels)
        self.rep_cond = None if cond_lmax is None else SHLayout(cond_lmax, cond_channels)
        self.mlp = _mlp(n_inv, hidden or max(n_inv, channels), (lmax + 2) * channels)
        self.register_buffer("scale_row", degree_of_row(lmax), persistent=False)

    def extra_repr(self) -> str:
        return f"{self.rep_in}, cond_dim={self.cond_dim}, cond_sh={self.rep_cond}"

    def invariants(self, cond: Tensor | None, cond_sh: Tensor | None) -> Tensor:
        feats = []
        if self.cond_dim:
            if cond is None:
                raise ValueError(f"cond (..., {self.cond_dim}) is required, got None")
            _check_cond(cond, self.cond_dim)
            feats.append(cond)
        if self.cond_lmax is not None:
            if cond_sh is None:
                raise ValueError("cond_sh is required (cond_lmax was given), got None")
            check_sh_features(cond_sh, self.cond_lmax, self.cond_channels, name="cond_sh")
            feats.append(cond_sh[..., 0, :])
            for l in range(1, self.cond_lmax + 1):
                blk = cond_sh[..., l * l : (l + 1) ** 2, :]
                feats.append(torch.sqrt(blk.pow(2).sum(-2) + self.eps))
        if len(feats) > 1:  # broadcast the leading dims only
            lead = torch.broadcast_shapes(*(f.shape[:-1] for f in feats))
            feats = [f.expand(*lead, f.shape[-1]) for f in feats]
        return torch.cat(feats, dim=-1)

    def forward(
        self, x: Tensor, cond: Tensor | None = None, cond_sh: Tensor | None = None
    ) -> Tensor:
        check_sh_features(x, self.lmax, self.channels)
        p = self.mlp(self.invariants(cond, cond_sh)).unflatten(-1, (self.lmax + 2, self.channels))
        y = x * (1.0 + p[..., self.scale_row, :])
        return torch.cat([y[..., :1, :] + p[..., self.lmax + 1 :, :], y[..., 1:, :]], dim=-2)


class EFiLM(nn.Module):
    """E3Flow's equivariant FiLM (eq. 13): ``h_l' = (gamma_l^T h_l) h_l / |h_l| + beta_l``.

    Per degree l and channel c, ``h_l`` is the ``(2l+1)``-vector of x's rows of degree l,
    ``gamma_l^T h_l`` an invariant dot product over those rows and ``|h_l|`` its norm; the
    norm is taken as ``sqrt(|h_l|^2 + eps^2)``, so h = 0 gives ``beta_l`` with finite
    gradients. ``(gamma, beta) = EquivariantLinear(cond_sh)`` (per degree, weights independent
    of m, bias on l = 0), plus ``Linear(cond)`` on l = 0 when ``cond_dim > 0`` (an invariant
    condition such as the flow-time embedding: extra type-0 channels of the condition). Both
    are type-l vectors that rotate with the condition, so
    ``EFiLM(D h | D c) = D EFiLM(h | c)`` exactly (eqs. 14-20).

    x: ``(..., M, channels)``, ``M = (lmax+1)**2``; cond_sh: ``(..., (cond_lmax+1)**2,
    cond_channels)`` with ``cond_lmax >= lmax`` (degrees above lmax are not used); cond:
    ``(..., cond_dim)``. The conditions' leading dims broadcast against x's (a per-sample
    condition for x ``(b, t, M, c)`` is ``(b, 1, M', c')``). Output ``(..., M, channels)``.

    At l = 0 eq. 13 reads ``gamma_0 |h_0| + beta_0``: the sign of ``h_0`` does not pass
    through (a residual path around the layer keeps it).
    """

    def __init__(
        self,
        lmax: int,
        channels: int,
        cond_lmax: int,
        cond_channels: int,
        cond_dim: int = 0,
        eps: float = 1e-6,
    ) -> None:
        super().__init__()
        _check_pos_int("channels", channels)
        _check_pos_int("cond_channels", cond_channels)
        if isinstance(cond_lmax, bool) or not isinstance(cond_lmax, int) or cond_lmax < lmax:
            raise ValueError(
                f"cond_lmax must be an int >= lmax={lmax} (gamma_l, beta_l of degree l come "
                f"from the condition's degree l), got {cond_lmax=}"
            )
        if isinstance(cond_dim, bool) or not isinstance(cond_dim, int) or cond_dim < 0:
            raise ValueError(f"cond_dim must be an int >= 0, got {cond_dim=}")
        if not eps > 0:
            raise ValueError(f"eps must be > 0, got {eps=}")
        self.lmax, self.channels, self.eps = lmax, channels, eps
        self.cond_lmax, self.cond_channels, self.cond_dim = cond_lmax, cond_channels, cond_dim
        self.rep_in = self.rep_out = SHLayout(lmax, channels)
        self.rep_cond = SHLayout(cond_lmax, cond_channels)
        self.linear = EquivariantLinear(lmax, cond_channels, 2 * channels)  # -> [gamma, beta]
        self.scalar = nn.Linear(cond_dim, 2 * channels, bias=False) if cond_dim else None
        deg = degree_of_row(lmax)
        self.register_buffer("degree_of_row", deg, persistent=False)
        # (lmax+1, M) one-hot: sums the rows of each degree
        one_hot = (deg[None, :] == torch.arange(lmax + 1)[:, None]).to(torch.get_default_dtype())
        self.register_buffer("degree_sum", one_hot, persistent=False)

    def extra_repr(self) -> str:
        return f"{self.rep_in}, cond_sh={self.rep_cond}, cond_dim={self.cond_dim}, eps={self.eps}"

    def modulation(self, cond_sh: Tensor, cond: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """-> ``gamma, beta`` each ``(..., M, channels)``, equivariant in ``cond_sh``."""
        check_sh_features(cond_sh, self.cond_lmax, self.cond_channels, name="cond_sh")
        p = self.linear(cond_sh[..., : num_sh(self.lmax), :])  # (..., M, 2c)
        if self.scalar is not None:
            if cond is None:
                raise ValueError(f"cond (..., {self.cond_dim}) is required (cond_dim > 0)")
            _check_cond(cond, self.cond_dim)
            p = p + self.degree_sum[0, :, None].to(p.dtype) * self.scalar(cond).unsqueeze(-2)
        elif cond is not None:
            raise ValueError("cond was given but the layer has cond_dim=0")
        return p[..., : self.channels], p[..., self.channels :]

    def forward(self, x: Tensor, cond_sh: Tensor, cond: Tensor | None = None) -> Tensor:
        check_sh_features(x, self.lmax, self.channels)
        gamma, beta = self.modulation(cond_sh, cond)
        s = self.degree_sum.to(x.dtype)
        dot = torch.matmul(s, gamma * x)  # (..., lmax+1, c): gamma_l^T h_l
        norm = torch.sqrt(torch.matmul(s, x * x) + self.eps**2)  # (..., lmax+1, c)
        return (dot / norm)[..., self.degree_of_row, :] * x + beta
