"""Normalizer: round trip, isotropy (commutes with rotations about the centre), errors."""

from __future__ import annotations

import pytest
import torch

from equimanip.data import Normalizer, make_synthetic_store
from equimanip.geometry import random_rotation_matrix


def _fitted():
    store = make_synthetic_store(None, n_episodes=3, episode_len=16, n_points=32, rgb=True)
    n = Normalizer({"point_cloud": 6, "agent_pos": 13, "action": 10})
    n.fit({k: store[k] for k in ("point_cloud", "agent_pos", "action")})
    return n, store


def test_round_trip_and_ranges():
    n, store = _fitted()
    for k in ("point_cloud", "agent_pos", "action"):
        x = torch.from_numpy(store[k])
        y = n.normalize(k, x)
        torch.testing.assert_close(n.unnormalize(k, y), x, atol=1e-5, rtol=1e-5)
        assert y.abs().max() <= 1.0 + 1e-5  # points in the unit ball, scalars in [-1, 1]
    a = torch.from_numpy(store["action"])
    y = n.normalize("action", a)
    torch.testing.assert_close(y[..., 3:9], a[..., 3:9])  # rotation part unchanged
    torch.testing.assert_close(y[..., 9].abs(), torch.ones_like(y[..., 9]))  # +-1 stays +-1
    ap = torch.from_numpy(store["agent_pos"])
    yo = n.normalize("agent_pos", ap)[..., 12]
    torch.testing.assert_close(torch.stack([yo.min(), yo.max()]), torch.tensor([-1.0, 1.0]))


def test_point_scale_is_isotropic():
    n, store = _fitted()
    for k in ("point_cloud", "agent_pos", "action"):
        s = n.get_stats()[k]["scale"][:3]
        torch.testing.assert_close(s, s[:1].expand(3), rtol=0, atol=0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_normalization_commutes_with_rotation_about_centre(dtype):
    n, store = _fitted()
    n = n.to(dtype)
    x = torch.from_numpy(store["point_cloud"][:4, :, :3]).to(dtype)  # (t, n, 3)
    c = n.get_stats()["point_cloud"]["offset"][:3].to(dtype)
    R = random_rotation_matrix(generator=torch.Generator().manual_seed(0), dtype=dtype)
    rotated = (x - c) @ R.T + c
    pc = n.layouts["point_cloud"]
    assert pc[0] == ("point", 3)
    norm = lambda p: n.normalize("point_cloud", torch.cat([p, torch.zeros_like(p)], -1))[..., :3]
    tol = {torch.float64: 1e-12, torch.float32: 1e-5}[dtype]
    torch.testing.assert_close(norm(rotated), norm(x) @ R.T, atol=tol, rtol=tol)


def test_per_axis_scale_is_refused():
    n, _ = _fitted()
    stats = n.get_stats()
    stats["action"]["scale"][:3] = torch.tensor([0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="isotropic"):
        n.set_stats({"action": stats["action"]})


def test_stats_travel_in_state_dict():
    n, store = _fitted()
    fresh = Normalizer({"point_cloud": 6, "agent_pos": 13, "action": 10})
    with pytest.raises(ValueError, match=r"statistic for key 'action' is missing"):
        fresh.normalize("action", torch.zeros(2, 10))
    fresh.load_state_dict(n.state_dict())
    x = torch.from_numpy(store["action"])
    torch.testing.assert_close(fresh.normalize("action", x), n.normalize("action", x))
    other = Normalizer({"action": 10}).set_stats({"action": n.get_stats()["action"]})
    torch.testing.assert_close(other.normalize("action", x), n.normalize("action", x))


def test_errors():
    n, _ = _fitted()
    bad = torch.zeros(2, 16, 10)
    bad[1, 3, 4] = float("nan")
    with pytest.raises(ValueError, match=r"NaN in batch key 'action'"):
        n.normalize("action", bad)
    with pytest.raises(ValueError, match=r"no key 'wrist_rgb'"):
        n.normalize("wrist_rgb", torch.zeros(1, 3))
    with pytest.raises(ValueError, match=r"expects last dim 13"):
        n.normalize("agent_pos", torch.zeros(1, 10))
    with pytest.raises(ValueError, match=r"no data for key 'action'"):
        Normalizer({"action": 10}).fit({"agent_pos": torch.zeros(3, 13)})
    with pytest.raises(ValueError, match=r"unknown kind='polar'"):
        Normalizer({"x": [("polar", 3)]})


def test_image_kind_needs_no_fit():
    n = Normalizer({"wrist_rgb": 3})
    img = torch.tensor([[0, 255, 127]], dtype=torch.uint8)
    torch.testing.assert_close(
        n.normalize("wrist_rgb", img), torch.tensor([[-1.0, 1.0, 127 / 127.5 - 1]])
    )


def test_isotropic_normalization_is_rotation_equivariant_and_per_axis_is_not():
    from equimanip.testing import Vector, assert_equivariant

    n, store = _fitted()
    st = n.get_stats()["action"]
    c, s = st["offset"][:3], st["scale"][:3]

    def pos_part(y):  # y (b, 3): position relative to the centre -> normalized position
        a = torch.zeros(*y.shape[:-1], 10, dtype=y.dtype)
        a[..., :3] = y + c.to(y.dtype)
        return n.normalize("action", a)[..., :3]

    y = torch.randn(5, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert_equivariant(pos_part, (y,), Vector(), Vector(), group="so3")
    per_axis = s * torch.tensor([1.0, 0.5, 2.0])  # what per-axis min-max would give
    with pytest.raises(AssertionError):
        assert_equivariant(
            lambda v: v / per_axis.to(v.dtype), (y,), Vector(), Vector(), group="so3"
        )


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")])
@pytest.mark.parametrize("key", ["point_cloud", "agent_pos", "action"])
def test_fit_refuses_non_finite_data_naming_the_key(key, bad):
    """An inf in a point cloud used to pass fit and end as `loss is nan at step 1`."""
    store = make_synthetic_store(None, n_episodes=2, episode_len=8, n_points=16)
    arrays = {k: torch.from_numpy(store[k].copy()) for k in ("point_cloud", "agent_pos", "action")}
    arrays[key].view(-1)[5] = bad
    n = Normalizer({"point_cloud": 3, "agent_pos": 13, "action": 10})
    word = "NaN" if bad != bad else "inf"
    with pytest.raises(ValueError, match=rf"Normalizer.fit: {word} in data for key {key!r}"):
        n.fit(arrays)
    assert not n.get_stats()  # nothing half-fitted


def test_normalize_refuses_inf_naming_the_key():
    n, _ = _fitted()
    bad = torch.zeros(2, 16, 10)
    bad[0, 1, 2] = float("inf")
    with pytest.raises(ValueError, match=r"inf in batch key 'action'"):
        n.normalize("action", bad)
