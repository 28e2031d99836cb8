"""EquAct: invariant Q-values, exact equivariance of the predicted keyframe (and its failure on a
world-axis grid), the rotated grid and its refinement, learning several instructions, bad input,
checkpoints and the controller."""

from __future__ import annotations

import copy

import pytest
import torch

from equimanip.data import ReplayStore
from equimanip.data.synthetic import make_synthetic_episodes
from equimanip.geometry import geodesic_angle, random_rotation_matrix, rotation_6d_to_matrix
from equimanip.policies import KeyframeController, load_policy, make_policy, save_policy
from equimanip.policies.equact import EquActConfig, RotationField, crop_and_sample
from equimanip.policies.equact.colour_swaps import ColourSwaps, closed_vocabulary, swap_words
from equimanip.policies.equact.fields import grid_cell_angle
from equimanip.policies.equivariance import policy_equivariance_error, transform_obs
from equimanip.reps import healpix_so3_grid, wigner_D_blocks, wigner_D_flat
from equimanip.testing import (
    AgentPos,
    Direction,
    Invariant,
    PointCloud,
    assert_equivariant,
    random_group_elements,
)

KEYS = ("point_cloud", "agent_pos", "gravity", "point_rgb")
INSTRUCTIONS = ("lift the box", "pick up the red box")


def _store(n_episodes=4, n_points=40, instructions=INSTRUCTIONS, seed=0) -> ReplayStore:
    """The synthetic store with colours as their own key (as `equimanip collect --point-rgb`)
    and two instructions."""
    eps, meta = make_synthetic_episodes(n_episodes, 20, n_points, rgb=True, seed=seed)
    for e in eps:
        e["point_rgb"] = e["point_cloud"][..., 3:].copy()
        e["point_cloud"] = e["point_cloud"][..., :3].copy()
    meta["instructions"] = [instructions[i % len(instructions)] for i in range(n_episodes)]
    return ReplayStore.from_episodes(eps, meta)


def _policy(store, seed=0, **kw):
    """Tiny sizes with one EPTU level below the first (pooling and upsampling run), the
    zero-initialised offset and iFiLM modulations set to random values."""
    torch.manual_seed(seed)
    kw = {"obs_keys": KEYS, "samples": (8,), "channels": (8, 8), **kw}
    policy = make_policy(EquActConfig.tiny(**kw))
    policy.fit_normalizer(policy.make_dataset(store))
    with torch.no_grad():  # off the zero inits: the offset and every iFiLM act
        policy.translation.offset.normal_(std=0.05)
        for name, p in policy.named_parameters():
            if "film.mlp.2" in name:
                p.normal_(std=0.3)
    return policy.eval()


def _batch(policy, store, dtype=torch.float64):
    ds = policy.make_dataset(store)
    batch = ds.get_batch(list(range(len(ds))))
    batch = {k: v.to(dtype) if v.is_floating_point() else v for k, v in batch.items()}
    return {k: v for k, v in batch.items() if k.startswith("obs/")}, batch


@pytest.fixture(scope="module")
def store():
    return _store()


@pytest.fixture(scope="module")
def policy(store):
    return _policy(store)


class _Q(torch.nn.Module):
    """The Q networks as a function of the scene tensors (the instruction fixed)."""

    def __init__(self, policy, ids):
        super().__init__()
        self.policy, self.ids = policy, ids

    def forward(self, pc, agent, gravity, rgb):
        obs = {"point_cloud": pc, "agent_pos": agent, "gravity": gravity, "point_rgb": rgb}
        q = self.policy.q_values({**obs, "instruction_id": self.ids})
        return (*q["trans_scores"], q["rot_scores"], q["open_logit"])


_SCENE_TYPES = (PointCloud(), AgentPos(), Direction(), Invariant())


def _scene(obs):
    return [obs[f"obs/{k}"] for k in KEYS]


def test_q_values_are_invariant(policy, store):
    """Q_trans (three levels), Q_rot on the gripper-frame grid and Q_open: unchanged under any
    rigid motion of the scene, float64 and float32."""
    obs, _ = _batch(policy, store)
    q = _Q(policy, obs["obs/instruction_id"])
    assert_equivariant(q, _scene(obs), _SCENE_TYPES, (Invariant(),) * 5, n_elements=4)


