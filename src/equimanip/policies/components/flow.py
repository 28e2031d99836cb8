"""Rectified flow (flow matching on straight paths), beside :mod:`.diffusion`'s DDPM / DDIM.

``x_tau = (1 - tau) eps + tau a`` runs from noise (tau = 0) to the action (tau = 1); the
network learns the velocity ``a - eps``. Training::

    x_tau, target, tau = sampler.noise(a, generator=None)   # a (b, h, d) normalized
    loss = F.mse_loss(model(x_tau, tau, cond), target)      # tau (b,) float in [0, 1]

Inference (``num_inference_steps`` Euler or midpoint steps from tau = 0 to 1)::

    a = sampler.sample(lambda x, tau: model(x, tau, cond), (b, h, d), generator=g)

``tau`` is a float in [0, 1]; a sinusoidal embedding needs it spread out (for example
``sinusoidal_embedding(1000 * tau, dim)``). The caller may pass the initial ``noise`` itself
(EquiBot's policy draws it in the gripper's frame, so that the same seed maps ``g·obs`` to
``g·action`` exactly); otherwise it is drawn with the caller's ``generator``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .chunks import ChunkSampler, Network

__all__ = ["FlowConfig", "FlowSampler"]

INTEGRATORS = ("euler", "midpoint")
TIME_DISTRIBUTIONS = ("uniform", "logit_normal", "beta")


@dataclass(kw_only=True)
class FlowConfig:
    """Rectified-flow training times and integrator.

    Attributes:
        num_inference_steps: integration steps from noise to action (E3Flow: 10).
        integrator: "euler" (one velocity evaluation per step) or "midpoint" (two per step,
            second order).
        time_distribution: how training times tau are drawn: "uniform" on [0, 1];
            "logit_normal" ``sigmoid(N(logit_mean, logit_std))`` (Stable Diffusion 3);
            "beta" as in pi0, ``tau = beta_cutoff * (1 - u)``, ``u ~ Beta(beta_alpha, 1)``,
            which favours noisy times (tau near 0).
        logit_mean, logit_std: the logit-normal's parameters.
        beta_alpha, beta_cutoff: the beta distribution's (pi0: 1.5, 0.999).
    """

    num_inference_steps: int = 10
    integrator: str = "euler"
    time_distribution: str = "uniform"
    logit_mean: float = 0.0
    logit_std: float = 1.0
    beta_alpha: float = 1.5
    beta_cutoff: float = 0.999

    def __post_init__(self) -> None:
        n = self.num_inference_steps
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"FlowConfig.num_inference_steps={n!r} must be a positive int")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"{self.integrator=} must be one of {INTEGRATORS}")
        if self.time_distribution not in TIME_DISTRIBUTIONS:
            raise ValueError(f"{self.time_distribution=} must be one of {TIME_DISTRIBUTIONS}")
        if not self.logit_std > 0:
            raise ValueError(f"{self.logit_std=} must be > 0")
        if not self.beta_alpha > 0:
            raise ValueError(f"{self.beta_alpha=} must be > 0")
        if not 0 < self.beta_cutoff <= 1:
            raise ValueError(f"{self.beta_cutoff=} must be in (0, 1]")


class FlowSampler(ChunkSampler):
    """Training pairs and the integration loop of rectified flow (no parameters: rebuilt from
    its config, like :class:`DiffusionSampler`); ``sample(velocity, shape, *, generator=,
    noise=, device=, dtype=)`` (:class:`~.chunks.ChunkSampler`)."""

    def __init__(self, config: FlowConfig) -> None:
        self.config = config

    def sample_time(
        self,
        b: int,
        *,
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> Tensor:
        """``(b,)`` training times in [0, 1] from ``config.time_distribution``."""
        c = self.config
        if c.time_distribution == "logit_normal":
            z = torch.randn(b, generator=generator, device=device, dtype=dtype)
            return torch.sigmoid(c.logit_mean + c.logit_std * z)
        u = torch.rand(b, generator=generator, device=device, dtype=dtype)
        if c.time_distribution == "uniform":
            return u
        # Beta(alpha, 1) by its inverse CDF u^(1/alpha): exact, and drawn with `generator`
        return c.beta_cutoff * (1.0 - u.pow(1.0 / c.beta_alpha))

    def noise(
        self,
        a: Tensor,
        generator: torch.Generator | None = None,
        *,
        eps: Tensor | None = None,
        tau: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Action ``a (b, ...)`` -> ``(x_tau (b, ...), target a - eps (b, ...), tau (b,))``.

        ``eps`` (like ``a``) and ``tau`` (b,) are drawn with ``generator`` (eps first) unless
        given.
        """
        b = a.shape[0]
        if eps is None:
            eps = torch.randn(a.shape, generator=generator, device=a.device, dtype=a.dtype)
        elif eps.shape != a.shape:
            raise ValueError(f"FlowSampler.noise: eps shape {tuple(eps.shape)} != a's {a.shape}")
        if tau is None:
            tau = self.sample_time(b, generator=generator, device=a.device, dtype=a.dtype)
        elif tau.shape != (b,):
            raise ValueError(f"FlowSampler.noise: tau must be ({b},), got {tuple(tau.shape)}")
        t = tau.to(a.dtype).reshape(b, *([1] * (a.ndim - 1)))
        return (1.0 - t) * eps + t * a, a - eps, tau

    def _run(self, velocity: Network, x: Tensor, generator: torch.Generator | None) -> Tensor:
        """Integrate ``dx/dtau = velocity(x (b, ...), tau (b,))`` from ``x`` at tau = 0 to
        tau = 1 in ``num_inference_steps`` equal steps (deterministic given ``x``)."""
        n = self.config.num_inference_steps
        b, dt = x.shape[0], 1.0 / n

        def v(x: Tensor, tau: float) -> Tensor:
            return velocity(x, torch.full((b,), tau, device=x.device, dtype=x.dtype))

        for i in range(n):
            tau = i * dt
            if self.config.integrator == "euler":
                x = x + dt * v(x, tau)
            else:  # midpoint
                x = x + dt * v(x + 0.5 * dt * v(x, tau), tau + 0.5 * dt)
        return x
