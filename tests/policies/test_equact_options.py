"""EquAct's ablations and the authors' recipe as options: FiLM instead of iFiLM (still
equivariant), world-axis inputs ("no equ.": not), the soft translation label, the rotation
loss's weight, and rotation augmentation (a true turn of the scene and its keyframe)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from test_equact import KEYS, _batch, _policy, _store

from equimanip.nn import GraphAttentionBlock, iFiLM
from equimanip.policies.components.augment import augment_rotations, random_tilt_yaw
from equimanip.policies.equact import EquActConfig
from equimanip.policies.equivariance import policy_equivariance_error
from equimanip.testing import SH, Point, assert_equivariant


@pytest.fixture(scope="module")
def store():
    return _store()


def test_film_modulates_the_invariant_part_only():
    torch.manual_seed(0)
    film = iFiLM(2, 4, 6, scalars_only=True)
    torch.nn.init.normal_(film.mlp[-1].weight)
    x, cond = torch.randn(3, 5, 9, 4), torch.randn(3, 1, 6)
    y = film(x, cond)
    torch.testing.assert_close(y[..., 1:, :], x[..., 1:, :], rtol=0, atol=0)
    assert (y[..., 0, :] - x[..., 0, :]).abs().max() > 1e-2
    # iFiLM scales every degree: the same weights' shape differs, and l > 0 changes
    ifilm = iFiLM(2, 4, 6)
    torch.nn.init.normal_(ifilm.mlp[-1].weight)
    assert (ifilm(x, cond)[..., 1:, :] - x[..., 1:, :]).abs().max() > 1e-2
    with pytest.raises(ValueError, match="film='none'"):
        GraphAttentionBlock(1, 1, 4, heads=1, cond_dim=3, film="none")


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_film_block_stays_equivariant(dtype):
    torch.manual_seed(1)
    block = GraphAttentionBlock(2, 1, 8, heads=2, k=4, cond_dim=5, ffn_activation="gate",
                                film="film")  # fmt: skip
    for p in block.ffn_film.mlp[-1].parameters():
        torch.nn.init.normal_(p, std=0.3)
    xyz, feat, cond = torch.randn(1, 12, 3), torch.randn(1, 12, 9, 8), torch.randn(1, 5)

    def fn(xyz, feat):
        return block.to(xyz.dtype)(xyz, feat, xyz, feat, cond=cond.to(xyz.dtype))

    assert_equivariant(fn, (xyz, feat), (Point(), SH(2)), SH(2), group="se3", dtypes=(dtype,))


def test_film_equact_is_equivariant_and_world_axes_is_not(store):
    film = _policy(store, film="film")
    obs, _ = _batch(film, store)
    err = policy_equivariance_error(film.double(), obs, group="sim3", n_elements=2)
    assert err.ok(1e-9, 1e-9), err
    blind = _policy(store, world_axes=True, grid_frame="world")
    assert blind.embedding.c_in == _policy(store).embedding.c_in + 3
    err = policy_equivariance_error(blind.double(), obs, group="se3", n_elements=2)
    assert err.relative > 1e-2 and not err.ok(1e-5, 1e-4), err


def test_soft_label_is_the_boltzmann_label_and_weights_scale_the_loss(store, monkeypatch):
    torch.manual_seed(0)
    nearest = _policy(store, random_input_points=False).train()  # the same scene every call
    _, batch = _batch(nearest, store)
    seen = {}
    forward = type(nearest.translation).forward

    def spy(self, levels, xyz, feat, cands, cond):
        out = forward(self, levels, xyz, feat, cands, cond)
        seen.update(cands=cands, scores=out[0])
        return out

    monkeypatch.setattr(type(nearest.translation), "forward", spy)

    def loss(policy):
        return policy.compute_loss(batch)[1]

    def twin(**kw):
        p = _policy(store, random_input_points=False, **kw).train()
        p.load_state_dict(nearest.state_dict())
        return p

    m0 = loss(nearest)
    torch.testing.assert_close(loss(twin(trans_label="soft", trans_label_temp=1e-7)), m0)
    temp = 0.05
    m1 = loss(twin(trans_label="soft", trans_label_temp=temp))
    scene, _, _ = nearest.encode(batch)
    goal = scene.to_canonical(batch["action"][:, :, :3])[:, 0]
    soft_minus_hard = 0.0
    for s, q in zip(seen["scores"], seen["cands"]):
        d = (q - goal[:, None]).norm(dim=-1)
        p = torch.softmax(-d / temp, dim=-1).to(s.dtype)
        soft_minus_hard += F.cross_entropy(s, p) - F.cross_entropy(s, d.argmin(dim=1))
    torch.testing.assert_close(m1["loss_trans"] - m0["loss_trans"], soft_minus_hard)
    assert abs(float(soft_minus_hard.detach())) > 1e-4
    m2 = loss(twin(rot_loss_weight=10.0))
    torch.testing.assert_close(m2["loss"], m0["loss_trans"] + 10 * m0["loss_rot"] + m0["loss_open"])


def test_augmentation_turns_scene_and_keyframe_together(store):
    """An exactly equivariant policy (in eval mode: no random subsets) has the same loss on
    the turned batch: the augmentation is a rotation of the whole scene, keyframe included
    (float64, to rounding; without the offset, whose per-axis smooth L1 reads the axes)."""
    policy = _policy(store, trans_offset=False).double()
    _, batch = _batch(policy, store)
    a = batch["action"][:, 0]
    turned, a2 = augment_rotations(batch, a, 10.0, 45.0, generator=torch.Generator().manual_seed(0))
    assert (turned["obs/point_cloud"] - batch["obs/point_cloud"]).abs().max() > 1e-2
    same = {**turned, "action": a2[:, None]}
    torch.testing.assert_close(policy.compute_loss(same)[0], policy.compute_loss(batch)[0])
    still, a3 = augment_rotations(batch, a, 0.0, 0.0)
    torch.testing.assert_close(still["obs/point_cloud"], batch["obs/point_cloud"])
    torch.testing.assert_close(a3, a)
    r = random_tilt_yaw(500, 5.0, 45.0, generator=torch.Generator().manual_seed(1))
    tilt = torch.rad2deg(torch.acos(r[:, 2, 2].clamp(-1, 1)))
    yaw = torch.rad2deg(torch.atan2(r[:, 1, 0], r[:, 0, 0])).abs()
    assert float(tilt.max()) <= 5.0 * 2**0.5 + 1e-6 and float(yaw.max()) > 40


def test_options_refuse_bad_values_by_name():
    for kw, needle in [
        (dict(film="films"), "film"),
        (dict(trans_label="hard"), "trans_label"),
        (dict(trans_label_temp=0.0), "trans_label_temp"),
        (dict(rot_loss_weight=-1.0), "rot_loss_weight"),
        (dict(augment_yaw_deg=270.0), "augment_yaw_deg"),
        (dict(world_axes=1), "world_axes"),
    ]:
        with pytest.raises(ValueError, match=needle):
            EquActConfig.tiny(obs_keys=KEYS, **kw)
