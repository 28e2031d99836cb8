"""FlowSampler: the rectified-flow training pair, integrators' accuracy, determinism."""

import math

import pytest
import torch

from equimanip.policies.components import FlowConfig, FlowSampler

f64 = torch.float64


def _sampler(**kw):
    return FlowSampler(FlowConfig(**kw))


def test_training_pair_formula():
    a = torch.randn(4, 16, 10, dtype=f64)
    eps = torch.randn(4, 16, 10, dtype=f64)
    tau = torch.tensor([0.0, 0.25, 0.5, 1.0], dtype=f64)
    x, target, t = _sampler().noise(a, eps=eps, tau=tau)
    torch.testing.assert_close(x[0], eps[0])  # tau = 0: pure noise
    torch.testing.assert_close(x[3], a[3])  # tau = 1: the action
    torch.testing.assert_close(x[1], 0.75 * eps[1] + 0.25 * a[1])
    torch.testing.assert_close(target, a - eps)
    assert t is tau
    # drawn with the generator: eps first, then tau
    gen = torch.Generator().manual_seed(3)
    x, target, t = _sampler().noise(a, generator=gen)
    gen.manual_seed(3)
    eps = torch.randn(a.shape, generator=gen, dtype=f64)
    tau = torch.rand(4, generator=gen, dtype=f64)
    torch.testing.assert_close(t, tau)
    torch.testing.assert_close(target, a - eps)
    torch.testing.assert_close(x, (1 - tau[:, None, None]) * eps + tau[:, None, None] * a)


def test_time_distributions():
    gen = torch.Generator().manual_seed(0)
    n = 200_000

    def draw(**kw):
        return _sampler(**kw).sample_time(n, generator=gen, dtype=f64)

    u = draw()
    assert 0 <= u.min() and u.max() <= 1 and abs(u.mean().item() - 0.5) < 0.005
    ln = draw(time_distribution="logit_normal", logit_mean=1.0, logit_std=0.5)
    assert 0 < ln.min() and ln.max() < 1
    assert abs(ln.median().item() - 1 / (1 + math.exp(-1.0))) < 0.005  # sigmoid(mean)
    be = draw(time_distribution="beta", beta_alpha=1.5, beta_cutoff=0.999)
    assert 0 <= be.min() and be.max() <= 0.999
    assert abs(be.mean().item() - 0.999 / 2.5) < 0.005  # E[s (1 - u)] = s / (alpha + 1)
    # pi0's density s^-1 Beta((s - tau)/s; 1.5, 1) puts 1 - (1 - 0.5/s)^1.5 below tau = 0.5
    frac = (be < 0.5).double().mean().item()
    assert abs(frac - (1 - (1 - 0.5 / 0.999) ** 1.5)) < 0.005


@pytest.mark.parametrize("integrator", ["euler", "midpoint"])
@pytest.mark.parametrize("steps", [1, 3, 10])
def test_straight_fields_are_integrated_exactly(integrator, steps):
    """A constant field and the constant-target field (a - x)/(1 - tau) of rectified flow."""
    s = _sampler(num_inference_steps=steps, integrator=integrator)
    eps, c = torch.randn(3, 8, 4, dtype=f64), torch.randn(3, 8, 4, dtype=f64)
    out = s.sample(lambda x, tau: c, eps.shape, noise=eps)
    torch.testing.assert_close(out, eps + c, rtol=0, atol=1e-12)
    a = torch.randn(3, 8, 4, dtype=f64)
    taus = []

    def to_target(x, tau):
        taus.append(tau)
        return (a - x) / (1 - tau)[:, None, None]

    out = s.sample(to_target, eps.shape, noise=eps)
    torch.testing.assert_close(out, a, rtol=0, atol=1e-12)
    assert len(taus) == steps * (1 if integrator == "euler" else 2)
    assert max(t.max().item() for t in taus) < 1  # never evaluated at tau = 1


def _error(integrator, steps):
    """dx/dtau = -x cos(tau) from x0: exact x0 exp(-sin 1)."""
    s = _sampler(num_inference_steps=steps, integrator=integrator)
    x0 = torch.linspace(-2, 2, 5, dtype=f64)[:, None]
    out = s.sample(lambda x, tau: -x * torch.cos(tau)[:, None], x0.shape, noise=x0)
    return (out - x0 * math.exp(-math.sin(1.0))).abs().max().item()


def test_integrator_orders():
    euler = _error("euler", 10) / _error("euler", 20)
    midpoint = _error("midpoint", 10) / _error("midpoint", 20)
    assert 1.8 < euler < 2.2, euler  # first order
    assert 3.6 < midpoint < 4.4, midpoint  # second order
    assert _error("midpoint", 10) < 0.1 * _error("euler", 10)


def test_determinism_with_generator():
    s = _sampler(num_inference_steps=4)
    w = torch.randn(6, 6)

    def vel(x, tau):
        return torch.tanh(x @ w) * (1 + tau[:, None, None])

    run = [s.sample(vel, (2, 5, 6), generator=torch.Generator().manual_seed(k)) for k in (7, 7, 8)]
    torch.testing.assert_close(run[0], run[1], rtol=0, atol=0)
    assert not torch.allclose(run[0], run[2])
    # the same noise passed in (as a policy that draws it in the gripper's frame does)
    noise = torch.randn((2, 5, 6), generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(s.sample(vel, (2, 5, 6), noise=noise), run[0], rtol=0, atol=0)


def test_bad_input():
    with pytest.raises(ValueError, match="num_inference_steps=0"):
        FlowConfig(num_inference_steps=0)
    with pytest.raises(ValueError, match="integrator"):
        FlowConfig(integrator="rk4")
    with pytest.raises(ValueError, match="time_distribution"):
        FlowConfig(time_distribution="cosine")
    with pytest.raises(ValueError, match="beta_cutoff"):
        FlowConfig(beta_cutoff=1.5)
    s = _sampler()
    with pytest.raises(ValueError, match="noise shape"):
        s.sample(lambda x, t: x, (2, 3), noise=torch.randn(2, 4))
    with pytest.raises(ValueError, match="eps shape"):
        s.noise(torch.randn(2, 3), eps=torch.randn(2, 4))
    with pytest.raises(ValueError, match=r"tau must be \(2,\)"):
        s.noise(torch.randn(2, 3), tau=torch.rand(3))
