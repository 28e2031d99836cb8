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


def random_world_batch(b: int, t: int, n: int, h: int, seed: int = 0, dtype=torch.float64):
    """A random world-frame batch: clouds (b, t, n, 3) around (0.5, 0, 0.1), agent_pos (b, t, 13)
    with random rotations, actions (b, h, 10) with random target rotations and ±1 fingers, and
    one random gravity direction per sample (b, t, 3), as a rotated scene would have it.
    Returns the tensors and the generator, for callers that draw more keys from it."""
    from equimanip.geometry import random_rotation_matrix

    gen = torch.Generator().manual_seed(seed)
    pc = torch.randn(b, t, n, 3, generator=gen, dtype=dtype) * 0.2 + torch.tensor([0.5, 0, 0.1])
    rot = random_rotation_matrix(b, t, generator=gen, dtype=dtype)
    agent = torch.cat(
        [
            torch.randn(b, t, 3, generator=gen, dtype=dtype) * 0.1 + 0.4,
            rot.reshape(b, t, 9),
            torch.rand(b, t, 1, generator=gen, dtype=dtype),
        ],
        -1,
    )
    ra = random_rotation_matrix(b, h, generator=gen, dtype=dtype)
    act = torch.cat(
        [
            torch.randn(b, h, 3, generator=gen, dtype=dtype) * 0.1 + 0.4,
            ra[..., :, 0],
            ra[..., :, 1],
            torch.randn(b, h, 1, generator=gen, dtype=dtype).sign(),
        ],
        -1,
    )
    down = torch.randn(b, 1, 3, generator=gen, dtype=dtype)
    gravity = (down / down.norm(dim=-1, keepdim=True)).expand(b, t, 3)
    batch = {"obs/point_cloud": pc, "obs/agent_pos": agent, "obs/gravity": gravity, "action": act}
    return batch, gen
