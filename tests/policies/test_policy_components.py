"""Shared components: step embedding, temporal U-Net, diffusion sampler, encoders."""

from __future__ import annotations

import math

import pytest
import torch

from equimanip.policies.components import (
    ConditionalUnet1D,
    DiffusionSampler,
    ObsEncoderConfig,
    ObservationEncoder,
    PointMLPEncoder,
    SchedulerConfig,
    UNetConfig,
    sinusoidal_embedding,
)


def test_sinusoidal_embedding():
    t = torch.tensor([0, 3, 99])
    e = sinusoidal_embedding(t, 8)
    assert e.shape == (3, 8)
    torch.testing.assert_close(e[0], torch.tensor([0.0] * 4 + [1.0] * 4))
    w = torch.exp(torch.arange(4) * (-math.log(10000.0) / 3))
    torch.testing.assert_close(e[1], torch.cat([(3 * w).sin(), (3 * w).cos()]))
    with pytest.raises(ValueError, match="dim=7"):
        sinusoidal_embedding(t, 7)


def test_unet_shapes_and_conditioning():
    torch.manual_seed(0)
    cfg = UNetConfig(down_dims=(16, 32, 64), step_embed_dim=16)
    net = ConditionalUnet1D(10, 6, cfg)
    x, t, c = torch.randn(3, 16, 10), torch.tensor([0, 5, 9]), torch.randn(3, 6)
    y = net(x, t, c)
    assert y.shape == (3, 16, 10)
    # the global condition and the step change the output (FiLM is wired)
    assert not torch.allclose(net(x, t, c + 1.0), y)
    assert not torch.allclose(net(x, t + 1, c), y)
    # samples are independent (GroupNorm normalizes per sample)
    torch.testing.assert_close(net(x[:1], t[:1], c[:1]), y[:1], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="multiple of 4"):
        net(torch.randn(1, 10, 10), t[:1], c[:1])
    with pytest.raises(ValueError, match="global_cond"):
        net(x, t, None)
    with pytest.raises(ValueError, match="divisible by self.n_groups=8"):
        UNetConfig(down_dims=(12, 24))
    cpu = UNetConfig.cpu()
    assert cpu.down_dims == (64, 128, 256) and UNetConfig().down_dims == (256, 512, 1024)


@pytest.mark.parametrize("kind, pred", [("ddpm", "epsilon"), ("ddim", "sample")])
def test_sampler(kind, pred):
    cfg = SchedulerConfig(
        kind=kind, num_train_timesteps=100, num_inference_steps=10, prediction_type=pred
    )
    s = DiffusionSampler(cfg)
    x0 = torch.rand(4, 8, 3) * 1.6 - 0.8
    noisy, target, t = s.noise(x0, generator=torch.Generator().manual_seed(0))
    assert noisy.shape == x0.shape and t.shape == (4,) and t.dtype == torch.int64
    if pred == "sample":
        torch.testing.assert_close(target, x0)
    # a perfect denoiser recovers x0
    ab = s._train.alphas_cumprod

    def oracle(x, tt):
        if pred == "sample":
            return x0
        a = ab[tt].view(-1, 1, 1)
        return (x - a.sqrt() * x0) / (1 - a).sqrt()

    out = s.sample(oracle, x0.shape, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(out, x0, atol=2e-3, rtol=0)
    # same generator -> same samples; explicit noise is used as given
    f = lambda x, tt: torch.zeros_like(x)
    a = s.sample(f, (2, 8, 3), generator=torch.Generator().manual_seed(5))
    b = s.sample(f, (2, 8, 3), generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    n = torch.randn(2, 8, 3, generator=torch.Generator().manual_seed(5))
    c = s.sample(f, (2, 8, 3), noise=n, generator=torch.Generator().manual_seed(5))
    if kind == "ddim":
        torch.testing.assert_close(c, a, rtol=0, atol=0)
    with pytest.raises(ValueError, match="noise shape"):
        s.sample(f, (2, 8, 3), noise=n[:1])


def test_scheduler_config_checks():
    with pytest.raises(ValueError, match="kind='flow'"):
        SchedulerConfig(kind="flow")
    with pytest.raises(ValueError, match="num_inference_steps=200"):
        SchedulerConfig(num_inference_steps=200)


def test_point_encoder():
    torch.manual_seed(0)
    enc = PointMLPEncoder(3)
    assert [m.out_features for m in enc.mlp if isinstance(m, torch.nn.Linear)] == [64, 128, 256]
    assert isinstance(enc.mlp[1], torch.nn.LayerNorm) and enc.out_dim == 64
    pts = torch.randn(2, 5, 20, 3)
    y = enc(pts)
    assert y.shape == (2, 5, 64)
    perm = torch.randperm(20)
    torch.testing.assert_close(enc(pts[:, :, perm]), y)  # order of points does not matter
    obs_enc = ObservationEncoder(("point_cloud", "agent_pos"), 2, ObsEncoderConfig())
    feat = obs_enc({"point_cloud": torch.randn(3, 2, 20, 3), "agent_pos": torch.randn(3, 2, 13)})
    assert feat.shape == (3, 2 * (64 + 64)) == (3, obs_enc.out_dim)
    with pytest.raises(ValueError, match="no encoder for obs key 'depth'"):
        ObservationEncoder(("depth",), 2, ObsEncoderConfig())
