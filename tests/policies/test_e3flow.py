"""E3Flow and SDP: equivariance of the velocity / noise network and of the whole sampler, the
image branch, training, checkpoints, the normaliser's windows, and bad input."""

import pytest
import torch
from _policy_helpers import random_world_batch

from equimanip.data import make_synthetic_store
from equimanip.policies import load_policy, make_policy, save_policy
from equimanip.policies.components import FlowConfig, SchedulerConfig
from equimanip.policies.components.chunks import unflat_chunk
from equimanip.policies.e3flow import (
    E3FlowConfig,
    SDPConfig,
    SHConditionalUnet1d,
    SHPointEncoder,
)
from equimanip.policies.e3flow.model import ACTION_KEY
from equimanip.policies.equivariance import policy_equivariance_error, transform_obs
from equimanip.testing import (
    SH,
    AgentPos,
    Custom,
    Direction,
    Invariant,
    PointCloud,
    assert_equivariant,
    random_group_elements,
)

B, T, N, H, IMG = 2, 2, 32, 8, 84
SIM3 = dict(group="sim3", scale_range=(0.25, 4.0), translation_range=2.0)
TYPES = {
    "point_cloud": PointCloud(),
    "agent_pos": AgentPos(),
    "gravity": Direction(),
    "point_rgb": Invariant(),
    "wrist_rgb": Invariant(),
}
FAMILIES = {"e3flow": E3FlowConfig, "sdp": SDPConfig}


def _batch(b=B, seed=0, dtype=torch.float64):
    batch, gen = random_world_batch(b, T, N, H, seed, dtype)
    batch["obs/point_rgb"] = torch.rand(b, T, N, 3, generator=gen, dtype=dtype)
    batch["obs/wrist_rgb"] = torch.randint(0, 256, (b, T, IMG, IMG, 3), generator=gen).to(
        torch.uint8
    )
    return batch


def _obs(policy, data, **over):
    keys = policy.config.obs_keys
    return {**{f"obs/{k}": data[f"obs/{k}"] for k in keys}, **over}


def _fitted(name="e3flow", seed=0, **options):
    torch.manual_seed(seed)
    pol = make_policy(FAMILIES[name].tiny(**options))
    data = _batch(b=4, seed=99)
    pol.fit_normalizer(
        {
            "point_cloud": data["obs/point_cloud"].flatten(0, 1),
            "agent_pos": data["obs/agent_pos"].flatten(0, 1),
            "action": data["action"][:, :T].flatten(0, 1),
        }
    )
    if pol.fem is not None:  # FEM starts as the identity: make the image matter
        with torch.no_grad():
            pol.fem.mlp[-1].weight.normal_(0.0, 0.5)
    return pol.double().eval()


def _rotated_chunk():
    """A flat canonical chunk (b, h, 10): its 3 vectors rotate with R only (no t, no s)."""

    def apply(g, x):
        v = torch.einsum(
            "ij,...kj->...ki", g.rotation.to(x.dtype), x[..., :9].unflatten(-1, (3, 3))
        )
        return torch.cat([v.flatten(-2), x[..., 9:]], dim=-1)

    return Custom(apply)


def _times(name):
    return torch.tensor([0.13, 0.71]) if name == "e3flow" else torch.tensor([3, 71])


