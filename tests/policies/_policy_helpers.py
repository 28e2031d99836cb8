"""Shared helpers of the policy tests (tiny policies on the synthetic store)."""

from __future__ import annotations

import pytest
import torch

from equimanip.data import make_synthetic_store
from equimanip.policies import config_class, make_policy


def tiny_store():
    return make_synthetic_store(None, n_episodes=2, episode_len=20, n_points=32, seed=0)


def tiny_policy(name: str, store, seed: int = 0):
    torch.manual_seed(seed)
    policy = make_policy(config_class(name).tiny())
    policy.fit_normalizer(store)
    return policy


def batch_for(policy, store, b: int = 4):
    ds = policy.make_dataset(store)
    step = max(1, len(ds) // b)
    return ds.get_batch(list(range(0, len(ds), step))[:b])


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny models: extra threads only contend on the shared 2-core CPU (measured: 100 tiny
    training steps took 167 s with the default threads under load, 3.4 s with one)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
