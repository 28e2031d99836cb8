"""EquiBot: SIM(3) equivariance of the encoder, the denoiser and the whole sampler; bad input."""

import pytest
import torch
from _policy_helpers import random_world_batch

from equimanip.policies import load_policy, make_policy, save_policy
from equimanip.policies.components.canon import canonicalize, decanonicalize
from equimanip.policies.equibot import (
    ACTION_COMPONENTS,
    AGENT_POS_COMPONENTS,
    EquiBotConfig,
    SIM3Encoder,
    VecConditionalUnet1d,
)
from equimanip.testing import (
    Action,
    AgentPos,
    Custom,
    Direction,
    Invariant,
    Point,
    PointCloud,
    VectorFeature,
    assert_equivariant,
)

B, T, N, H = 2, 2, 24, 8
SIM3 = dict(group="sim3", scale_range=(0.25, 4.0), translation_range=2.0, n_elements=8)


def _tiny(**kw) -> EquiBotConfig:
    return EquiBotConfig.tiny(horizon=H, **kw)


def _batch(b=B, seed=0, dtype=torch.float64):
    return random_world_batch(b, T, N, H, seed, dtype)[0]


def _fitted(cfg=None, seed=0):
    torch.manual_seed(seed)
    pol = make_policy(cfg or _tiny())
    data = _batch(b=4, seed=99)
    pol.fit_normalizer(
        {
            "point_cloud": data["obs/point_cloud"].flatten(0, 1),
            "agent_pos": data["obs/agent_pos"].flatten(0, 1),
            "action": data["action"][:, :T].flatten(0, 1),
        }
    )
    return pol.double().eval()


def _rot_vectors_of(n_vec):
    """A canonical flat (b, h, 3 n_vec + k): vectors rotate with R only (no t, no s)."""

    def apply(g, x):
        v = x[..., : 3 * n_vec].unflatten(-1, (n_vec, 3))
        v = torch.einsum("ij,...kj->...ki", g.rotation.to(x.dtype), v)
        return torch.cat([v.flatten(-2), x[..., 3 * n_vec :]], dim=-1)

    return Custom(apply)


# ------------------------------------------------------------------ encoder
@pytest.mark.parametrize("pooling,keypoints", [("mean", 0), ("max", 0), ("mean", 3)])
def test_encoder_centroid_scale_latents_transform(pooling, keypoints):
    torch.manual_seed(0)
    enc = SIM3Encoder(
        hidden=8, latent=4, layers=2, k=8, pooling=pooling, keypoints=keypoints
    ).double()
    if keypoints:  # sharpen the softmax: at init every keypoint is ~ the centroid (~ 0)
        with torch.no_grad():
            enc.keypoint_logits[-1].weight.mul_(30.0)
    pc = _batch()["obs/point_cloud"][:, -1]  # (b, n, 3)
    enc.fit_reference(pc)

    def f(points):
        out = enc.to(points.dtype)(points)
        return out.centroid, out.scale, out.equivariant, out.invariant

    scaled = Custom(lambda g, x: g.scale.to(x.dtype) * x)
    assert_equivariant(
        f, (pc,), PointCloud(), (Point(), scaled, VectorFeature(), Invariant()), **SIM3
    )


def test_se3_encoder_fixed_scale_is_se3_but_not_sim3_equivariant():
    torch.manual_seed(0)
    enc = SIM3Encoder(hidden=8, latent=4, layers=2, k=8, group="se3").double()
    pc = _batch()["obs/point_cloud"][:, -1]
    enc.fit_reference(pc)

    def f(points):
        out = enc.to(points.dtype)(points)
        return out.centroid, out.scale, out.equivariant

    outs = (Point(), Invariant(), VectorFeature())
    assert_equivariant(f, (pc,), PointCloud(), outs, group="se3", n_elements=8)
    torch.testing.assert_close(f(pc)[1], torch.ones(B, dtype=torch.float64))
    with pytest.raises(AssertionError, match="not equivariant"):
        assert_equivariant(f, (pc,), PointCloud(), outs, **{**SIM3, "n_elements": 2})


