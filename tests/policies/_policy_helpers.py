"""Shared helpers of the policy tests (tiny policies on the synthetic store)."""

from __future__ import annotations

import torch

from equimanip.data import make_synthetic_store
from equimanip.policies import config_class, make_policy


def tiny_store():
    return make_synthetic_store(
        None, n_episodes=2, episode_len=20, n_points=32, wrist_rgb=(84, 84), seed=0
    )


def tiny_policy(name: str, store, seed: int = 0):
    torch.manual_seed(seed)
    policy = make_policy(config_class(name).tiny())
    policy.fit_normalizer(store)
    return policy


def batch_for(policy, store, b: int = 4):
    ds = policy.make_dataset(store)
    step = max(1, len(ds) // b)
    return ds.get_batch(list(range(0, len(ds), step))[:b])
