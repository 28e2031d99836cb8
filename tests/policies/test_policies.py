"""Every registered policy: builds, trains, overfits, saves/loads, and refuses bad input.

Parametrized over ``policy_names()``, so a new family is tested as soon as it registers
(its config's ``tiny()`` sets the test sizes).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from _policy_helpers import batch_for, tiny_policy, tiny_store

from equimanip.data import ReplayStore
from equimanip.policies import (
    ChunkedController,
    config_class,
    load_policy,
    load_policy_weights,
    make_policy,
    policy_class,
    policy_names,
    save_policy,
)
from equimanip.policies import _checkpoint as checkpoint_mod

NAMES = policy_names()
CHUNK = [n for n in NAMES if policy_class(n).dataset_kind == "sequence"]


@pytest.fixture(scope="module")
def store():
    return tiny_store()


def test_builtin_baselines_registered():
    assert {"dp", "dp3"} <= set(NAMES)


def test_each_baseline_keeps_its_papers_window():
    # (n_obs_steps, horizon, n_action_steps): Diffusion Policy 2/16/8, DP3's released config 2/4/3
    windows = {
        n: (c.n_obs_steps, c.horizon, c.n_action_steps)
        for n in ("dp", "dp3")
        for c in [config_class(n).cpu()]
    }
    assert windows == {"dp": (2, 16, 8), "dp3": (2, 4, 3)}


@pytest.mark.parametrize("name", NAMES)
def test_builds_and_takes_a_training_step(name, store):
    policy = tiny_policy(name, store)
    batch = batch_for(policy, store)
    before = copy.deepcopy(policy.state_dict())
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    loss, metrics = policy.compute_loss(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    # metrics stay tensors (a float() would sync each step and split a compiled graph)
    assert all(v.ndim == 0 and not v.requires_grad for v in metrics.values())
    loss.backward()
    opt.step()
    changed = [
        k
        for k, v in policy.state_dict().items()
        if v.is_floating_point() and not torch.equal(v, before[k])
    ]
    assert changed, "no parameter changed after one optimizer step"
    # normalizer statistics are buffers, never trained
    for k, v in policy.normalizer.state_dict().items():
        torch.testing.assert_close(v, before[f"normalizer.{k}"], rtol=0, atol=0)


@pytest.mark.parametrize("name", NAMES)
def test_overfits_a_single_batch(name, store):
    policy = tiny_policy(name, store)
    batch = batch_for(policy, store)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)

    def loss_fixed_noise():
        torch.manual_seed(7)  # the same noise and timesteps at every step: pure regression
        return policy.compute_loss(batch)[0]

    with torch.no_grad():
        first = float(loss_fixed_noise())
    for _ in range(100):
        loss = loss_fixed_noise()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        last = float(loss_fixed_noise())
    assert last < 0.2 * first, f"{name}: loss {first:.4f} -> {last:.4f} after 100 steps"


@pytest.mark.parametrize("name", CHUNK)
def test_predict_action_shape_and_determinism(name, store):
    policy = tiny_policy(name, store).eval()
    batch = batch_for(policy, store, b=3)
    c = policy.config
    a1 = policy.predict_action(batch, generator=torch.Generator().manual_seed(1))
    a2 = policy.predict_action(
        {k[4:]: v for k, v in batch.items() if k.startswith("obs/")},
        generator=torch.Generator().manual_seed(1),
    )
    assert a1.shape == (3, c.horizon, c.action_dim) and torch.isfinite(a1).all()
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)


@pytest.mark.parametrize("name", CHUNK)
def test_save_load_gives_identical_actions(name, store, tmp_path):
    policy = tiny_policy(name, store)
    batch = batch_for(policy, store, b=2)
    loss, _ = policy.compute_loss(batch)  # move weights off their init
    loss.backward()
    torch.optim.SGD(policy.parameters(), lr=1e-2).step()
    policy.eval()
    save_policy(policy, tmp_path / "ckpt", extra={"step": 1})
    loaded = load_policy(tmp_path / "ckpt", name=name)
    assert type(loaded) is type(policy) and loaded.config == policy.config
    a = policy.predict_action(batch, generator=torch.Generator().manual_seed(3))
    b = loaded.predict_action(batch, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_checkpoint_from_another_policy(store, tmp_path):
    dp = tiny_policy("dp", store)
    save_policy(dp, tmp_path / "dp_ckpt")
    with pytest.raises(ValueError, match=r"holds policy 'dp'.*'dp3'"):
        load_policy(tmp_path / "dp_ckpt", name="dp3")
    with pytest.raises(ValueError, match=r"holds policy 'dp', but this policy is 'dp3'"):
        load_policy_weights(tiny_policy("dp3", store), tmp_path / "dp_ckpt")
    with pytest.raises(ValueError, match="no config.json"):
        load_policy(tmp_path / "nowhere")


def test_interrupted_save_keeps_previous_checkpoint(store, tmp_path, monkeypatch):
    policy = tiny_policy("dp3", store)
    save_policy(policy, tmp_path / "ckpt")
    ref = {k: v.clone() for k, v in policy.state_dict().items()}
    for p in policy.parameters():
        p.data.add_(1.0)

    def crash(*args, **kwargs):
        raise KeyboardInterrupt("simulated interruption while writing weights")

    monkeypatch.setattr(checkpoint_mod, "save_file", crash)
    with pytest.raises(KeyboardInterrupt):
        save_policy(policy, tmp_path / "ckpt")
    monkeypatch.undo()
    loaded = load_policy(tmp_path / "ckpt")
    for k, v in loaded.state_dict().items():
        torch.testing.assert_close(v, ref[k], rtol=0, atol=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]


@pytest.mark.parametrize("name", NAMES)
def test_nan_in_batch_names_the_key(name, store):
    policy = tiny_policy(name, store)
    batch = batch_for(policy, store)
    key = next(k for k in batch if k.startswith("obs/"))
    bad = dict(batch)
    bad[key] = batch[key].clone()
    bad[key].view(-1)[5] = float("nan")
    with pytest.raises(ValueError, match=f"NaN in batch key '{key[4:]}'"):
        policy.compute_loss(bad)
    bad = dict(batch)
    bad["action"] = batch["action"].clone()
    bad["action"][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN in batch key 'action'"):
        policy.compute_loss(bad)


@pytest.mark.parametrize("name", NAMES)
def test_inputs_checked_at_the_door(name, store):
    """float64 batches train and predict (a simulator's dtype; dp3 failed inside a matmul);
    a wrong width, inf or an integer dtype is named by key before any layer runs."""
    policy = tiny_policy(name, store)
    batch = batch_for(policy, store)
    f64 = {k: v.double() if v.is_floating_point() else v for k, v in batch.items()}
    loss, _ = policy.compute_loss(f64)
    assert torch.isfinite(loss)
    obs = {k: v for k, v in f64.items() if k.startswith("obs/")}
    action = policy.predict_action(obs, torch.Generator().manual_seed(0))
    assert torch.isfinite(action).all() and action.shape[-1] == 10
    for key, width in (("obs/agent_pos", 12), ("action", 7)):
        bad = {**batch, key: batch[key][..., :width]}
        with pytest.raises(ValueError, match=key.removeprefix("obs/")):
            policy.compute_loss(bad)
    pc = batch.get("obs/point_cloud")
    if pc is not None:
        bad = pc.clone()
        bad.view(-1)[3] = float("inf")
        with pytest.raises(ValueError, match="inf in batch key 'point_cloud'"):
            policy.compute_loss({**batch, "obs/point_cloud": bad})
    with pytest.raises(ValueError, match="agent_pos"):
        policy.compute_loss({**batch, "obs/agent_pos": batch["obs/agent_pos"].long()})


@pytest.mark.parametrize("name", NAMES)
def test_missing_key_and_missing_statistics(name, store):
    policy = make_policy(config_class(name).tiny())
    batch = batch_for(policy, store)
    with pytest.raises(ValueError, match="statistic for key .* is missing"):
        policy.compute_loss(batch)
    needed = policy.config.obs_keys[0]
    eps = [{k: v for k, v in store.episode(i).items() if k != needed} for i in range(2)]
    lacking = ReplayStore.from_episodes(eps)
    with pytest.raises(ValueError, match=f"'{needed}'"):
        policy.fit_normalizer(lacking)
    with pytest.raises(ValueError, match=f"no key '{needed}' \\(needed by policy '{name}'\\)"):
        policy.make_dataset(lacking)
    policy.fit_normalizer(store)
    with pytest.raises(ValueError, match=f"needs observation key '{needed}'"):
        policy.compute_loss({k: v for k, v in batch.items() if k != f"obs/{needed}"})


@pytest.mark.parametrize("name", CHUNK)
def test_chunked_controller(name, store):
    policy = tiny_policy(name, store)
    c = policy.config
    ctrl = ChunkedController(policy, generator=torch.Generator().manual_seed(0))
    ctrl.reset()
    ep = store.episode(0)
    actions = [ctrl.act({k: v[t] for k, v in ep.items()}) for t in range(c.n_action_steps + 1)]
    assert all(a.shape == (c.action_dim,) and a.dtype == np.float32 for a in actions)
    assert ctrl.n_predictions == 2  # one chunk of n_action_steps, then a new one
    # the first chunk equals predict_action on the padded history (first frame repeated)
    obs0 = {k: torch.from_numpy(ep[k][[0] * c.n_obs_steps])[None] for k in c.obs_keys}
    chunk = policy.predict_action(obs0, generator=torch.Generator().manual_seed(0))
    s = c.action_start
    np.testing.assert_allclose(
        np.stack(actions[: c.n_action_steps]),
        chunk[0, s : s + c.n_action_steps].numpy(),
        rtol=0,
        atol=1e-6,
    )
    with pytest.raises(ValueError, match=f"lacks key '{c.obs_keys[0]}'"):
        ctrl.act({})


@pytest.mark.parametrize("name", NAMES)
def test_loss_traces_without_graph_breaks(name, store):
    """``--compile`` traces the loss as one graph: the data checks skip while tracing (the
    trainer runs them eagerly) and no metric is turned into a float inside it."""
    policy = tiny_policy(name, store)
    batch = batch_for(policy, store)
    torch._dynamo.reset()
    explained = torch._dynamo.explain(policy.compute_loss)(batch)
    reasons = [r.reason.splitlines()[0] for r in explained.break_reasons]
    assert (explained.graph_count, reasons) == (1, [])


def test_dp_observes_the_wrist_camera():
    """Diffusion Policy's standard input: the wrist image through the GroupNorm ResNet-18."""
    from equimanip.data import make_synthetic_store

    store = make_synthetic_store(
        None, n_episodes=2, episode_len=20, n_points=16, wrist_rgb=(84, 84)
    )
    torch.manual_seed(0)
    policy = make_policy(config_class("dp").tiny(obs_keys=("agent_pos", "wrist_rgb")))
    policy.fit_normalizer(store)
    batch = batch_for(policy, store, b=2)
    assert batch["obs/wrist_rgb"].dtype == torch.uint8
    loss, _ = policy.compute_loss(batch)
    loss.backward()
    trunk = policy.encoder.encoders["wrist_rgb"].trunk
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in trunk.parameters())
    policy.eval()
    obs = {k: v for k, v in batch.items() if k.startswith("obs/")}
    a = policy.predict_action(obs, torch.Generator().manual_seed(0))
    other = {**obs, "obs/wrist_rgb": 255 - obs["obs/wrist_rgb"]}
    b = policy.predict_action(other, torch.Generator().manual_seed(0))
    assert not torch.allclose(a, b), "the image does not reach the action"
    with pytest.raises(ValueError, match="'wrist_rgb' must have shape"):
        policy.predict_action({**obs, "obs/wrist_rgb": obs["obs/wrist_rgb"][..., :40, :40, :]})
    with pytest.raises(ValueError, match="needs observation key 'wrist_rgb'"):
        policy.predict_action({"obs/agent_pos": obs["obs/agent_pos"]})
