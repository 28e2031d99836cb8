"""Diffusion schedulers (diffusers' DDPM / DDIM) and a small sampler used by dp, dp3, equibot.

Training::

    noisy, target, t = sampler.noise(x0, generator=None)   # x0 (b, h, d) normalized
    loss = F.mse_loss(model(noisy, t, cond), target)        # target: noise or x0

Inference::

    x0 = sampler.sample(lambda x, t: model(x, t, cond), (b, h, d), generator=g)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .chunks import ChunkSampler, Network

__all__ = ["DiffusionSampler", "SchedulerConfig"]

_KINDS = ("ddpm", "ddim")
_PRED = ("epsilon", "sample")


@dataclass(kw_only=True)
class SchedulerConfig:
    """Noise schedule and sampler.

    Attributes:
        kind: "ddpm" (stochastic, Diffusion Policy) or "ddim" (deterministic, eta 0; DP3).
        num_train_timesteps: diffusion steps at training.
        num_inference_steps: denoising steps at inference (<= num_train_timesteps).
        beta_schedule: diffusers' name; "squaredcos_cap_v2" is the cosine schedule.
        clip_sample: clip the predicted clean sample to [-clip_sample_range, clip_sample_range].
        prediction_type: "epsilon" (the noise) or "sample" (the clean sequence).
    """

    kind: str = "ddpm"
    num_train_timesteps: int = 100
    num_inference_steps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    prediction_type: str = "epsilon"

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"{self.kind=} must be one of {_KINDS}")
        if self.prediction_type not in _PRED:
            raise ValueError(f"{self.prediction_type=} must be one of {_PRED}")
        if self.num_train_timesteps < 1:
            raise ValueError(f"{self.num_train_timesteps=} must be >= 1")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(
                f"{self.num_inference_steps=} must be in [1, {self.num_train_timesteps=}]"
            )
        if self.clip_sample_range <= 0:
            raise ValueError(f"{self.clip_sample_range=} must be > 0")


def _make_scheduler(cfg: SchedulerConfig):
    common = dict(
        num_train_timesteps=cfg.num_train_timesteps,
        beta_schedule=cfg.beta_schedule,
        clip_sample=cfg.clip_sample,
        clip_sample_range=cfg.clip_sample_range,
        prediction_type=cfg.prediction_type,
    )
    if cfg.kind == "ddpm":
        from diffusers.schedulers.scheduling_ddpm import DDPMScheduler

        return DDPMScheduler(variance_type="fixed_small", **common)
    from diffusers.schedulers.scheduling_ddim import DDIMScheduler

    return DDIMScheduler(set_alpha_to_one=True, steps_offset=0, **common)


class DiffusionSampler(ChunkSampler):
    """Forward noising for training and the reverse loop for inference (not an nn.Module: it
    has no parameters, and is rebuilt from its config); ``sample(denoise, shape, *,
    generator=, noise=, device=, dtype=)`` (:class:`~.chunks.ChunkSampler`)."""

    def __init__(self, config: SchedulerConfig) -> None:
        self.config = config
        self._train = _make_scheduler(config)
        self._infer = _make_scheduler(config)  # separate: set_timesteps mutates state

    def noise(
        self, x0: Tensor, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """x0 (b, ...) clean -> (noisy (b, ...), target (b, ...), timesteps (b,) int64).

        The target is the noise for "epsilon" and ``x0`` for "sample".
        """
        b = x0.shape[0]
        eps = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
        t = torch.randint(
            0, self.config.num_train_timesteps, (b,), generator=generator, device=x0.device
        )
        noisy = self._train.add_noise(x0, eps, t)
        return noisy, (eps if self.config.prediction_type == "epsilon" else x0), t

    def _run(self, denoise: Network, x: Tensor, generator: torch.Generator | None) -> Tensor:
        """The reverse process from ``x`` -> clean sample: ``denoise(x (b, ...), t (b,)
        int64) -> model output`` (noise or clean sample, per ``prediction_type``); DDPM draws
        its per-step noise with ``generator``."""
        sched = self._infer
        sched.set_timesteps(self.config.num_inference_steps, device=x.device)
        kwargs = {"generator": generator} if self.config.kind == "ddpm" else {"eta": 0.0}
        for t in sched.timesteps:
            tt = torch.full((x.shape[0],), int(t), device=x.device, dtype=torch.long)
            out = denoise(x, tt)
            x = sched.step(out, t, x, **kwargs).prev_sample
        return x
