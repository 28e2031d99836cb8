"""Policy protocol: config invariants, registry, config JSON round trip, dp's two inputs."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from _policy_helpers import batch_for, tiny_store

from equimanip.policies import (
    Policy,
    PolicyConfig,
    config_class,
    config_from_dict,
    config_to_dict,
    make_policy,
    policy_names,
    register_policy,
)
from equimanip.policies.dp import DPConfig


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(horizon=0), "horizon=0"),
        (dict(n_action_steps=16), r"n_obs_steps - 1 \+ n_action_steps = 17"),
        (dict(obs_keys=()), "obs_keys"),
        (dict(point_dim=4), "point_dim=4"),
    ],
)
def test_config_invariants(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PolicyConfig(**kwargs)


def test_unet_divisibility_checked():
    from equimanip.policies.components import UNetConfig

    with pytest.raises(ValueError, match=r"horizon=12 must be a multiple of 8"):
        DPConfig(horizon=12, unet=UNetConfig(down_dims=(8, 16, 32, 64)))


def test_registry():
    assert config_class("dp") is DPConfig
    with pytest.raises(ValueError, match=r"unknown policy name='nope'"):
        config_class("nope")

    @dataclasses.dataclass(kw_only=True)
    class WrongName(PolicyConfig):
        name: str = "something_else"

    class P(Policy):
        pass

    with pytest.raises(ValueError, match="must default to 'test_only'"):
        register_policy("test_only")(WrongName, P)
    with pytest.raises(ValueError, match="needs a DPConfig"):
        make_policy(PolicyConfig(name="dp"))
    assert "test_only" not in policy_names()


@pytest.mark.parametrize("name", policy_names())
def test_config_json_round_trip(name):
    cfg = config_class(name).tiny()
    d = config_to_dict(cfg)
    assert d["name"] == name
    back = config_from_dict(type(cfg), d)
    assert back == cfg
    with pytest.raises(ValueError, match="no field 'bogus'"):
        config_from_dict(type(cfg), {**d, "bogus": 1})


def test_dp_with_point_cloud_observation():
    store = tiny_store()
    policy = make_policy(DPConfig.tiny(obs_keys=("point_cloud", "agent_pos")))
    policy.fit_normalizer(store)
    batch = batch_for(policy, store, b=2)
    assert batch["obs/point_cloud"].shape[1:] == (2, 32, 3)
    loss, _ = policy.compute_loss(batch)
    loss.backward()
    enc = policy.encoder.encoders["point_cloud"]
    assert enc.mlp[0].weight.grad is not None and enc.mlp[0].weight.grad.abs().sum() > 0
    a = policy.eval().predict_action(batch, generator=torch.Generator().manual_seed(0))
    assert a.shape == (2, 16, 10)


def test_point_cloud_channels_and_forward():
    from equimanip.data import make_synthetic_store
    from equimanip.policies.dp3 import DP3Config

    store = make_synthetic_store(None, n_episodes=2, episode_len=20, n_points=16, rgb=True)
    for point_dim in (3, 6):
        torch.manual_seed(0)
        policy = make_policy(DP3Config.tiny(point_dim=point_dim))
        policy.fit_normalizer(store)
        assert policy.normalizer.dim("point_cloud") == point_dim
        assert policy.encoder.encoders["point_cloud"].in_dim == point_dim
        batch = batch_for(policy, store, b=2)
        assert batch["obs/point_cloud"].shape[-1] == 6  # the dataset keeps every channel
        torch.manual_seed(1)
        loss, _ = policy(batch)  # forward is compute_loss (for DDP)
        torch.manual_seed(1)
        torch.testing.assert_close(loss, policy.compute_loss(batch)[0])