def test_colour_queries_keep_the_q_values_invariant_and_follow_the_instruction(store):
    """colour_queries: still invariant under rigid motions (float64, float32); the extra
    channels depend on the instruction, are zero on the virtual points and peak on the points
    of the queried colour."""
    policy = _policy(store, colour_queries=2)
    obs, _ = _batch(policy, store)
    q = _Q(policy, obs["obs/instruction_id"])
    assert_equivariant(q, _scene(obs), _SCENE_TYPES, (Invariant(),) * 5, n_elements=3)
    with torch.no_grad():
        scene, cond, _ = policy.encode(obs)
        feat = policy._colour_match(scene, cond)
        c_in, v = scene.feat.shape[-1], policy.config.virtual_points
        assert feat.shape[-1] == c_in + 2 and torch.equal(feat[..., :c_in], scene.feat)
        extra = feat[:, :, 0, c_in:]
        assert torch.equal(feat[:, :, 1:, c_in:], torch.zeros_like(feat[:, :, 1:, c_in:]))
        assert float(extra[:, :v].abs().max()) == 0.0
        other = policy.encode({**obs, "obs/instruction_id": 1 - obs["obs/instruction_id"]})
        moved = policy._colour_match(other[0], other[1])[:, :, 0, c_in:]
        assert float((moved - extra).abs().max()) > 1e-4, "the channels ignore the instruction"
        # a query of one point's exact colour: that point matches fully
        policy = copy.deepcopy(policy)
        policy.colour_query.weight.zero_()
        target = scene.colour[0, v]  # the first cloud point of the first sample
        policy.colour_query.bias.copy_(
            torch.cat([torch.logit(target.clamp(1e-4, 1 - 1e-4)), torch.zeros(1)]).repeat(2)
        )
        pinned = policy._colour_match(scene, cond)[:, :, 0, c_in:]
    torch.testing.assert_close(pinned[0, v], torch.ones(2, dtype=pinned.dtype), atol=1e-3, rtol=0)
    assert float(pinned[0, v:].min()) < 0.9, "every point matched: the widths are too wide"
    with pytest.raises(ValueError, match="colour_queries"):
        EquActConfig.tiny(colour_queries=2)  # tiny observes no colours


def test_world_axis_grid_fails_the_same_checks(store):
    policy = _policy(store, grid_frame="world")
    obs, _ = _batch(policy, store)
    q = _Q(policy, obs["obs/instruction_id"])
    with pytest.raises(AssertionError, match="not equivariant"):
        assert_equivariant(
            q, _scene(obs), _SCENE_TYPES, (Invariant(),) * 5, n_elements=2, dtypes=(torch.float64,)
        )
    err = policy_equivariance_error(policy.double(), obs, group="se3", n_elements=3)
    assert err.relative > 1e-2 and not err.ok(1e-5, 1e-4), err


@pytest.mark.parametrize("group", ["se3", "sim3"])
def test_predict_action_maps_g_obs_to_g_keyframe(policy, store, group):
    """The argmax over candidates that move with the scene is exact: float64 to rounding, and a
    float32 network on float64 observations 1 km away and scaled by 0.01-100 to 1e-5."""
    obs, _ = _batch(policy, store)
    err = policy_equivariance_error(copy.deepcopy(policy).double(), obs, group=group, n_elements=3)
    assert err.ok(1e-9, 1e-9), err
    far = dict(translation_range=1e3, scale_range=(0.01, 100.0))
    err = policy_equivariance_error(policy.float(), obs, group=group, n_elements=3, **far)
    assert err.ok(1e-5, 1e-4), err


def _rotate_coeffs(coeffs, r):
    """SO(3) Fourier coefficients (b, K) of q(r^-1 R): D_l(r) F_l per degree."""
    out, i = [], 0
    for l, d in enumerate(wigner_D_blocks(3, r)):
        n = 2 * l + 1
        out.append((d @ coeffs[:, i : i + n * n].unflatten(-1, (n, n))).flatten(-2))
        i += n * n
    return torch.cat(out, dim=-1)


