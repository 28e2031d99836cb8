"""The tilt setting seen by each equivariant family: a policy blind to gravity acts on a tilted
workspace exactly as g·(its canonical action), a policy that observes gravity does not.

The observations come from the benchmark itself (pick_place, one seed, canonical and "tilt:20",
float64 as a robot would pass them): the tilted scene's cloud and gripper pose are replaced by
g·(canonical ones) — the simulator gives them to the measured at-rest motion and ~1e-7 m
(tests/envs/test_tilt.py), and a randomly initialised sampler turns 1e-7 input differences into
~1e-4 output differences, which would hide the check — while its gravity (world -z, not turned),
colours and instruction are the tilted scene's own.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _policy_helpers import tiny_store

from equimanip.data import ReplayStore
from equimanip.data.synthetic import make_synthetic_episodes
from equimanip.envs import make
from equimanip.policies import config_class, make_policy

TASK, SEED, TILT = "pick_place", 3, "tilt:20"
GRAVITY_BLIND = {
    "equibot": ("point_cloud", "agent_pos"),
    "e3flow": ("point_cloud", "agent_pos"),
    "sdp": ("point_cloud", "agent_pos"),
    "equact": ("point_cloud", "agent_pos", "point_rgb"),
}


@pytest.fixture(scope="module")
def scenes():
    """(canonical first obs, tilted first obs with its cloud set to g·canonical cloud, g)."""
    out = {}
    for rgb, gravity_obs in ((False, "world"), (True, "world"), ("workspace", "workspace")):
        kw = dict(n_points=64, point_rgb=bool(rgb), gravity_obs=gravity_obs)
        can = make(TASK, "canonical", seed=SEED, **kw)
        tilt = make(TASK, TILT, seed=SEED, **kw)
        oc, _ = can.reset(seed=SEED)
        ot, _ = tilt.reset(seed=SEED)
        g = tilt.transform
        oc = {k: v.astype(np.float64) if _is_float(v) else v for k, v in oc.items()}
        ot = {k: v.astype(np.float64) if _is_float(v) else v for k, v in ot.items()}
        a = oc["agent_pos"]
        ot["point_cloud"] = g.point(oc["point_cloud"])
        ot["agent_pos"] = np.concatenate(
            [g.point(a[:3]), (g.R @ a[3:12].reshape(3, 3)).ravel(), a[12:]]
        )
        out[rgb] = (oc, ot, g)
    return out


def _is_float(v) -> bool:
    return isinstance(v, np.ndarray) and v.dtype.kind == "f"


def _act(policy, obs: dict) -> np.ndarray:
    """The first action of the chunk (or the keyframe) for one frame, as the controllers
    batch it (the frame repeated over the history), float64 observations, a fixed seed."""
    t = int(getattr(policy.config, "n_obs_steps", 1))
    batch = {
        k: torch.from_numpy(np.asarray(obs[k]))[None, None].expand(1, t, *np.shape(obs[k]))
        for k in policy.config.obs_keys
    }
    batch["instruction"] = [obs["instruction"]]
    with torch.no_grad():
        out = policy.predict_action(batch, generator=torch.Generator().manual_seed(5))
    return out[0, 0].double().numpy()


def _fitted(name: str, obs_keys: tuple[str, ...], instruction: str):
    torch.manual_seed(0)
    cfg = config_class(name).tiny(obs_keys=obs_keys)
    policy = make_policy(cfg)
    if name == "equact":  # a keyframe store with colours and the scene's instruction
        eps, meta = make_synthetic_episodes(2, 20, 40, rgb=True, seed=0)
        for e in eps:
            e["point_rgb"] = e["point_cloud"][..., 3:].copy()
            e["point_cloud"] = e["point_cloud"][..., :3].copy()
        meta["instructions"] = [instruction, "lift the box"]
        policy.fit_normalizer(policy.make_dataset(ReplayStore.from_episodes(eps, meta)))
    else:
        policy.fit_normalizer(tiny_store())
    return policy.float().eval()


def _back(g, a: np.ndarray) -> np.ndarray:
    """g⁻¹ · a world action (10,): position, the two rotation columns, the finger command."""
    a = a.astype(np.float64)
    return np.concatenate([g.inv_point(a[:3]), g.R.T @ a[3:6], g.R.T @ a[6:9], a[9:]])


def _tilt_error(name: str, obs_keys: tuple[str, ...], scenes, which=None) -> float:
    oc, ot, g = scenes["point_rgb" in obs_keys if which is None else which]
    policy = _fitted(name, obs_keys, oc["instruction"])
    a, b = _act(policy, oc), _act(policy, ot)
    assert np.all(np.isfinite(a)) and np.abs(a).max() > 0, a
    return float(np.abs(_back(g, b) - a).max() / np.abs(a).max())


@pytest.mark.parametrize("name", sorted(GRAVITY_BLIND))
def test_gravity_blind_policy_follows_the_tilt_exactly(name, scenes):
    """Without the gravity input, the first action in the tilted workspace is g·(the canonical
    one) to 1e-5 (float32), although the observed gravity did not turn."""
    oc, ot, g = scenes[False]
    down = np.array([0.0, 0.0, -1.0], np.float32)
    assert np.allclose(ot["gravity"], down) and not np.allclose(g.R @ down, down, atol=0.1)
    err = _tilt_error(name, GRAVITY_BLIND[name], scenes)
    assert err <= 1e-5, (name, err)


@pytest.mark.parametrize("name", sorted(GRAVITY_BLIND))
def test_policy_that_observes_gravity_does_not_follow_the_tilt(name, scenes):
    """The same check fails when the policy reads gravity: in the tilt setting its input is not
    g·(canonical input), so no guarantee holds (why every family can run without it)."""
    keys = ("point_cloud", "agent_pos", "gravity") + (("point_rgb",) if name == "equact" else ())
    err = _tilt_error(name, keys, scenes)
    assert err > 1e-3, (name, err)


@pytest.mark.parametrize("name", ["equibot", "e3flow", "equact"])
def test_gravity_read_as_the_workspace_down_axis_follows_the_tilt(name, scenes):
    """With ``gravity_obs="workspace"`` the gravity input is the workspace's down axis (what a
    robot's base frame gives): g·(canonical gravity) in the tilt setting too, so a policy that
    reads it keeps the guarantee (the cloud and the proprio as in the tests above)."""
    oc, ot, g = scenes["workspace"]
    assert np.allclose(ot["gravity"], g.R @ np.array([0.0, 0.0, -1.0]), atol=1e-7)
    assert np.allclose(oc["gravity"], [0.0, 0.0, -1.0])
    keys = ("point_cloud", "agent_pos", "gravity")
    if name == "equact":
        keys += ("point_rgb",)
        oc_rgb, ot_rgb, _ = scenes[True]
        oc, ot = {**oc, "point_rgb": oc_rgb["point_rgb"]}, {**ot, "point_rgb": ot_rgb["point_rgb"]}
        scenes = {**scenes, "workspace": (oc, ot, g)}
    err = _tilt_error(name, keys, scenes, which="workspace")
    assert err <= 1e-5, (name, err)
