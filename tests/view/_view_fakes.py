"""Small stores, a tiny saved run and a fake keyframe policy for the viewer's tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from equimanip.data import make_synthetic_episodes, write_store
from equimanip.policies import config_class, make_policy, save_policy

MAGENTA = (1.0, 0.0, 1.0)  # a colour no part of viser's page uses


def episodes(
    n_episodes: int = 2, length: int = 12, n_points: int = 64, *, rgb: str = "point_rgb", seed=0
) -> tuple[list[dict[str, np.ndarray]], dict]:
    """Synthetic episodes; ``rgb``: ``"point_rgb"`` (a separate key, random colours in [0, 1]),
    ``"magenta"`` (point_rgb, every point magenta), ``"cloud"`` (channels 3:6 of the cloud)
    or ``"none"``."""
    eps, meta = make_synthetic_episodes(n_episodes, length, n_points, rgb=rgb != "none", seed=seed)
    for ep in eps:
        if rgb in ("point_rgb", "magenta"):
            ep["point_rgb"] = ep["point_cloud"][..., 3:].copy()
            ep["point_cloud"] = ep["point_cloud"][..., :3].copy()
        if rgb == "magenta":
            ep["point_rgb"][:] = np.asarray(MAGENTA, np.float32)
    return eps, meta


def write(path: Path, eps, meta) -> Path:
    write_store(path, eps, meta)
    return path


def make_tiny_dp3_run(root: Path, store) -> Path:
    """A run directory (policy/ + data.json) of an untrained tiny dp3 fitted on ``store``."""
    torch.manual_seed(0)
    policy = make_policy(config_class("dp3").tiny())
    policy.fit_normalizer(store)
    save_policy(policy, root / "policy")
    (root / "data.json").write_text(json.dumps({"task": "synthetic"}))
    return root


class _KeyframeConfig:
    name = "fake_keyframe"
    obs_keys = ("point_cloud", "agent_pos")
    n_obs_steps = horizon = n_action_steps = 1
    action_start = 0


class FakeKeyframePolicy(nn.Module):
    """A keyframe policy (EquAct's interface): returns the latest gripper position raised by
    0.1 m, identity-free rotation from agent_pos, finger +1; records every batch."""

    dataset_kind = "keyframe"
    config = _KeyframeConfig()

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("anchor", torch.zeros(1))
        self.batches: list[dict] = []

    def predict_action(self, batch, generator=None):
        self.batches.append(batch)
        agent = batch["obs/agent_pos"][:, -1].to(torch.float64)  # (b, 13)
        rot = agent[:, 3:12].reshape(-1, 3, 3)
        pos = agent[:, :3] + torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64)
        ones = torch.ones(len(agent), 1, dtype=torch.float64)
        return torch.cat([pos, rot[:, :, 0], rot[:, :, 1], ones], -1)[:, None]  # (b, 1, 10)