def test_encoder_context_moves_with_the_scene_and_is_checked():
    """The gripper position (a point) and directions (gripper axes, gravity) seen by the encoder
    move with g; the latents stay SIM(3)-equivariant, and they do depend on the context."""
    torch.manual_seed(0)
    enc = SIM3Encoder(hidden=8, latent=4, layers=2, k=8, keypoints=2, context=3).double()
    with torch.no_grad():
        enc.keypoint_logits[-1].weight.mul_(30.0)
    data = _batch()
    pc, agent = data["obs/point_cloud"][:, -1], data["obs/agent_pos"][:, -1]
    enc.fit_reference(pc)
    grip = agent[:, None, :3]  # (b, 1, 3)
    axes = agent[:, 3:12].unflatten(-1, (3, 3)).transpose(-1, -2)[:, :2]  # (b, 2, 3) R[:, 0..1]

    def f(points, positions, directions):
        out = enc.to(points.dtype)(points, positions, directions)
        return out.centroid, out.equivariant, out.invariant

    ins = (PointCloud(), PointCloud(), Direction())
    assert_equivariant(f, (pc, grip, axes), ins, (Point(), VectorFeature(), Invariant()), **SIM3)
    enc.double()  # f ran it in float32 last
    moved = enc(pc, grip + 0.3, axes).equivariant
    assert not torch.allclose(moved, enc(pc, grip, axes).equivariant), "context is ignored"
    with pytest.raises(ValueError, match="context=3"):
        enc(pc)
    with pytest.raises(ValueError, match="context=3"):
        enc(pc, grip, axes[:, :1])


