"""DDA3D, the non-equivariant keyframe baseline: shapes, translation equivariance of its
relative attention (and no rotation equivariance), bad input named, save/load, learning."""

from __future__ import annotations

import pytest
import torch
from test_equact import _store as equact_store

from equimanip.geometry import Sim3
from equimanip.policies import KeyframeController, load_policy, make_policy, save_policy
from equimanip.policies.dda3d import DDA3DConfig, RotaryCode3D
from equimanip.policies.dda3d.attention import rotate_pairs
from equimanip.policies.equivariance import transform_obs
from equimanip.testing import random_group_elements
from equimanip.testing._types import Action

KEYS = ("point_cloud", "agent_pos", "point_rgb")
# the synthetic keyframe store EquAct's tests use: colours as point_rgb, two instructions
_store = equact_store


def _tiny(**kw) -> DDA3DConfig:
    return DDA3DConfig(**{**DDA3DConfig.presets["tiny"], "obs_keys": KEYS, **kw})


@pytest.fixture(scope="module")
def store():
    return _store()


@pytest.fixture(scope="module")
def policy(store):
    torch.manual_seed(0)
    p = make_policy(_tiny())
    p.fit_normalizer(p.make_dataset(store))
    with torch.no_grad():  # off adaLN's zero init, so the flow time acts
        for name, w in p.named_parameters():
            if "modulation" in name:
                w.normal_(std=0.2)
    return p.eval()


def _obs(policy, store, dtype=torch.float64):
    ds = policy.make_dataset(store)
    batch = ds.get_batch(list(range(len(ds))))
    batch = {k: v.to(dtype) if v.is_floating_point() else v for k, v in batch.items()}
    return {k: v for k, v in batch.items() if k.startswith("obs/")}, batch


def test_shapes_dtypes_and_the_registry(policy, store):
    obs, _ = _obs(policy, store)
    out = policy.predict_action(obs, torch.Generator().manual_seed(0))
    assert out.shape == (len(obs["obs/point_cloud"]), 1, 10) and out.dtype == torch.float64
    obs32 = {k: v.float() if v.is_floating_point() else v for k, v in obs.items()}
    assert policy.predict_action(obs32).dtype == torch.float32
    assert set(out[:, 0, 9].tolist()) <= {-1.0, 1.0}
    r = out[:, 0, 3:9].reshape(-1, 2, 3)  # orthonormal 6-D
    torch.testing.assert_close(
        r @ r.transpose(1, 2), torch.eye(2, dtype=r.dtype).expand_as(r @ r.transpose(1, 2))
    )
    assert type(policy).equivariance_group is None and policy.dataset_kind == "keyframe"


def test_rotary_scores_depend_on_differences_only():
    code = RotaryCode3D(12, 0.01, 2.0)
    gen = torch.Generator().manual_seed(0)
    q, k = torch.randn(2, 1, 5, 12, generator=gen, dtype=torch.float64).unbind(0)
    p = torch.randn(1, 5, 3, generator=gen, dtype=torch.float64)
    t = torch.tensor([3.0, -2.0, 7.0], dtype=torch.float64)

    def scores(pos):
        c = code(pos, torch.float64)
        return rotate_pairs(q[None], c) @ rotate_pairs(k[None], c).transpose(-1, -2)

    torch.testing.assert_close(scores(p + t), scores(p), rtol=0, atol=1e-9)
    # ...and not on absolute positions only: a rotation of the positions changes them
    (g,) = random_group_elements("so3", 1, seed=1)
    assert (scores(p @ g.rotation.T) - scores(p)).abs().max() > 1e-2


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-9), (torch.float32, 1e-5)])
def test_translation_moves_the_keyframe_and_rotation_does_not(policy, store, dtype, tol):
    """g·obs -> g·keyframe for translations g (the same noise), to ``tol`` relative to the
    keyframe; for a rotation the same check fails: the network reads world axes."""
    obs, _ = _obs(policy, store, dtype)
    p = policy.to(dtype)
    try:
        base = p.predict_action(obs, torch.Generator().manual_seed(3)).to(torch.float64)
        for i in range(3):
            t = torch.randn(3, generator=torch.Generator().manual_seed(10 + i), dtype=torch.float64)
            g = Sim3.create(translation=t)
            moved = p.predict_action(transform_obs(g, obs), torch.Generator().manual_seed(3))
            want = Action().apply(g, base)
            err = (moved.to(torch.float64) - want).abs().max() / want.abs().max()
            assert float(err) < tol, (i, float(err))
        (r,) = random_group_elements("se3", 1, seed=5)
        turned = p.predict_action(transform_obs(r, obs), torch.Generator().manual_seed(3))
        err = (turned.to(torch.float64) - Action().apply(r, base)).abs().max()
        assert float(err) > 1e-2
    finally:
        policy.to(torch.float32)