def _network_check(pol, name, dtypes=(torch.float64,), **kw):
    data = _batch()
    keys = pol.config.obs_keys
    x = torch.randn(B, H, 10, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    t = _times(name)

    def f(*values):
        return pol.network_output(dict(zip(keys, values[:-1])), values[-1], t.to(values[-1].dtype))

    inputs = [data[f"obs/{k}"] for k in keys] + [x]
    types = [TYPES[k] for k in keys] + [_rotated_chunk()]
    return f, inputs, types, dict(dtypes=dtypes, **kw)


# ------------------------------------------------------------------ the network (denoiser)
@pytest.mark.parametrize(
    "name,group,options",
    [
        ("e3flow", "se3", {}),
        ("e3flow", "sim3", {}),
        ("e3flow", "sim3", {"obs_keys": ("point_cloud", "agent_pos", "point_rgb", "wrist_rgb")}),
        ("e3flow", "sim3", {"encoder_gripper_axes": False}),
        ("e3flow", "sim3", {"encoder_keypoints": 3}),
        ("e3flow", "se3", {"gripper_axes": "approach"}),
        ("sdp", "sim3", {"gripper_axes": "approach"}),
        ("sdp", "se3", {}),
        ("sdp", "sim3", {}),
    ],
)
def test_network_is_se3_and_sim3_equivariant_float64(name, group, options):
    """Velocity (e3flow) / noise (sdp) given world observations and a noisy canonical chunk:
    the chunk's vectors rotate with R only, the observations move by all of g."""
    pol = _fitted(name, **options)
    f, inputs, types, kw = _network_check(pol, name)
    groups = SIM3 if group == "sim3" else dict(group="se3", translation_range=2.0)
    assert_equivariant(f, inputs, types, _rotated_chunk(), tol=1e-9, n_elements=4, **groups, **kw)


def test_network_with_s2_activations_is_equivariant_to_the_grids_tolerance():
    """The separable S2 activation samples a grid: equivariant up to its aliasing (measured
    ~1e-4 here, in the 'grid' tolerance 1e-3)."""
    pol = _fitted("e3flow", activation="s2")
    f, inputs, types, kw = _network_check(pol, "e3flow")
    report = assert_equivariant(
        f, inputs, types, _rotated_chunk(), tol="grid", n_elements=3, **SIM3, **kw
    )
    assert report.worst(torch.float64) > 1e-9  # not exact: the grid is what is measured


def test_encoder_condition_rotates_and_its_check_fails_on_a_world_axis_input():
    """The point encoder alone: SH condition at the origin rotates by the Wigner-D of R
    (types 0..2), given canonical points and context vectors; a world-fixed vector fails."""
    torch.manual_seed(0)
    enc = SHPointEncoder(
        lmax=2,
        channels=(4, 8),
        samples=(8,),
        out_channels=8,
        k=4,
        heads=2,
        n_rbf=8,
        r_max=0.3,
        context_vectors=1,
        context_scalars=1,
    ).double()
    gen = torch.Generator().manual_seed(1)
    p = torch.randn(B, N, 3, generator=gen, dtype=torch.float64) * 0.3
    v = torch.randn(B, 1, 3, generator=gen, dtype=torch.float64)
    s = torch.rand(B, 1, generator=gen, dtype=torch.float64)
    rot = Custom(lambda g, x: x @ g.rotation.to(x.dtype).T)  # canonical: rotation only

    def f(points, vectors, scalars):
        return enc.to(points.dtype)(points, None, vectors, scalars)

    assert_equivariant(f, (p, v, s), (rot, rot, Invariant()), SH(2), group="so3", n_elements=6)
    up = torch.tensor([[[0.0, 0.0, 1.0]]], dtype=torch.float64).expand(B, 1, 3)
    with pytest.raises(AssertionError, match="not equivariant"):
        assert_equivariant(
            lambda points, scalars: f(points, up.to(points.dtype), scalars),
            (p, s),
            (rot, Invariant()),
            SH(2),
            group="so3",
            n_elements=2,
        )


def test_encoder_keypoints_rotate_with_the_scene_and_reach_the_condition():
    """With K attention keypoints the condition still rotates by the Wigner-D of R; the
    keypoints are convex combinations of the level-1 samples, and they change the condition
    (zeroing their mix gives another one)."""
    torch.manual_seed(0)
    kw = dict(lmax=2, channels=(4, 8), samples=(8,), out_channels=8, k=4, heads=2, n_rbf=8)
    enc = SHPointEncoder(**kw, r_max=0.3, context_scalars=1, keypoints=3).double()
    gen = torch.Generator().manual_seed(1)
    p = torch.randn(B, N, 3, generator=gen, dtype=torch.float64) * 0.3
    s = torch.rand(B, 1, generator=gen, dtype=torch.float64)
    rot = Custom(lambda g, x: x @ g.rotation.to(x.dtype).T)

    def f(points, scalars):
        return enc.to(points.dtype)(points, None, None, scalars)

    assert_equivariant(f, (p, s), (rot, Invariant()), SH(2), group="so3", n_elements=6)
    seen = {}
    keypoints = enc._keypoints

    def spy(xyz, x):
        seen["samples"], seen["keypoints"] = xyz, keypoints(xyz, x)
        return seen["keypoints"]

    enc._keypoints = spy
    with_kp = f(p, s)
    kp, dst = seen["keypoints"], seen["samples"]  # (b, 3, 3), (b, 8, 3)
    assert kp.shape == (B, 3, 3) and dst.shape == (B, 8, 3)
    lo, hi = dst.min(dim=1, keepdim=True).values, dst.max(dim=1, keepdim=True).values
    assert bool(((kp >= lo - 1e-12) & (kp <= hi + 1e-12)).all())  # inside the samples' box
    with torch.no_grad():
        enc.keypoint_mix.weight.zero_()
    assert (f(p, s) - with_kp).abs().max() > 1e-6
    with pytest.raises(ValueError, match="encoder_keypoints=-1"):
        E3FlowConfig.tiny(encoder_keypoints=-1)


@pytest.mark.parametrize("name", ["e3flow", "sdp"])
def test_encoder_without_gripper_axes_does_not_see_the_grippers_orientation(name):
    """encoder_gripper_axes=False: turning the gripper in place (scene, gravity, finger and
    position unchanged) leaves the point encoding as it was, while the condition (its proprio)
    still changes; with the axes in every point (the default) the encoding changes too."""
    from equimanip.geometry import random_rotation_matrix

    data = _batch()
    agent = data["obs/agent_pos"]
    turn = random_rotation_matrix(B, generator=torch.Generator().manual_seed(5))
    rot = turn[:, None] @ agent[..., 3:12].unflatten(-1, (3, 3))
    turned = torch.cat([agent[..., :3], rot.flatten(-2), agent[..., 12:]], dim=-1)
    for axes in (False, True):
        pol = _fitted(name, encoder_gripper_axes=axes)
        seen = []
        pol.encoder.register_forward_hook(lambda m, i, out, seen=seen: seen.append(out))
        obs, obs_turned = _obs(pol, data), _obs(pol, data, **{"obs/agent_pos": turned})
        with torch.no_grad():
            cond = [pol.condition(o)["cond_sh"] for o in (obs, obs_turned)]
        assert (cond[0] - cond[1]).abs().max() > 1e-3, "the condition ignores the gripper's axes"
        change = float((seen[0] - seen[1]).abs().max() / seen[0].abs().max())
        if axes:
            assert change > 1e-3, "the default encoder should see the gripper's axes"
        else:
            assert change < 1e-12, f"the encoding changed by {change:.3g} (relative)"


@pytest.mark.parametrize("name", ["e3flow", "sdp"])
def test_approach_axis_only_does_not_see_the_grippers_roll(name):
    """gripper_axes="approach": rolling the gripper about its own approach axis (its x / y
    axes turn, its z axis, position, finger and the scene stay) leaves the whole condition as
    it was (without the wrist image, which sees the roll); with "xy" it changes. Rolling it
    off its approach axis changes it either way."""
    from equimanip.geometry import axis_angle_to_matrix

    data = _batch()
    agent = data["obs/agent_pos"]
    rot = agent[..., 3:12].unflatten(-1, (3, 3))  # (b, t, 3, 3), columns x, y, z

    def turned(axis_column):
        axis = rot[..., :, axis_column]  # (b, t, 3)
        turn = axis_angle_to_matrix(axis * 1.1)
        return torch.cat([agent[..., :3], (turn @ rot).flatten(-2), agent[..., 12:]], dim=-1)

    keys = ("point_cloud", "agent_pos", "gravity")
    for axes in ("approach", "xy"):
        pol = _fitted(name, gripper_axes=axes, obs_keys=keys)
        with torch.no_grad():
            cond = [
                pol.condition(_obs(pol, data, **over))["cond_sh"]
                for over in ({}, {"obs/agent_pos": turned(2)}, {"obs/agent_pos": turned(0)})
            ]
        roll = float((cond[0] - cond[1]).abs().max() / cond[0].abs().max())
        tilt = float((cond[0] - cond[2]).abs().max() / cond[0].abs().max())
        assert tilt > 1e-3, f"{axes}: turning the approach axis should change the condition"
        if axes == "approach":
            assert roll < 1e-12, f"the condition changed by {roll:.3g} (relative) under a roll"
        else:
            assert roll > 1e-3, "with both axes the condition should see the roll"


def test_wrist_image_turns_are_a_training_augmentation_only():
    """image.rotation_deg: in training the condition depends on the generator's turn of the
    wrist image (the same seed gives the same condition); in evaluation it is the condition of
    the same weights without the augmentation, bit for bit."""
    from equimanip.policies.components import ImageEncoderConfig

    keys = ("point_cloud", "agent_pos", "gravity", "wrist_rgb")
    image = ImageEncoderConfig.tiny(crop_shape=(40, 40), rotation_deg=180.0)
    turned = _fitted("e3flow", obs_keys=keys, gripper_axes="approach", image=image)
    plain = _fitted("e3flow", obs_keys=keys, gripper_axes="approach")
    plain.load_state_dict(turned.state_dict())
    obs = _obs(turned, _batch())
    with torch.no_grad():
        torch.testing.assert_close(
            turned.condition(obs)["cond_sh"], plain.condition(obs)["cond_sh"], rtol=0, atol=0
        )
        turned.train(), plain.train()

        def cond(pol, seed):
            return pol.condition(obs, torch.Generator().manual_seed(seed))["cond_sh"]

        torch.testing.assert_close(cond(turned, 1), cond(turned, 1), rtol=0, atol=0)
        assert (cond(turned, 1) - cond(plain, 1)).abs().max() > 1e-6
    assert turned.config.image.rotation_deg == 180.0 and plain.config.image.rotation_deg == 0.0


@pytest.mark.parametrize("group", ["se3", "sim3"])
def test_training_reads_random_input_subsets_that_move_with_the_scene(group):
    """random_input_points: in training each call reads another random subset of the latest
    cloud, colours with their points; the draw ignores the coordinates, so with the same seed
    g·obs reads g·(the same points). Evaluation reads the evenly spaced subset every time."""
    keys = ("point_cloud", "agent_pos", "gravity", "point_rgb")
    pol = _fitted("sdp", obs_keys=keys, random_input_points=True, input_points=24)
    obs = _obs(pol, _batch())
    world, colours = obs["obs/point_cloud"][:, -1], obs["obs/point_rgb"][:, -1]  # (b, 32, .)

    def read(o, seed):
        torch.manual_seed(seed)
        r = pol._read_obs(o)
        return r["points"], r["rgb"]  # (b, 24, 3) each

    pol.train()
    (p1, c1), (p2, _) = read(obs, 1), read(obs, 2)
    assert p1.shape == (B, 24, 3) and not torch.equal(p1, p2), "two steps read the same points"
    nearest = (p1[:, :, None] - world[:, None]).norm(dim=-1).min(dim=-1)  # (b, 24)
    assert float(nearest.values.max()) == 0.0  # every read point is an observed one
    torch.testing.assert_close(
        c1, torch.gather(colours, 1, nearest.indices[..., None].expand(-1, -1, 3))
    )
    g = random_group_elements(group, 1, seed=3)[0]
    moved, _ = read(transform_obs(g, obs), 1)
    torch.testing.assert_close(moved, g.to(torch.float64).apply_points(p1), rtol=0, atol=1e-12)
    pol.eval()
    torch.testing.assert_close(read(obs, 1), read(obs, 2), rtol=0, atol=0)
    pol.config.random_input_points = False
    pol.train()
    torch.testing.assert_close(read(obs, 1), read(obs, 2), rtol=0, atol=0)


def test_unet_is_so3_equivariant_and_needs_its_condition():
    torch.manual_seed(0)
    net = SHConditionalUnet1d(2, 3, 3, (4, 8), cond_channels=5, cond_dim=6, kernel_size=3)
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(B, H, 9, 3, generator=gen, dtype=torch.float64)
    cs = torch.randn(B, 9, 5, generator=gen, dtype=torch.float64)
    c = torch.randn(B, 6, generator=gen, dtype=torch.float64)
    steps = SH(2, axis=-2)
    assert_equivariant(
        net, (x, cs, c), (steps, SH(2), Invariant()), steps, group="so3", n_elements=6
    )
    net = net.double()
    y = net(x, cs, c)
    assert y.shape == (B, H, 9, 3)
    assert not torch.allclose(y, net(x, cs.flip(0), c)), "the SH condition is ignored"
    assert not torch.allclose(y, net(x, cs, c.flip(0))), "the time embedding is ignored"


# ------------------------------------------------------------------ the whole sampler
SAMPLERS = [
    ("e3flow", {}),  # 10 Euler steps
    ("e3flow", {"flow": FlowConfig(integrator="midpoint", num_inference_steps=4)}),
    ("e3flow", {"encoder_keypoints": 2}),
    ("e3flow", {"gripper_axes": "approach"}),
    ("sdp", {"scheduler": SchedulerConfig(kind="ddpm", num_inference_steps=10)}),
    ("sdp", {"scheduler": SchedulerConfig(kind="ddim", num_inference_steps=4)}),
]


@pytest.mark.parametrize("name,options", SAMPLERS)
def test_predict_action_same_seed_is_equivariant_float32(name, options):
    """predict_action(g·obs, seed) = g·predict_action(obs, seed) in float32, the same wrist
    images, in se3 and sim3, and with the scene 1e3 m away and scaled by 0.01-100 (float64
    observations, float32 model)."""
    pol = _fitted(name, **options).float()
    obs = _obs(pol, _batch())  # float64 observations
    for group, kw in (("se3", {}), ("sim3", {"scale_range": (0.25, 4.0)})):
        err = policy_equivariance_error(pol, obs, group=group, n_elements=2, **kw)
        assert err.ok(1e-5), (group, err)
    far = policy_equivariance_error(
        pol, obs, group="sim3", n_elements=2, translation_range=1e3, scale_range=(0.01, 100.0)
    )
    assert far.ok(1e-5), far


def test_noise_in_world_axes_breaks_the_same_seed_check(monkeypatch):
    """Drawing the noise in world axes (no gripper frame Q) must fail the same check."""
    pol = _fitted("e3flow").float()
    cond = pol.condition

    def world_axes(obs, generator=None):
        out = cond(obs, generator)
        out["frame"] = torch.eye(3, dtype=out["frame"].dtype).expand_as(out["frame"])
        return out

    obs = _obs(pol, _batch())
    assert policy_equivariance_error(pol, obs, group="se3", n_elements=2).ok(1e-5)
    monkeypatch.setattr(pol, "condition", world_axes)
    err = policy_equivariance_error(pol, obs, group="se3", n_elements=2)
    assert not err.ok(1e-5) and err.relative > 1e-3, err


def test_wrist_image_enters_the_condition_and_only_its_type0():
    pol = _fitted("e3flow")
    data = _batch()
    obs = _obs(pol, data)
    other = {**obs, "obs/wrist_rgb": data["obs/wrist_rgb"].flip(0)}
    with torch.no_grad():
        a, b = pol.condition(obs), pol.condition(other)
        x = torch.randn(B, H, 10, dtype=torch.float64)
        ya = pol.network(x, _times("e3flow").double(), a["cond_sh"])
        yb = pol.network(x, _times("e3flow").double(), b["cond_sh"])
    assert not torch.allclose(ya, yb), "the wrist image is ignored"
    # FEM's output differs from its input in the l = 0 row only (before the channel mix)
    seen = {}
    pol.fem.register_forward_hook(lambda m, args, out: seen.update(x=args[0], y=out))
    with torch.no_grad():
        pol.condition(obs)
    torch.testing.assert_close(seen["y"][:, 1:], seen["x"][:, 1:], rtol=0, atol=0)
    assert not torch.allclose(seen["y"][:, :1], seen["x"][:, :1])


def test_predict_action_shape_dtype_and_seed():
    pol = _fitted("e3flow").float()
    obs = _obs(pol, {k: v.float() if v.is_floating_point() else v for k, v in _batch().items()})
    a1 = pol.predict_action(obs, torch.Generator().manual_seed(0))
    a2 = pol.predict_action(obs, torch.Generator().manual_seed(0))
    a3 = pol.predict_action(obs, torch.Generator().manual_seed(1))
    assert a1.shape == (B, H, 10) and a1.dtype == torch.float32
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)
    assert float((a1 - a3).abs().max()) > 1e-3
    # the random crop is a training augmentation: inference in training mode is the same
    pol.train()
    torch.testing.assert_close(pol.predict_action(obs, torch.Generator().manual_seed(0)), a1)
    assert pol.training and pol.image_encoder.training  # the mode is given back