def test_encoder_point_features_are_invariant_inputs_and_checked():
    """Per-point colours (invariant scalars) gate the points' features and feed the keypoints'
    logits: the latents stay SIM(3)-equivariant, and they do depend on the colours."""
    torch.manual_seed(0)
    enc = SIM3Encoder(hidden=8, latent=4, layers=2, k=8, keypoints=2, point_features=3).double()
    with torch.no_grad():  # the gate starts as the identity: give it something to do
        enc.feature_gate.weight.normal_(0.0, 2.0)
        enc.keypoint_logits[-1].weight.mul_(30.0)
    pc = _batch()["obs/point_cloud"][:, -1]
    rgb = torch.rand(B, N, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    enc.fit_reference(pc)

    def f(points, colours):
        out = enc.to(points.dtype)(points, features=colours)
        return out.centroid, out.equivariant, out.invariant

    outs = (Point(), VectorFeature(), Invariant())
    assert_equivariant(f, (pc, rgb), (PointCloud(), Invariant()), outs, **SIM3)
    enc.double()
    recoloured = enc(pc, features=rgb.flip(1)).equivariant
    assert not torch.allclose(recoloured, enc(pc, features=rgb).equivariant), "colours ignored"
    with pytest.raises(ValueError, match="point_features=3"):
        enc(pc)
    with pytest.raises(ValueError, match="point_features=3"):
        enc(pc, features=rgb[:, :, :2])
    bad = rgb.clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        enc(pc, features=bad)


def test_encoder_keypoints_are_weighted_means_of_the_canonical_points():
    torch.manual_seed(0)
    enc = SIM3Encoder(hidden=8, latent=4, layers=1, k=8, keypoints=3).double()
    pc = _batch()["obs/point_cloud"][:, -1]  # (b, n, 3)
    enc.fit_reference(pc)
    c = pc.mean(dim=1, keepdim=True)
    canon = (pc - c) / (pc - c).norm(dim=-1).mean(dim=1)[:, None, None]  # unit spread
    kp = enc(pc).equivariant[:, enc.latent :]  # (b, 3, 3)
    assert kp.shape == (B, 3, 3)
    lo, hi = canon.amin(dim=1, keepdim=True), canon.amax(dim=1, keepdim=True)
    assert bool(((kp >= lo - 1e-12) & (kp <= hi + 1e-12)).all()), "a keypoint left the cloud"
    with torch.no_grad():  # equal logits -> every keypoint is the centroid, 0 in canonical axes
        enc.keypoint_logits[-1].weight.zero_()
    torch.testing.assert_close(enc(pc).equivariant[:, enc.latent :], torch.zeros_like(kp))
    with pytest.raises(ValueError, match="keypoints"):
        SIM3Encoder(keypoints=-1)


def test_encoder_scale_is_relative_to_reference():
    enc = SIM3Encoder(hidden=4, latent=2, layers=1, k=4).double()
    pc = _batch()["obs/point_cloud"][:, -1]
    ref = enc.fit_reference(pc)
    spread = (pc - pc.mean(1, keepdim=True)).norm(dim=-1).mean(1)
    torch.testing.assert_close(enc(pc).scale, spread / ref)
    torch.testing.assert_close(enc(3.0 * pc).scale, 3.0 * spread / ref)
    assert "ref_size" in enc.state_dict()


# ------------------------------------------------------------------ canonicalisation table
def test_canonicalize_round_trip_and_table():
    data = _batch()
    c, s = torch.randn(B, 3, dtype=torch.float64), torch.rand(B, dtype=torch.float64) + 0.5
    for x, table in (
        (data["action"], ACTION_COMPONENTS),
        (data["obs/agent_pos"], AGENT_POS_COMPONENTS),
    ):
        vec, sca = canonicalize(x, table, c, s)
        y = decanonicalize(vec, sca, table, x.shape[-1], c, s)
        named = sorted(i for comp in table for i in comp.index)
        torch.testing.assert_close(y[..., named], x[..., named])
    kinds = {comp.name: comp.kind for comp in AGENT_POS_COMPONENTS + ACTION_COMPONENTS}
    assert kinds["gripper_position"] == "position" and kinds["finger_opening"] == "scalar"
    assert kinds["target_axis_x"] == "direction"


# ------------------------------------------------------------------ U-Net and denoiser
def test_vector_unet_so3():
    torch.manual_seed(0)
    net = VecConditionalUnet1d(
        vec_in=3,
        scalar_in=1,
        cond_dim=6,
        cond_vec=5,
        widths=(8, 16),
        scalar_widths=(8, 8),
        kernel=3,
    )
    g = torch.Generator().manual_seed(1)
    v = torch.randn(B, 3, 3, H, generator=g, dtype=torch.float64)
    s = torch.randn(B, 1, H, generator=g, dtype=torch.float64)
    cond = torch.randn(B, 6, generator=g, dtype=torch.float64)
    cv = torch.randn(B, 5, 3, generator=g, dtype=torch.float64)
    temporal = Custom(lambda g, x: torch.einsum("ij,bcjt->bcit", g.rotation.to(x.dtype), x))
    assert_equivariant(
        net,
        (v, s, cond, cv),
        (temporal, Invariant(), Invariant(), VectorFeature()),
        (temporal, Invariant()),
        group="so3",
        n_elements=8,
    )


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"encode_all_frames": False, "input_points": 12, "encoder_pooling": "max"},
        {"encoder_keypoints": 3},
        {"encoder_context": True, "encoder_keypoints": 2, "encoder_pooling": "max"},
        {"encoder_context": True, "obs_keys": ("point_cloud", "agent_pos")},
    ],
)
def test_denoiser_sim3_float64(options):
    """Noise prediction given world observations and a noisy canonical action: the canonical
    action rotates with R only, the observations move by the whole g (scale in [0.25, 4])."""
    pol = _fitted(_tiny(**options))
    data = _batch()
    x = torch.randn(B, H, 10, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    steps = torch.tensor([3, 71])

    def eps(pc, agent, gravity, x):
        obs = {"point_cloud": pc, "agent_pos": agent, "gravity": gravity}
        return pol.predict_noise(obs, x, steps)

    assert_equivariant(
        eps,
        (data["obs/point_cloud"], data["obs/agent_pos"], data["obs/gravity"], x),
        (PointCloud(), AgentPos(), Direction(), _rot_vectors_of(3)),
        _rot_vectors_of(3),
        dtypes=(torch.float64,),
        tol=1e-9,
        **SIM3,
    )


@pytest.mark.parametrize(
    "kind,steps,options",
    [
        ("ddim", 8, {}),
        ("ddpm", 100, {}),
        ("ddim", 8, {"encoder_context": True, "encoder_keypoints": 3}),  # the cpu preset's
    ],
)
def test_predict_action_same_seed_is_sim3_equivariant_float32(kind, steps, options):
    from equimanip.policies.components import SchedulerConfig

    sched = SchedulerConfig(kind=kind, num_train_timesteps=100, num_inference_steps=steps)
    pol = _fitted(_tiny(scheduler=sched, **options)).float()
    data = _batch(dtype=torch.float32)

    def act(pc, agent, gravity):
        gen = torch.Generator().manual_seed(7)  # the same noise seed for obs and g·obs
        obs = {"obs/point_cloud": pc, "obs/agent_pos": agent, "obs/gravity": gravity}
        return pol.predict_action(obs, gen)

    n = 4 if kind == "ddim" else 2
    assert_equivariant(
        act,
        (data["obs/point_cloud"], data["obs/agent_pos"], data["obs/gravity"]),
        (PointCloud(), AgentPos(), Direction()),
        Action(),
        dtypes=(torch.float32,),
        tol=1e-5,
        **{**SIM3, "n_elements": n},
    )


RGB_KEYS = ("point_cloud", "agent_pos", "gravity", "point_rgb")


def _rgb_of(pc):
    """Colours (b, t, n, 3) in [0, 1] for a (b, t, n, 3) cloud: fixed per point, like a scene's."""
    return torch.rand(pc.shape, generator=torch.Generator().manual_seed(5), dtype=pc.dtype)


def test_predict_action_with_point_colours_is_sim3_equivariant_float32():
    """The cpu preset's options plus per-point colours: colours are invariant inputs, the
    sampled chunk still maps g·obs -> g·action with the same noise seed."""
    pol = _fitted(_tiny(obs_keys=RGB_KEYS, encoder_context=True, encoder_keypoints=3))
    with torch.no_grad():
        pol.encoder.feature_gate.weight.normal_(0.0, 2.0)
    pol = pol.float()
    data = _batch(dtype=torch.float32)
    rgb = _rgb_of(data["obs/point_cloud"])

    def act(pc, agent, gravity, colours):
        gen = torch.Generator().manual_seed(7)
        obs = {"obs/point_cloud": pc, "obs/agent_pos": agent, "obs/gravity": gravity}
        return pol.predict_action({**obs, "obs/point_rgb": colours}, gen)

    args = (data["obs/point_cloud"], data["obs/agent_pos"], data["obs/gravity"], rgb)
    ins = (PointCloud(), AgentPos(), Direction(), Invariant())
    assert_equivariant(
        act, args, ins, Action(), dtypes=(torch.float32,), tol=1e-5, **{**SIM3, "n_elements": 4}
    )
    gen = torch.Generator().manual_seed(7)
    other = pol.predict_action({**_obs(), "obs/point_rgb": rgb.flip(2)}, gen)
    assert not torch.allclose(other.float(), act(*args)), "the colours are ignored"


def test_noise_in_world_axes_breaks_the_same_seed_check(monkeypatch):
    """Without the gripper frame Q the same seed gives unrotated noise: the check must fail."""
    pol = _fitted().float()
    cond = pol.condition

    def world_axes(obs):
        out = cond(obs)
        out["frame"] = torch.eye(3, dtype=out["frame"].dtype).expand_as(out["frame"])
        return out

    monkeypatch.setattr(pol, "condition", world_axes)
    data = _batch(dtype=torch.float32)

    def act(pc, agent, gravity):
        gen = torch.Generator().manual_seed(7)
        obs = {"obs/point_cloud": pc, "obs/agent_pos": agent, "obs/gravity": gravity}
        return pol.predict_action(obs, gen)

    with pytest.raises(AssertionError, match="not equivariant"):
        assert_equivariant(
            act,
            (data["obs/point_cloud"], data["obs/agent_pos"], data["obs/gravity"]),
            (PointCloud(), AgentPos(), Direction()),
            Action(),
            dtypes=(torch.float32,),
            **{**SIM3, "n_elements": 2},
        )


def test_predict_action_shape_and_seed():
    pol = _fitted().float()
    obs = {k: v.float() for k, v in _batch().items() if k.startswith("obs/")}
    a1 = pol.predict_action(obs, torch.Generator().manual_seed(0))
    a2 = pol.predict_action(obs, torch.Generator().manual_seed(0))
    a3 = pol.predict_action(obs, torch.Generator().manual_seed(1))
    assert a1.shape == (B, H, 10) and a1.dtype == torch.float32
    torch.testing.assert_close(a1, a2)
    assert float((a1 - a3).abs().max()) > 1e-3


# ------------------------------------------------------------------ training
def test_loss_backward_and_single_batch_overfit():
    pol = _fitted().float().train()
    batch = {k: v.float() for k, v in _batch(seed=5).items()}
    opt = torch.optim.Adam(pol.parameters(), lr=3e-3)
    losses = []
    for _ in range(60):
        torch.manual_seed(0)  # the same noise and steps every time: a fixed regression target
        loss, metrics = pol.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(metrics["loss"])
    assert all(p.grad is not None for p in pol.unet.parameters())
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.2 * first, (first, last)


def test_save_load_round_trip(tmp_path):
    pol = _fitted().float()
    save_policy(pol, tmp_path / "ckpt")
    back = load_policy(tmp_path / "ckpt", name="equibot")
    obs = {k: v.float() for k, v in _batch().items() if k.startswith("obs/")}
    torch.testing.assert_close(
        back.predict_action(obs, torch.Generator().manual_seed(0)),
        pol.predict_action(obs, torch.Generator().manual_seed(0)),
    )
    assert float(back.encoder.ref_size) == float(pol.encoder.ref_size)


# ------------------------------------------------------------------ bad input, config
def _obs(**over):
    obs = {k: v for k, v in _batch().items() if k.startswith("obs/")}
    obs.update(over)
    return obs


@pytest.mark.parametrize("options", [{}, {"encoder_context": True, "encoder_keypoints": 2}])
def test_bad_input_raises_before_the_network(monkeypatch, options):
    pol = _fitted(_tiny(**options))
    calls = []
    monkeypatch.setattr(pol.encoder.edge, "forward", lambda x: calls.append(1) or x)
    pc = _batch()["obs/point_cloud"]
    same = pc.clone()
    same[1, 0] = same[1, 0, :1].expand(N, 3)  # an all-identical cloud: scale 0
    with pytest.raises(ValueError, match="degenerate"):
        pol.predict_action(_obs(**{"obs/point_cloud": same}))
    with pytest.raises(ValueError, match="fewer than k"):
        pol.predict_action(_obs(**{"obs/point_cloud": pc[:, :, :5]}))
    nan = pc.clone()
    nan[0, 1, 3, 2] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        pol.predict_action(_obs(**{"obs/point_cloud": nan}))
    agent = _batch()["obs/agent_pos"].clone()
    agent[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="agent_pos"):
        pol.predict_action(_obs(**{"obs/agent_pos": agent}))
    with pytest.raises(ValueError, match="point_cloud"):
        pol.predict_action({"obs/agent_pos": agent})
    down = _batch()["obs/gravity"].clone()
    with pytest.raises(ValueError, match="gravity.*zero"):
        pol.predict_action(_obs(**{"obs/gravity": 0.0 * down}))
    with pytest.raises(ValueError, match="gravity"):
        pol.predict_action(_obs(**{"obs/gravity": down[..., :2]}))
    with pytest.raises(ValueError, match="gravity"):
        pol.predict_action({k: v for k, v in _obs().items() if k != "obs/gravity"})
    assert calls == []


def test_bad_point_colours_raise_before_the_network(monkeypatch):
    pol = _fitted(_tiny(obs_keys=RGB_KEYS))
    calls = []
    monkeypatch.setattr(pol.encoder.edge, "forward", lambda x: calls.append(1) or x)
    rgb = _rgb_of(_batch()["obs/point_cloud"])
    with pytest.raises(ValueError, match="point_rgb.*--point-rgb"):
        pol.predict_action(_obs())
    with pytest.raises(ValueError, match="point_rgb.*must be"):
        pol.predict_action(_obs(**{"obs/point_rgb": rgb[:, :, :5]}))
    nan = rgb.clone()
    nan[1, 0, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN in batch key 'point_rgb'"):
        pol.predict_action(_obs(**{"obs/point_rgb": nan}))
    with pytest.raises(ValueError, match="point_rgb"):
        EquiBotConfig(obs_keys=("point_cloud", "agent_pos", "colour"))
    assert calls == []


def test_gravity_is_observed_and_optional():
    """Gravity enters the network (a changed "down" changes the noise prediction), and a policy
    configured without it needs no gravity key."""
    pol = _fitted()
    obs = {k: v for k, v in _batch().items() if k.startswith("obs/")}
    x = torch.randn(B, H, 10, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    steps = torch.tensor([3, 71])
    flipped = {**obs, "obs/gravity": -obs["obs/gravity"]}
    blind = _fitted(_tiny(obs_keys=("point_cloud", "agent_pos")))
    without = {k: v for k, v in obs.items() if k != "obs/gravity"}
    with torch.no_grad():
        diff = (pol.predict_noise(obs, x, steps) - pol.predict_noise(flipped, x, steps)).abs()
        assert float(diff.max()) > 1e-6
        assert blind.predict_noise(without, x, steps).shape == (B, H, 10)


def test_unfitted_policy_raises():
    pol = make_policy(_tiny())
    with pytest.raises(ValueError, match="ref_size|fit"):
        pol.predict_action({k: v.float() for k, v in _obs().items()})


def test_config_presets_and_invariants():
    paper = EquiBotConfig.preset("paper")
    assert paper.widths == (256, 512, 1024) and paper.scheduler.kind == "ddpm"
    assert paper.scheduler.num_inference_steps == 100 and paper.encoder_hidden == 128
    cpu = EquiBotConfig.preset("cpu")
    assert cpu.scheduler.kind == "ddim" and cpu.scheduler.num_inference_steps == 8
    assert EquiBotConfig.paper() == paper and EquiBotConfig.cpu(horizon=32).horizon == 32
    with pytest.raises(ValueError, match="preset"):
        EquiBotConfig.preset("gpu")
    with pytest.raises(ValueError, match="input_points"):
        EquiBotConfig(input_points=4)
    with pytest.raises(ValueError, match="horizon"):
        EquiBotConfig(horizon=10, widths=(8, 16, 32))
    with pytest.raises(ValueError, match="obs_keys"):
        EquiBotConfig(obs_keys=("agent_pos",))
    with pytest.raises(ValueError, match="wrist_rgb"):
        EquiBotConfig(obs_keys=("point_cloud", "agent_pos", "wrist_rgb"))
    with pytest.raises(ValueError, match="kernel_size"):
        EquiBotConfig(kernel_size=4)
    with pytest.raises(ValueError, match="encoder_pooling"):
        EquiBotConfig(encoder_pooling="sum")
    with pytest.raises(ValueError, match="encoder_keypoints"):
        EquiBotConfig(encoder_keypoints=-2)
    with pytest.raises(ValueError, match="encoder_context"):
        EquiBotConfig(encoder_context=1)
    assert cpu.encoder_context and cpu.encoder_keypoints == 8
    assert not paper.encoder_context and paper.encoder_keypoints == 0  # the paper's encoder
    with pytest.raises(ValueError, match="group"):
        EquiBotConfig(group="so3")


def test_compiled_loss_equals_eager():
    """The trainer's ``compile`` path: the loss captured by dynamo with static shapes (the
    trainer's ``dynamic=False``; ``aot_eager`` runs AOTAutograd's forward and backward graphs
    without inductor's C++ compilation) gives the eager loss and gradients."""
    pol = _fitted().float().train()
    batch = {k: v.float() for k, v in _batch(seed=5).items()}

    def loss_and_grads(fn):
        torch.manual_seed(0)  # the same diffusion noise and steps in both
        pol.zero_grad(set_to_none=True)
        loss, _ = fn(batch)
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in pol.parameters() if p.grad is not None]

    torch._dynamo.reset()
    compiled = torch.compile(pol.compute_loss, backend="aot_eager", dynamic=False)
    loss_c, grads_c = loss_and_grads(compiled)
    loss_e, grads_e = loss_and_grads(pol.compute_loss)
    torch.testing.assert_close(loss_c, loss_e, rtol=1e-5, atol=1e-7)
    assert len(grads_c) == len(grads_e) > 0
    for gc, ge in zip(grads_c, grads_e):
        torch.testing.assert_close(gc, ge, rtol=1e-4, atol=1e-6)


# ---------------------------------------------------------------- far from the origin (float32)
FAR = dict(translation_range=1e3, scale_range=(0.01, 100.0))


@pytest.mark.parametrize("options", [{}, {"encoder_context": True, "encoder_keypoints": 3}])
def test_float32_policy_exact_with_the_scene_1e3_m_away_and_scaled(options):
    """float64 observations, float32 network: centring happens in float64 first, so the chunk
    is within 1e-5 relative and 0.1 mm (original scene) for |t| ~ 1e3 m and s in [0.01, 100]
    (casting world coordinates to float32 first gave 2.9e-5-1.3e-4 and 5-15 mm)."""
    from equimanip.policies.equivariance import policy_equivariance_error

    pol = _fitted(_tiny(**options)).float()
    for scale_range in ((0.01, 0.01), (100.0, 100.0), FAR["scale_range"]):
        rep = policy_equivariance_error(
            pol, _obs(), group="sim3", n_elements=3, translation_range=1e3, scale_range=scale_range
        )
        assert rep.ok(tol=1e-5, position_tol_m=1e-4), (scale_range, rep)


def test_float64_observations_give_float64_actions_and_float32_stay_float32():
    pol = _fitted().float()
    gen = torch.Generator().manual_seed(0)
    assert pol.predict_action(_obs(), gen).dtype == torch.float64
    obs32 = {k: v.float() for k, v in _obs().items()}
    assert pol.predict_action(obs32, gen).dtype == torch.float32


def test_small_cloud_far_away_is_not_degenerate_in_float64_but_named_in_float32():
    pol = _fitted().float()
    obs = _obs()
    pc = obs["obs/point_cloud"]
    tiny_far = (pc - pc.mean(2, keepdim=True)) * 1e-3 + 1e3  # a 0.2 mm cloud 1.7 km away
    agent = obs["obs/agent_pos"].clone()
    agent[..., :3] = agent[..., :3] * 1e-3 + 1e3
    far = {**obs, "obs/point_cloud": tiny_far, "obs/agent_pos": agent}
    assert torch.isfinite(pol.predict_action(far)).all()  # valid: float64 resolves it
    with pytest.raises(ValueError, match=r"degenerate.*float32.*rounding noise"):
        pol.predict_action({k: v.float() for k, v in far.items()})


def test_fit_normalizer_names_wrong_widths():
    pol = make_policy(_tiny())
    data = _batch(b=4, seed=99)
    good = {
        "point_cloud": data["obs/point_cloud"].flatten(0, 1),
        "agent_pos": data["obs/agent_pos"].flatten(0, 1),
        "action": data["action"][:, :T].flatten(0, 1),
    }
    with pytest.raises(ValueError, match=r"'agent_pos' of width 13.*\(8, 12\)"):
        pol.fit_normalizer({**good, "agent_pos": good["agent_pos"][:, :12]})
    with pytest.raises(ValueError, match=r"'action' of width 10.*\(8, 7\)"):
        pol.fit_normalizer({**good, "action": good["action"][:, :7]})