def _no_network(policy, monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("the network ran before the input was checked")

    monkeypatch.setattr(policy.context[0], "forward", boom)


def test_bad_input_is_named_before_the_network_runs(policy, store, monkeypatch):
    obs, batch = _obs(policy, store)
    _no_network(policy, monkeypatch)
    cases = {
        "point_rgb": {k: v for k, v in obs.items() if k != "obs/point_rgb"},
        "NaN": {**obs, "obs/point_cloud": obs["obs/point_cloud"].clone().fill_(float("nan"))},
        "agent_pos": {**obs, "obs/agent_pos": obs["obs/agent_pos"][..., :9]},
        "n=8 points": {**obs, "obs/point_cloud": obs["obs/point_cloud"][:, :, :8],
                       "obs/point_rgb": obs["obs/point_rgb"][:, :, :8]},
        "instruction": {k: v for k, v in obs.items() if k != "obs/instruction_id"},
    }  # fmt: skip
    for needle, bad in cases.items():
        with pytest.raises(ValueError, match=needle):
            policy.predict_action(bad)
    with pytest.raises(ValueError, match=r"batch\['action'\]"):
        policy.compute_loss({**batch, "action": batch["action"][..., :9]})
    unfitted = make_policy(_tiny())
    with pytest.raises(ValueError, match="statistic for key .* is missing"):
        unfitted.predict_action(
            {k: v.float() if v.is_floating_point() else v for k, v in obs.items()}
        )


def test_config_refuses_bad_fields_by_name():
    for kw, needle in [
        (dict(dim=20, heads=2), "multiple of 6"),
        (dict(obs_keys=("point_cloud", "agent_pos", "gravity")), "gravity"),
        (dict(pos_scale=-1.0), "pos_scale"),
        (dict(input_points=16), "input_points"),
        (dict(horizon=2), "horizon"),
    ]:
        with pytest.raises(ValueError, match=needle):
            _tiny(**kw)


def test_save_load_round_trip_and_the_controller(policy, store, tmp_path):
    obs, _ = _obs(policy, store, torch.float32)
    save_policy(policy, tmp_path / "ckpt")
    loaded = load_policy(tmp_path / "ckpt", name="dda3d")
    assert loaded.config == policy.config
    for a, b in [(loaded, policy)]:
        torch.testing.assert_close(
            a.predict_action(obs, torch.Generator().manual_seed(1)),
            b.predict_action(obs, torch.Generator().manual_seed(1)),
        )
    ctrl = policy.make_controller(seed=0)
    assert isinstance(ctrl, KeyframeController) and ctrl.max_keyframes == 12
    ep = store.episode(1)
    action = ctrl.act({**{k: ep[k][0] for k in KEYS}, "instruction": store.instructions[1]})
    assert action.shape == (10,) and ctrl.n_predictions == 1


def test_a_tiny_run_learns_one_batch():
    """Memorise one batch: the loss falls below a third of its start, every parameter gets a
    gradient, and the sampled keyframes land near their targets with the right finger."""
    store = _store(n_episodes=2, n_points=32)
    torch.manual_seed(0)
    p = make_policy(_tiny(random_input_points=False, dim=48))
    ds = p.make_dataset(store)
    p.fit_normalizer(ds)
    batch = ds.get_batch(list(range(len(ds))))
    opt = torch.optim.AdamW(p.parameters(), lr=1e-3)
    losses = []
    for step in range(300):
        loss, _ = p.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        if step == 0:
            missing = [n for n, w in p.named_parameters() if w.grad is None]
            assert not missing, f"no gradient reaches {missing}"
        opt.step()
        losses.append(float(loss.detach()))
    first, last = sum(losses[:10]) / 10, sum(losses[-20:]) / 20
    assert last < first / 3, (first, last)
    obs = {k: v for k, v in batch.items() if k.startswith("obs/")}
    pred = p.eval().predict_action(obs, torch.Generator().manual_seed(0))[:, 0]
    target = batch["action"][:, 0]
    torch.testing.assert_close(pred[:, 9], target[:, 9])
    err = (pred[:, :3] - target[:, :3]).norm(dim=-1)
    spread = (target[:, :3] - obs["obs/agent_pos"][:, 0, :3]).norm(dim=-1)
    assert float(err.mean()) < 0.3 * float(spread.mean()), (err, spread)  # 0.15 measured