# ------------------------------------------------------------------ normaliser, training, I/O
def test_normaliser_covers_every_training_window_and_stays_isotropic():
    """Statistics come from the dataset's windows (actions up to horizon - 1 steps after the
    latest observation, relative to its gripper): every window's canonical positions lie in
    the unit ball, and the position scale is one number for all three axes."""
    store = make_synthetic_store(None, n_episodes=3, episode_len=24, n_points=N, seed=4)
    torch.manual_seed(0)
    pol = make_policy(SDPConfig.tiny())
    pol.fit_normalizer(store)
    ds = pol.make_dataset(store)
    batch = ds.get_batch(list(range(len(ds))))
    cnd = pol.condition(batch)
    x = pol._canonical_action(batch["action"], cnd)  # (W, h, 10) normalized canonical
    norms = unflat_chunk(x)[0][..., 0, :].norm(dim=-1)
    assert float(norms.max()) <= 1.0 + 1e-5 and float(norms.max()) > 0.5
    scale = pol.normalizer.scale_of(ACTION_KEY)
    torch.testing.assert_close(scale[:3], scale[:1].expand(3))
    torch.testing.assert_close(scale[3:9], torch.ones(6))  # directions unchanged


def test_bad_fit_data_is_named_and_leaves_the_policy_unfitted():
    pol = make_policy(SDPConfig.tiny())
    data = _batch(b=4, seed=99)
    arrays = {
        "point_cloud": data["obs/point_cloud"].flatten(0, 1),
        "agent_pos": data["obs/agent_pos"].flatten(0, 1),
        "action": data["action"][:, :T].flatten(0, 1),
    }
    bad = arrays["action"].clone()
    bad[3, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN in batch key 'action'"):
        pol.fit_normalizer({**arrays, "action": bad})
    with pytest.raises(ValueError, match="numbers of steps differ"):
        pol.fit_normalizer({**arrays, "action": arrays["action"][:-1]})
    with pytest.raises(ValueError, match="episode_ends"):
        pol.fit_normalizer({**arrays, "episode_ends": [3, 2, 8]})
    assert not pol.fitted
    with pytest.raises(ValueError, match="statistic for key .* is missing"):
        pol.predict_action(_obs(pol, data))


def test_loss_backward_and_single_batch_overfit():
    """Gradients reach every branch; a fixed batch is fitted (sdp: tests/policies/
    test_policies.py's overfit, parametrized over every policy)."""
    pol = _fitted("e3flow").float().train()
    batch = {k: v.float() if v.is_floating_point() else v for k, v in _batch(seed=5).items()}
    batch = {k: batch[k] for k in ("action", *(f"obs/{k}" for k in pol.config.obs_keys))}
    opt = torch.optim.Adam(pol.parameters(), lr=3e-3)
    losses = []
    for _ in range(50):
        torch.manual_seed(0)  # the same noise, times and crops: a fixed regression target
        loss, metrics = pol.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(metrics["loss"]))
    for part in (pol.unet, pol.encoder, pol.image_encoder, pol.fem, pol.cond_mix):
        assert all(p.grad is not None for p in part.parameters()), type(part).__name__
    first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
    assert last < 0.2 * first, (first, last)