def _field(level=1):
    torch.manual_seed(0)
    return RotationField(
        c_src=4, lmax_src=2, lmax=3, mmax=2, channels=4, k=4, heads=2, n_rbf=4, r_max=1.0,
        cond_dim=4, grid_level=level,
    ).double()  # fmt: skip


def test_rotation_grid_moves_with_the_frame_exactly():
    field = _field()
    gen = torch.Generator().manual_seed(1)
    coeffs = torch.randn(3, field.num_coeffs, dtype=torch.float64, generator=gen)
    frame = random_rotation_matrix(3, generator=gen)
    r = random_rotation_matrix(generator=gen)
    scores = field.grid_scores(coeffs, frame)
    # the shortcut through D_l(B)^T F_l equals evaluating q at every candidate B G_i
    direct = field.scores_at(coeffs, field.grid_rotations(frame))
    torch.testing.assert_close(scores, direct, rtol=0, atol=1e-12)
    torch.testing.assert_close(field.grid_rotations(frame)[:, 0], frame)  # keep = a candidate
    # the scene rotated by r: coefficients D_l(r) F_l, frame r B -> every score unchanged
    moved = _rotate_coeffs(coeffs, r)
    torch.testing.assert_close(field.grid_scores(moved, r @ frame), scores, rtol=0, atol=1e-12)
    # a grid on the world axes does not follow
    eye = torch.eye(3, dtype=torch.float64).expand(3, 3, 3)
    world_moved, world = field.grid_scores(moved, eye), field.grid_scores(coeffs, eye)
    assert (world_moved - world).abs().max() > 1e-2 * world.abs().max()


def test_refinement_of_the_best_cells_matches_a_finer_brute_force():
    """From the best 4 of 576 cells, 3 refinement rounds (exact Wigner-D evaluations) reach at
    least the best score of the 36,864-rotation grid in >= 95% of random functions, and never
    score below the coarse grid's best."""
    field = _field(level=1)
    gen = torch.Generator().manual_seed(0)
    b = 64
    coeffs = torch.randn(b, field.num_coeffs, dtype=torch.float64, generator=gen)
    frame = torch.eye(3, dtype=torch.float64).expand(b, 3, 3)
    coarse = field.grid_scores(coeffs, frame)
    starts = field.grid_rotations(frame, coarse.topk(4, dim=1).indices)
    refined = field.refine(coeffs, starts, steps=3)
    score = field.scores_at(coeffs, refined[:, None])[:, 0]
    assert bool((score >= coarse.max(dim=1).values - 1e-12).all())
    fine, _ = healpix_so3_grid(3)
    brute = (coeffs @ wigner_D_flat(3, fine).T).max(dim=1).values
    assert float((score >= brute - 1e-9).double().mean()) >= 0.95
    # without refinement the coarse grid is far from it
    assert float((coarse.max(dim=1).values >= brute - 1e-9).double().mean()) < 0.2


