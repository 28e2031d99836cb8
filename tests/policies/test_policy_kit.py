"""The families' shared kit: chunk layout and rotation, sampling in the gripper frame, the fit
scaffold, input checks and the controllers' frame helpers (policies/components)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from equimanip.data.normalizer import Normalizer
from equimanip.geometry import random_rotation_matrix
from equimanip.policies.components import FlowConfig, FlowSampler
from equimanip.policies.components.canon import ACTION_COMPONENTS, normalizer_layout
from equimanip.policies.components.chunks import (
    flat_chunk,
    from_canonical,
    initial_noise,
    latest_gripper_frame,
    rotate_chunk,
    sample_in_frame,
    to_canonical,
    unflat_chunk,
)
from equimanip.policies.components.fitting import (
    FIT_MAX_FRAMES,
    check_fit_cloud,
    check_fit_width,
    fit_canonical_normalizer,
    fit_steps,
    fit_store,
)
from equimanip.policies.components.inputs import observation, unit_gravity
from equimanip.policies.components.rollout import frame_tensors, predict_in_eval_mode


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_flat_unflat_round_trip_and_rotation():
    x = torch.randn(2, 5, 10, generator=_gen(), dtype=torch.float64)
    vec, sca = unflat_chunk(x)
    assert vec.shape == (2, 5, 3, 3) and sca.shape == (2, 5, 1)
    assert torch.equal(flat_chunk(vec, sca), x)
    r = random_rotation_matrix(2, generator=_gen(1), dtype=torch.float64)
    y = rotate_chunk(x, r)
    assert torch.equal(y[..., 9:], x[..., 9:])  # the finger is a scalar
    torch.testing.assert_close(unflat_chunk(y)[0], torch.einsum("bij,bhkj->bhki", r, vec))
    torch.testing.assert_close(rotate_chunk(y, r.transpose(1, 2)), x)


def test_latest_gripper_frame_is_the_latest_rotation():
    r = random_rotation_matrix(3, 2, generator=_gen(), dtype=torch.float64)  # (b, t, 3, 3)
    vec = torch.stack([torch.randn(3, 2, 3, dtype=torch.float64), r[..., 0], r[..., 1]], dim=-2)
    torch.testing.assert_close(latest_gripper_frame(vec), r[:, -1])


def test_sample_in_frame_maps_a_rotated_scene_to_the_rotated_sample():
    """A network equivariant by construction (the rotated scene's network is the conjugate)
    and frame g Q: the same noise seed gives g times the sample, exactly (float64)."""
    b, h = 3, 4
    w = torch.randn(b, 1, 10, generator=_gen(2), dtype=torch.float64)
    q = random_rotation_matrix(b, generator=_gen(3), dtype=torch.float64)
    g = random_rotation_matrix(b, generator=_gen(4), dtype=torch.float64)

    def net(x, t):  # a non-linear, non-equivariant field in the canonical frame
        return torch.tanh(x + w) * (1.0 + t[:, None, None])

    def net_moved(x, t):
        return rotate_chunk(net(rotate_chunk(x, g.transpose(1, 2)), t), g)

    flow = FlowSampler(FlowConfig(num_inference_steps=3))
    kw = dict(device="cpu", dtype=torch.float64)
    a = sample_in_frame(flow.sample, net, q, (b, h, 10), generator=_gen(5), **kw)
    moved = sample_in_frame(flow.sample, net_moved, g @ q, (b, h, 10), generator=_gen(5), **kw)
    torch.testing.assert_close(moved, rotate_chunk(a, g), rtol=0, atol=1e-12)


def test_canonical_round_trip():
    norm = Normalizer({"a": normalizer_layout(ACTION_COMPONENTS)})
    a = torch.randn(6, 4, 10, generator=_gen(), dtype=torch.float64)
    centre = torch.randn(6, 3, dtype=torch.float64)
    scale = torch.rand(6, dtype=torch.float64) + 0.5
    norm.fit({"a": flat_chunk(*unflat_chunk(a))})
    x = to_canonical(a, ACTION_COMPONENTS, norm, "a", centre, scale, torch.float64)
    torch.testing.assert_close(from_canonical(x, norm, "a", centre, scale, 10), a)


def test_initial_noise():
    x = initial_noise((2, 3), None, generator=_gen(), device="cpu", dtype=torch.float64, who="S")
    assert torch.equal(x, torch.randn((2, 3), generator=_gen(), dtype=torch.float64))
    given = torch.ones(2, 3)
    y = initial_noise((2, 3), given, generator=None, device=None, dtype=torch.float32, who="S")
    assert torch.equal(y, given) and y is not given
    with pytest.raises(ValueError, match=r"S: noise shape \(2, 4\)"):
        initial_noise((2, 3), torch.ones(2, 4), generator=None, device=None, dtype=None, who="S")


def test_fit_steps():
    assert np.array_equal(fit_steps(10), np.arange(10))
    steps = fit_steps(10_001)
    assert len(steps) == FIT_MAX_FRAMES and steps[0] == 0 and steps[-1] == 10_000
    assert np.all(np.diff(steps) > 0)
    f32 = fit_steps(10_001, float32_grid=True)
    assert np.array_equal(f32, torch.linspace(0, 10_000, FIT_MAX_FRAMES).round().long().numpy())


def test_fit_checks_name_the_policy_and_key():
    with pytest.raises(ValueError, match="policy 'p' needs key 'action', which the dataset"):
        fit_store({"point_cloud": 0}, ("point_cloud", "action"), "p")
    store = {"action": 1}
    assert fit_store(type("D", (), {"store": store})(), ("action",), "p") is store
    with pytest.raises(ValueError, match=r"'agent_pos' of width 13.*\(8, 12\)"):
        check_fit_width(torch.zeros(8, 12), "agent_pos", 13, "p")
    with pytest.raises(ValueError, match="width 13"):
        check_fit_width(torch.zeros(2, 8, 13), "agent_pos", 13, "p")  # leading dims refused
    check_fit_width(torch.zeros(2, 8, 13), "agent_pos", 13, "p", leading=True)
    with pytest.raises(ValueError, match="'point_cloud' of shape"):
        check_fit_cloud(torch.zeros(8, 5, 2), "p")
    check_fit_cloud(torch.zeros(2, 8, 5, 3), "p", leading=True)


def test_fit_canonical_normalizer_widens_the_positions_only():
    layout = normalizer_layout(ACTION_COMPONENTS)
    x = torch.randn(50, 10, generator=_gen(), dtype=torch.float64)
    plain, wide = Normalizer({"a": layout}), Normalizer({"a": layout})
    plain.fit({"a": x})
    fit_canonical_normalizer(wide, {"a": x}, 1.5)
    s0, s1 = plain.get_stats()["a"]["scale"], wide.get_stats()["a"]["scale"]
    i = 0
    for kind, width in layout:
        factor = 1.5 if kind == "vector" else 1.0
        torch.testing.assert_close(
            torch.as_tensor(s1[i : i + width]), factor * torch.as_tensor(s0[i : i + width])
        )
        i += width


def test_unit_gravity():
    g = torch.tensor([[0.0, 0.0, -9.81]], dtype=torch.float64)
    assert torch.equal(unit_gravity(g), torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64))
    with pytest.raises(ValueError, match="'gravity' has a zero vector"):
        unit_gravity(torch.zeros(2, 3))


def test_frame_tensors_and_eval_mode_prediction():
    class Stub(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("x", torch.zeros(1))

        def predict_action(self, batch, generator=None):
            assert not self.training and not torch.is_grad_enabled()
            return batch["a"] * 2

    stub = Stub().train()
    frame = frame_tensors({"a": np.ones(3), "b": np.arange(2), "c": 0}, ("a", "b"), stub, "Who")
    assert frame["a"].dtype == torch.float32 and frame["b"].dtype == torch.int64
    assert set(frame) == {"a", "b"}
    with pytest.raises(ValueError, match="Who: observation lacks key 'z'"):
        frame_tensors({"a": 1.0}, ("z",), stub, "Who")
    assert torch.equal(predict_in_eval_mode(stub, frame, None), 2 * frame["a"])
    assert stub.training  # restored


def test_observation_checks_name_the_key():
    x = torch.zeros(2, 1, 5, 3)
    obs = {"obs/point_cloud": x, "img": torch.zeros(2, 1, 4, 4, 3, dtype=torch.uint8)}
    assert observation(obs, "point_cloud", "p", n_steps=1, b=2, width=3) is x
    with pytest.raises(ValueError, match=r"policy 'p' needs observation key 'gravity'.*\(hint\)"):
        observation(obs, "gravity", "p", n_steps=1, hint=" (hint)")
    with pytest.raises(ValueError, match="one observation step"):
        observation({"point_cloud": x.expand(2, 2, 5, 3)}, "point_cloud", "p", n_steps=1)
    with pytest.raises(ValueError, match=r"n_obs_steps=2, \.\.\.\); got shape \(2, 1, 5, 3\)"):
        observation(obs, "point_cloud", "p", n_steps=2)
    with pytest.raises(ValueError, match=r"\(b=3, n_obs_steps=1"):
        observation(obs, "point_cloud", "p", n_steps=1, b=3)
    with pytest.raises(ValueError, match="last dimension 6"):
        observation(obs, "point_cloud", "p", n_steps=1, width=6)
    with pytest.raises(ValueError, match="'img' must be float"):
        observation(obs, "img", "p", n_steps=1)
    assert observation(obs, "img", "p", n_steps=1, integer_ok=True).dtype == torch.uint8
    with pytest.raises(ValueError, match="must be a torch.Tensor"):
        observation({"a": np.zeros((2, 1, 3))}, "a", "p", n_steps=1)
    nan = torch.full((2, 1, 3), float("nan"))
    with pytest.raises(ValueError, match="NaN in batch key 'a'"):
        observation({"a": nan}, "a", "p", n_steps=1)
    assert observation({"a": nan}, "a", "p", n_steps=1, finite=False) is nan
