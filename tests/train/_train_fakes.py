"""Tiny policy and dataset for the trainer's tests (no dependence on equimanip.policies)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(kw_only=True)
class FakeConfig:
    dim: int = 4
    hidden: int = 16


class FakePolicy(nn.Module):
    """Noisy regression ``y = W x``; the noise comes from torch's global RNG (like a diffusion
    policy's noise), so an exact resume must restore the RNG as well as the weights."""

    name = "fake"

    def __init__(self, config: FakeConfig | None = None) -> None:
        super().__init__()
        self.config = config or FakeConfig()
        d, h = self.config.dim, self.config.hidden
        self.net = nn.Sequential(nn.Linear(d, h), nn.Mish(), nn.Linear(h, d))
        self.register_buffer("scale", torch.ones(d))

    def compute_loss(self, batch):
        x = batch["obs"] * self.scale
        noise = 0.01 * torch.randn_like(x)
        pred = self.net(x + noise)
        loss = nn.functional.mse_loss(pred, batch["action"])
        return loss, {"pred_abs": pred.abs().mean().detach()}


class OtherPolicy(FakePolicy):
    name = "other"


class FakeDataset(torch.utils.data.Dataset):
    def __init__(self, n: int = 40, dim: int = 4, seed: int = 0, nan_at: int | None = None):
        g = torch.Generator().manual_seed(seed)
        self.obs = torch.randn(n, dim, generator=g)
        w = torch.randn(dim, dim, generator=g)
        self.action = self.obs @ w.T
        if nan_at is not None:
            self.obs[:, 0] = float("nan")

    def __len__(self) -> int:
        return len(self.obs)

    def __getitem__(self, i: int):
        return {"obs": self.obs[i], "action": self.action[i]}


def tiny_config(**overrides):
    """The trainer tests' TrainConfig: 8 CPU steps of batch 8, checkpoints every 4, seeded."""
    from equimanip.train import TrainConfig

    base = dict(
        steps=8,
        batch_size=8,
        lr=1e-2,
        warmup=2,
        ckpt_every=4,
        log_every=1,
        device="cpu",
        progress=False,
        seed=3,
    )
    return TrainConfig(**{**base, **overrides})


def seeded_fake_policy() -> FakePolicy:
    torch.manual_seed(0)
    return FakePolicy(FakeConfig())