def test_learns_several_instructions_on_one_batch():
    """One batch, two instructions, the same observation asked for two different keyframes:
    after training, predict_action gives each sample its own keyframe (position within half the
    finest lattice's spacing through the offset, finger exact, rotation within a grid cell on
    average). The same points every step (no random input subsets): a test of memorising."""
    store = _store(n_episodes=2, n_points=32)
    torch.manual_seed(0)
    policy = make_policy(EquActConfig.tiny(obs_keys=KEYS, random_input_points=False))
    ds = policy.make_dataset(store)
    policy.fit_normalizer(ds)
    assert policy.language_table.vocabulary == INSTRUCTIONS == ds.vocabulary
    batch = ds.get_batch(list(range(len(ds))))
    batch = {k: torch.cat([v, v[:1]]) for k, v in batch.items()}
    batch["obs/instruction_id"][-1] = 1 - batch["obs/instruction_id"][0]  # same scene,
    batch["action"][-1, 0, :3] += torch.tensor([0.1, -0.05, 0.1])  # other words, other target
    batch["action"][-1, 0, 9] = -batch["action"][0, 0, 9]
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-2)
    first = None
    for step in range(60):
        loss, metrics = policy.compute_loss(batch)
        opt.zero_grad()
        loss.backward()
        if step == 0:
            first = float(loss.detach())
            missing = [n for n, p in policy.named_parameters() if p.grad is None]
            assert not missing, f"no gradient reaches {missing}"
        opt.step()
    assert float(loss.detach()) < 0.05 * first, (first, {k: float(v) for k, v in metrics.items()})
    obs = {k: v for k, v in batch.items() if k.startswith("obs/")}
    pred = policy.eval().predict_action(obs)[:, 0]
    target = batch["action"][:, 0]
    err = (pred[:, :3] - target[:, :3]).norm(dim=-1)
    spacing = policy.lattice_spacing(3) * float(policy.scene_scale(obs).max())  # 5 cm
    assert float(err.max()) < 0.5 * spacing, err  # the lattice alone: up to 0.87 spacing
    torch.testing.assert_close(pred[:, 9], target[:, 9])
    angle = geodesic_angle(
        rotation_6d_to_matrix(pred[:, 3:9]), rotation_6d_to_matrix(target[:, 3:9])
    )
    # tiny's SO(3) function has degree 2 on a 576-cell grid: within a cell on average
    assert float(angle.mean()) < grid_cell_angle(1), angle
    # the instruction, not the scene, told the last sample apart from the first
    assert float((pred[-1, :3] - pred[0, :3]).norm()) > 0.1