@pytest.mark.parametrize("name", ["e3flow", "sdp"])
def test_noise_draws_share_one_condition_and_repeat_each_target(name, monkeypatch):
    """noise_draws = K: one encoder / image pass, the U-Net on K copies of every chunk, each
    copy with its own noise and time; the loss is the mean over all of them."""
    k = 3
    pol = _fitted(name, noise_draws=k).float().train()
    batch = {kk: v.float() if v.is_floating_point() else v for kk, v in _batch(seed=5).items()}
    calls = {"condition": 0}
    condition = pol.condition

    def counted(*args, **kwargs):
        calls["condition"] += 1
        return condition(*args, **kwargs)

    monkeypatch.setattr(pol, "condition", counted)
    seen = {}
    network = pol.network

    def spy(x, t, cond_sh):
        seen.update(x=x.detach(), t=t.detach(), cond=cond_sh.detach())
        return network(x, t, cond_sh)

    monkeypatch.setattr(pol, "network", spy)
    loss, _ = pol.compute_loss(batch)
    loss.backward()
    assert calls["condition"] == 1
    assert seen["x"].shape == (k * B, H, 10) and seen["t"].shape == (k * B,)
    for j in range(1, k):  # the same observation's condition, fresh noise and time per copy
        torch.testing.assert_close(seen["cond"][j * B : (j + 1) * B], seen["cond"][:B])
        assert not torch.equal(seen["x"][j * B : (j + 1) * B], seen["x"][:B])
        assert not torch.equal(seen["t"][j * B : (j + 1) * B], seen["t"][:B])
    with pytest.raises(ValueError, match="noise_draws=0"):
        FAMILIES[name].tiny(noise_draws=0)