def _no_network(policy, monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("the network ran on bad input")

    monkeypatch.setattr(policy.eptu, "forward", boom)


def test_bad_input_is_named_before_the_network_runs(policy, store, monkeypatch):
    obs, batch = _batch(policy, store, torch.float32)
    _no_network(policy, monkeypatch)
    ids = obs.pop("obs/instruction_id")
    unknown = r"unknown instruction 'open the drawer'.*'lift the box'"
    cases = [
        ({"instruction": ["open the drawer"] * len(ids)}, unknown),
        ({"instruction": [""] * len(ids)}, "empty instruction"),
        ({}, "names no instruction"),
        ({"instruction_id": ids[:2]}, "2 instructions for 8 observations"),
        ({"instruction_id": ids + 5}, "out of range"),
    ]  # fmt: skip
    for extra, match in cases:
        with pytest.raises(ValueError, match=match):
            policy.predict_action({**obs, **extra})
    obs["obs/instruction_id"] = ids
    pc = obs["obs/point_cloud"]
    nan = pc.clone()
    nan[1, 0, 3, 2] = float("nan")
    grav = obs["obs/gravity"]
    rgb = obs["obs/point_rgb"]
    bad = [
        ({"obs/point_cloud": nan}, "NaN in batch key 'point_cloud'"),
        ({"obs/point_cloud": pc[:, :, :20]}, "n=20 points, fewer than the n_points=24"),
        ({"obs/point_cloud": pc.expand(-1, 2, -1, -1)}, "one observation step"),
        ({"obs/gravity": grav * 0}, "'gravity' has a zero vector"),
        ({"obs/point_rgb": rgb[:, :, :30]}, r"'point_rgb' must be \(b, 1, n, 3\)"),
        ({"obs/agent_pos": obs["obs/agent_pos"][..., :12]}, "'agent_pos' must have last dim"),
    ]  # fmt: skip
    for change, match in bad:
        with pytest.raises(ValueError, match=match):
            policy.predict_action({**obs, **change})
    missing = {k: v for k, v in obs.items() if k != "obs/point_rgb"}
    with pytest.raises(ValueError, match=r"needs observation key 'point_rgb'.*--point-rgb"):
        policy.predict_action(missing)
    with pytest.raises(ValueError, match=r"batch\['action'\] must be \(b, 1, 10\)"):
        policy.compute_loss({**obs, "action": batch["action"].expand(-1, 2, -1)})


def test_fitting_refuses_stores_without_instructions_and_stays_unfitted():
    eps, _ = make_synthetic_episodes(2, 20, 32, seed=0)
    bare = ReplayStore.from_episodes(eps)  # no meta/instructions: every episode has ""
    policy = make_policy(EquActConfig.tiny())
    with pytest.raises(ValueError, match="empty instruction"):
        policy.fit_normalizer(policy.make_dataset(bare))
    assert not policy.fitted and not torch.isfinite(policy.ref_spread)
    store = _store(n_points=32)
    ds = policy.make_dataset(store)
    ds.vocabulary = tuple(reversed(ds.vocabulary))
    with pytest.raises(ValueError, match="not sorted"):
        policy.fit_normalizer(ds)
    assert not policy.fitted
    small = _store(n_points=16)
    with pytest.raises(ValueError, match=r"'point_cloud' has n=16 points, fewer than the n_p"):
        policy.fit_normalizer(policy.make_dataset(small))
    assert not policy.fitted
    policy.fit_normalizer(policy.make_dataset(store))
    other = _store(n_points=32, instructions=("stack the cubes",))
    with pytest.raises(ValueError, match=r"'stack the cubes' is not in the vocabulary"):
        policy.make_dataset(other)  # the fitted policy's ids index its own vocabulary


def test_crop_is_a_ball_in_units_of_the_spread():
    """Points beyond the radius are never sampled while enough lie inside; a cloud with too
    few inside gets exact copies of the point nearest the centre, never an outside point."""
    gen = torch.Generator().manual_seed(0)
    inside = torch.randn(2, 30, 3, generator=gen, dtype=torch.float64)
    inside = inside / inside.norm(dim=-1, keepdim=True) * torch.rand(2, 30, 1, generator=gen)
    outside = torch.randn(2, 10, 3, generator=gen, dtype=torch.float64)
    outside = 5.0 * outside / outside.norm(dim=-1, keepdim=True)
    points = torch.cat([outside[:, :3], inside, outside[:, 3:]], dim=1)  # outside first, too
    idx = crop_and_sample(points, 2.0, 20)
    assert bool(((idx >= 3) & (idx < 33)).all()) and all(len(set(i.tolist())) == 20 for i in idx)
    assert crop_and_sample(points, 0.0, 40).sort(dim=1).values.equal(torch.arange(40).expand(2, 40))
    few = crop_and_sample(points, 2.0, 35)  # 30 inside: 5 copies of the nearest point
    assert bool(((few >= 3) & (few < 33)).all())
    nearest = points.norm(dim=-1).argmin(dim=1)
    assert all(int((i == n).sum()) == 6 for i, n in zip(few, nearest))


@pytest.mark.parametrize("group", ["se3", "sim3"])
def test_training_reads_random_input_subsets_that_move_with_the_scene(store, group):
    """In training each step reads another random subset of the observed cloud (so farthest-
    point sampling sees another cloud); the draw ignores the coordinates, so with the same seed
    the canonical points of g·obs are those of obs rotated by R. Evaluation reads the evenly
    spaced subset every time."""
    policy = _policy(store, input_points=30)  # the store's clouds have 40 points
    obs, _ = _batch(policy, store)
    world = obs["obs/point_cloud"][:, -1]  # (b, 40, 3)

    def cloud_points(o, seed):
        torch.manual_seed(seed)
        scene = policy.embedding(*_embedding_args(policy, o))
        v = policy.config.virtual_points
        return scene, scene.to_world(scene.xyz[:, v:])  # (b, 24, 3) world

    policy.train()
    (s1, p1), (_, p2) = cloud_points(obs, 1), cloud_points(obs, 2)
    assert not torch.equal(p1, p2), "two training steps read the same points"
    for p in (p1, p2):  # every read point is an observed one
        gap = (p[:, :, None] - world[:, None]).norm(dim=-1).min(dim=-1).values  # (b, 24)
        assert float(gap.max()) < 1e-12
    g = random_group_elements(group, 1, seed=3)[0]
    s_moved, _ = cloud_points(transform_obs(g, obs), 1)
    torch.testing.assert_close(s_moved.xyz, s1.xyz @ g.rotation.T, rtol=0, atol=1e-12)
    policy.eval()
    (_, e1), (_, e2) = cloud_points(obs, 1), cloud_points(obs, 2)
    torch.testing.assert_close(e1, e2, rtol=0, atol=0)


@pytest.mark.parametrize("group", ["se3", "sim3"])
def test_a_regular_float32_cloud_samples_the_same_points_when_moved(store, group, monkeypatch):
    """A cloud on a regular grid (as ray-cast cameras give), observed in float32 before and
    after g: the first level's points are the same ones (ties within float32's rounding go to
    the lowest index). With float64's tolerance on the promoted float32 points they are not."""
    policy = _policy(store)
    obs, _ = _batch(policy, store, dtype=torch.float32)
    b = obs["obs/point_cloud"].shape[0]
    u = torch.arange(8, dtype=torch.float64) * 0.02
    grid = torch.stack(torch.meshgrid(u[:5], u, 0 * u[:1], indexing="ij"), -1).reshape(40, 3)
    obs["obs/point_cloud"] = (grid + 0.1).to(torch.float32).expand(b, 1, 40, 3).contiguous()

    def canonical_points(o):
        return policy.embedding(*_embedding_args(policy, o)[:-1], torch.float32).xyz

    def mismatches():
        bad = 0
        for g in random_group_elements(group, 4, seed=5):
            moved = canonical_points(transform_obs(g, obs))
            bad += int((moved - canonical_points(obs) @ g.rotation.T).abs().max() > 1e-5)
        return bad

    assert mismatches() == 0
    monkeypatch.setattr("equimanip.policies.equact.embed.fps_tie_rtol", lambda dtype: 1e-9)
    assert mismatches() > 0


def _embedding_args(policy, obs):
    o = policy._read_obs(obs)
    return (o["points"], o["agent"], o["gravity"], o["rgb"], o["centroid"], o["spread"],
            policy.ref_spread, torch.float64)  # fmt: skip


def test_save_load_round_trip(policy, store, tmp_path):
    obs, _ = _batch(policy, store, torch.float32)
    save_policy(policy, tmp_path / "ckpt")
    loaded = load_policy(tmp_path / "ckpt", name="equact")
    assert loaded.config == policy.config
    assert loaded.language_table.vocabulary == policy.language_table.vocabulary
    torch.testing.assert_close(loaded.predict_action(obs), policy.predict_action(obs))


def test_dtypes_and_the_controller(policy, store):
    obs, _ = _batch(policy, store)
    assert policy.predict_action(obs).dtype == torch.float64
    obs32 = {k: v.float() if v.is_floating_point() else v for k, v in obs.items()}
    assert policy.predict_action(obs32).dtype == torch.float32
    # scene_scale: ~1 on training scenes, times s under a similarity
    s = policy.scene_scale(obs)
    assert s.shape == (8,) and float((s - 1).abs().max()) < 0.2
    (g,) = random_group_elements("sim3", 1, seed=3)
    torch.testing.assert_close(policy.scene_scale(transform_obs(g, obs)), s * g.scale)
    ctrl = policy.make_controller(seed=0)
    assert isinstance(ctrl, KeyframeController) and ctrl.max_keyframes == 12
    ep = store.episode(1)
    frame = {k: ep[k][0] for k in KEYS}
    action = ctrl.act({**frame, "instruction": store.instructions[1]})
    assert action.shape == (10,) and ctrl.n_predictions == 1
    one = {k: torch.from_numpy(v)[None, None] for k, v in frame.items()}
    expected = policy.predict_action({**one, "instruction": [store.instructions[1]]})[0, 0]
    torch.testing.assert_close(torch.from_numpy(ctrl.keyframes[0]), expected)


def test_config_invariants():
    for kw, match in [
        (dict(horizon=2), "must all be 1"),
        (dict(samples=(30,), channels=(8, 8)), "strictly decrease"),
        (dict(trans_candidates=(8, 4, 3)), "must be odd"),
        (dict(trans_candidates=(99, 3, 3)), "cloud candidates must be <="),
        (dict(grid_frame="camera"), "grid_frame"),
        (dict(rot_grid_level=6), "level"),
        (dict(point_dim=6), "point_rgb"),
        (dict(obs_keys=("point_cloud", "agent_pos", "wrist_rgb")), "observes only"),
        (dict(crop_radius=-1.0), "crop_radius"),
    ]:
        with pytest.raises(ValueError, match=match):
            EquActConfig.tiny(**kw)
    cpu, paper = EquActConfig.cpu(), EquActConfig.paper()
    assert paper.levels == (2051, 512, 128, 32) and paper.rot_grid_size == 36_864
    assert (paper.lmax, paper.mmax, paper.knn_k, paper.rot_lmax, paper.rot_mmax) == (3, 2, 16, 4, 3)
    assert cpu.language.encoder in ("minilm", "learned")  # "auto" resolved when built


# ------------------------------------------------------------------ colour swaps
def test_colour_swaps_permute_words_and_points_together():
    """One permutation per sample maps the instruction's colour words and the points of those
    colours alike; other points keep their colour; the vocabulary is closed under the swaps."""
    palette = {
        "red": (0.85, 0.15, 0.15, 1.0),
        "blue": (0.15, 0.3, 0.85, 1.0),
        "green": (0.15, 0.7, 0.2, 1.0),
    }
    swaps = ColourSwaps(palette)
    assert swap_words("stack the red block on the blue block", (1, 0, 2), swaps.words) == (
        "stack the blue block on the red block"
    )
    assert swap_words("reddish redblue", (1, 0, 2), swaps.words) == "reddish redblue"  # whole words
    vocab = closed_vocabulary(
        ["stack the red block on the blue block", "open the drawer"], swaps.words
    )
    assert len(vocab) == 7 and vocab == tuple(sorted(vocab))  # 6 ordered pairs + the drawer
    start = vocab.index("stack the red block on the blue block")
    rgb = torch.tensor(
        [palette["red"][:3], palette["blue"][:3], (0.5, 0.5, 0.5)], dtype=torch.float32
    )
    rgb = rgb[None, None].expand(64, 1, 3, 3).clone()  # (b, t, n, 3): red, blue, grey points
    ids, out = swaps(
        torch.full((64,), start), rgb, vocab, generator=torch.Generator().manual_seed(0)
    )
    assert len(set(ids.tolist())) == 6  # 64 draws reach every ordered pair
    for i, new in zip(ids.tolist(), out[:, 0]):
        top, bottom = vocab[i].split()[2], vocab[i].split()[6]
        torch.testing.assert_close(new[0], torch.tensor(palette[top][:3]))  # red points -> top
        torch.testing.assert_close(new[1], torch.tensor(palette[bottom][:3]))
        torch.testing.assert_close(new[2], torch.tensor([0.5, 0.5, 0.5]))
    with pytest.raises(ValueError, match="which the language table does not hold"):
        swaps.table(["stack the red block on the blue block"])


def test_colour_swaps_apply_in_training_only():
    """compute_loss in train mode swaps (the batch the network sees has other ids), in eval
    mode not; make_dataset's vocabulary is closed; the config needs point_rgb."""
    instructions = ("lift the red box", "pick up the blue box")
    store = _store(instructions=instructions)
    policy = make_policy(EquActConfig.tiny(obs_keys=KEYS, colour_swaps=True))
    ds = policy.make_dataset(store)
    policy.fit_normalizer(ds)
    n_colours = len(policy.colour_swaps.words)
    assert len(ds.vocabulary) == 2 * n_colours  # each instruction with every colour word
    batch = ds.get_batch(list(range(8)))
    seen = []
    encode = policy.encode

    def spy(b):
        seen.append(b["obs/instruction_id"].clone())
        return encode(b)

    policy.encode = spy
    torch.manual_seed(0)
    policy.train().compute_loss(batch)
    policy.eval().compute_loss(batch)
    assert not torch.equal(seen[0], batch["obs/instruction_id"])
    assert torch.equal(seen[1], batch["obs/instruction_id"])
    with pytest.raises(ValueError, match="colour_swaps=True needs 'point_rgb'"):
        EquActConfig.tiny(obs_keys=("point_cloud", "agent_pos"), colour_swaps=True)