def test_save_load_round_trip(tmp_path):
    for name in FAMILIES:
        pol = _fitted(name).float()
        save_policy(pol, tmp_path / name)
        back = load_policy(tmp_path / name, name=name)
        assert type(back) is type(pol) and back.config == pol.config
        obs = _obs(pol, _batch())
        torch.testing.assert_close(
            back.predict_action(obs, torch.Generator().manual_seed(0)),
            pol.predict_action(obs, torch.Generator().manual_seed(0)),
            rtol=0,
            atol=0,
        )
        assert float(back.ref_size) == float(pol.ref_size)


# ------------------------------------------------------------------ bad input
def _no_network(monkeypatch, pol):
    calls = []
    monkeypatch.setattr(pol.encoder.embed, "forward", lambda x: calls.append("encoder") or x)
    if pol.image_encoder is not None:
        trunk = pol.image_encoder.trunk
        monkeypatch.setattr(trunk, "forward", lambda x: calls.append("image") or x)
    return calls


def test_bad_images_raise_before_the_network(monkeypatch):
    pol = _fitted("e3flow")
    calls = _no_network(monkeypatch, pol)
    data = _batch()
    wrist = data["obs/wrist_rgb"]
    without = {k: v for k, v in _obs(pol, data).items() if k != "obs/wrist_rgb"}
    with pytest.raises(ValueError, match="'wrist_rgb'.*--wrist-rgb"):
        pol.predict_action(without)
    with pytest.raises(ValueError, match="'wrist_rgb' must have shape .*84, 84, 3"):
        pol.predict_action(_obs(pol, data, **{"obs/wrist_rgb": wrist[..., :64, :64, :]}))
    with pytest.raises(ValueError, match="channels last"):
        pol.predict_action(_obs(pol, data, **{"obs/wrist_rgb": wrist.movedim(-1, -3)}))
    with pytest.raises(ValueError, match="'wrist_rgb' must be uint8"):
        pol.predict_action(_obs(pol, data, **{"obs/wrist_rgb": wrist.int()}))
    with pytest.raises(ValueError, match="'wrist_rgb' as floating point must lie in"):
        pol.predict_action(_obs(pol, data, **{"obs/wrist_rgb": wrist.double()}))
    nan = wrist.double() / 255.0
    nan[1, 0, 5, 5, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN in batch key 'wrist_rgb'"):
        pol.predict_action(_obs(pol, data, **{"obs/wrist_rgb": nan}))
    with pytest.raises(ValueError, match="'wrist_rgb' must be"):
        pol.predict_action(_obs(pol, data, **{"obs/wrist_rgb": wrist[:1]}))  # batch of 1
    assert calls == []


def test_bad_clouds_and_proprio_raise_before_the_network(monkeypatch):
    pol = _fitted(
        "e3flow", obs_keys=("point_cloud", "agent_pos", "gravity", "point_rgb", "wrist_rgb")
    )
    calls = _no_network(monkeypatch, pol)
    data = _batch()
    pc = data["obs/point_cloud"]
    nan = pc.clone()
    nan[0, 0, 3, 2] = float("nan")  # an earlier frame: every frame is checked
    with pytest.raises(ValueError, match="NaN in batch key 'point_cloud'"):
        pol.predict_action(_obs(pol, data, **{"obs/point_cloud": nan}))
    same = pc.clone()
    same[1, -1] = same[1, -1, :1].expand(N, 3)
    with pytest.raises(ValueError, match="degenerate"):
        pol.predict_action(_obs(pol, data, **{"obs/point_cloud": same}))
    with pytest.raises(ValueError, match="fewer than the 8"):
        pol.predict_action(_obs(pol, data, **{"obs/point_cloud": pc[:, :, :5]}))
    rgb = data["obs/point_rgb"]
    with pytest.raises(ValueError, match="'point_rgb' must be"):
        pol.predict_action(_obs(pol, data, **{"obs/point_rgb": rgb[:, :, :5]}))
    with pytest.raises(ValueError, match="gravity.*zero"):
        pol.predict_action(_obs(pol, data, **{"obs/gravity": 0.0 * data["obs/gravity"]}))
    with pytest.raises(ValueError, match="agent_pos"):
        pol.predict_action(_obs(pol, data, **{"obs/agent_pos": data["obs/agent_pos"][..., :12]}))
    assert calls == []
    with pytest.raises(ValueError, match="NaN in batch key 'action'"):
        bad = data["action"].clone()
        bad[0, 1, 1] = float("nan")
        pol.compute_loss({**_obs(pol, data), "action": bad})
    assert calls == []


def test_store_without_wrist_images_names_the_collect_option():
    store = make_synthetic_store(None, n_episodes=2, episode_len=20, n_points=N, seed=0)
    pol = make_policy(E3FlowConfig.tiny())
    with pytest.raises(ValueError, match="'wrist_rgb'.*--wrist-rgb"):
        pol.make_dataset(store)
    sdp = make_policy(SDPConfig.tiny())  # no image branch: the same store trains it
    assert len(sdp.make_dataset(store)) > 0
    with pytest.raises(ValueError, match="statistic for key 'point_cloud'.*missing"):
        sdp.compute_loss(sdp.make_dataset(store).get_batch([0]))


def test_configs_and_presets():
    with pytest.raises(ValueError, match="sdp observes only"):
        SDPConfig.tiny(obs_keys=("point_cloud", "agent_pos", "wrist_rgb"))
    with pytest.raises(ValueError, match="horizon"):
        E3FlowConfig.tiny(horizon=7, n_action_steps=2)
    with pytest.raises(ValueError, match="point_rgb"):
        E3FlowConfig.tiny(point_dim=6)
    with pytest.raises(ValueError, match="no field"):
        E3FlowConfig.preset("cpu", widths=(1,))
    paper, cpu = E3FlowConfig.paper(), E3FlowConfig.cpu()
    assert (paper.horizon, paper.n_action_steps, paper.input_points) == (16, 8, 1024)
    assert (paper.image.image_shape, paper.image.out_dim, paper.flow.num_inference_steps) == (
        (84, 84),
        128,
        10,
    )
    assert (cpu.n_obs_steps, cpu.horizon, cpu.n_action_steps, cpu.input_points) == (2, 16, 8, 256)
    sched = SDPConfig.preset("paper").scheduler
    assert (sched.kind, sched.num_inference_steps) == ("ddpm", 100)
    assert E3FlowConfig() == paper  # the defaults are the paper's (the trainer's "default")
    with pytest.raises(ValueError, match="encoder_gripper_axes"):
        E3FlowConfig.tiny(encoder_gripper_axes=1)
    with pytest.raises(ValueError, match="gripper_axes='yaw'"):
        SDPConfig.tiny(gripper_axes="yaw")
