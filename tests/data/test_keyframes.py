"""Keyframe detection: each rule, scale invariance, scoring, and recovery of the expert's
recorded waypoints on real benchmark episodes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from equimanip.commands.collect import Args, main
from equimanip.data import ReplayStore
from equimanip.data.collect import collect_episode
from equimanip.data.keyframes import (
    KeyframeRule,
    detect_keyframes,
    episode_scale,
    match_keyframes,
    point_spread,
    store_keyframes,
)
from equimanip.envs import make, sample_transform
from equimanip.geometry import Sim3

R_DOWN = np.diag([1.0, -1.0, -1.0])


def _episode(positions, grip, rot=None):
    """agent_pos following the commanded positions with a one-step lag (like the benchmark's
    hand), actions = the commanded positions, ``rot`` (T, 3, 3) or pointing down."""
    p = np.asarray(positions, np.float64)
    T = len(p)
    R = np.repeat(R_DOWN[None], T, 0) if rot is None else np.asarray(rot)
    action = np.concatenate([p, R[:, :, 0], R[:, :, 1], np.asarray(grip, float)[:, None]], 1)
    lagged = np.concatenate([p[:1], p[:-1]])
    agent_pos = np.concatenate([lagged, R.reshape(T, 9), np.ones((T, 1))], 1)
    return agent_pos, action


def _line(a, b, n):
    return np.linspace(a, b, n + 1)[1:]


def _pick_episode():
    """Approach (10 steps), descend (5), close (hold 3), lift (5): waypoints at 9, 14, 15."""
    start, above, grasp = np.array([0.0, 0, 0.3]), np.array([0.2, 0.1, 0.1]), [0.2, 0.1, 0.02]
    p = np.concatenate(
        [[start], _line(start, above, 9), _line(above, grasp, 5), [grasp] * 4,
         _line(grasp, above, 5)]
    )  # fmt: skip
    grip = np.where(np.arange(len(p)) >= 15, 1.0, -1.0)
    return _episode(p, grip)


def test_gripper_rest_and_final_step_rules():
    agent_pos, action = _pick_episode()  # T = 24
    scale = 0.3
    only_grip = KeyframeRule(rest_speed=0.0, final_step=False)
    # the command closes at 15: 14 (the pose it closes at) and 15 (the close)
    np.testing.assert_array_equal(
        detect_keyframes(agent_pos, action, scale=scale, rule=only_grip), [14, 15]
    )
    # the hold: the hand (one step behind) is first still at observation 15 (= 16 = ... = 19):
    # a_14 brought it there
    only_rest = KeyframeRule(gripper=False, final_step=False)
    np.testing.assert_array_equal(
        detect_keyframes(agent_pos, action, scale=scale, rule=only_rest), [14]
    )
    # a longer required rest: its 4 still steps count, 5 would not
    longer = KeyframeRule(gripper=False, final_step=False, min_rest=4)
    np.testing.assert_array_equal(
        detect_keyframes(agent_pos, action, scale=scale, rule=longer), [14]
    )
    longest = KeyframeRule(gripper=False, final_step=False, min_rest=5)
    assert detect_keyframes(agent_pos, action, scale=scale, rule=longest).size == 0
    np.testing.assert_array_equal(detect_keyframes(agent_pos, action, scale=scale), [14, 15, 23])
    # corners: the approach waypoint (9, direction change) and the arrival (14) are found too
    corners = KeyframeRule(corners=0.1)
    np.testing.assert_array_equal(
        detect_keyframes(agent_pos, action, scale=scale, rule=corners), [9, 14, 15, 23]
    )


def test_a_rest_from_the_start_is_not_a_keyframe():
    p = np.concatenate([[[0.0, 0, 0.3]] * 4, _line([0.0, 0, 0.3], [0.1, 0, 0.3], 6)])
    agent_pos, action = _episode(p, -np.ones(len(p)))
    rule = KeyframeRule(gripper=False, final_step=False)
    assert detect_keyframes(agent_pos, action, scale=0.3, rule=rule).size == 0


def test_rotation_corners_along_a_geodesic():
    # a constant-rate rotation (its 6-D difference rotates each step) then a stop: one corner
    ang = np.concatenate([np.linspace(0.0, 1.0, 11), [1.0] * 4])
    rot = np.stack(
        [np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]) for a in ang]
    )
    agent_pos, action = _episode(np.zeros((len(ang), 3)) + 0.1, -np.ones(len(ang)), rot=rot)
    rule = KeyframeRule(gripper=False, rest_speed=0.0, final_step=False, corners=0.1)
    np.testing.assert_array_equal(detect_keyframes(agent_pos, action, scale=0.3, rule=rule), [10])


def _speeds_episode():
    """Fast (26 mm a step), slow (4 mm: not a rest), fast, crawling (1.5 mm: a rest), fast."""
    x = np.cumsum([0.0] + [0.026] * 10 + [0.004] * 5 + [0.026] * 5 + [0.0015] * 4 + [0.026] * 5)
    return _episode(np.stack([x, 0 * x, 0 * x], 1), -np.ones(len(x)))


@pytest.mark.parametrize("s", [0.5, 2.0])
def test_same_keyframes_in_a_moved_and_scaled_scene(s):
    """Thresholds are relative to the scene's spread: g·episode, g in SIM(3), gives the same
    keyframes. A rest threshold in metres would not: the slow 4 mm steps become a rest at
    s = 0.5, the crawl stops being one at s = 2."""
    cloud = np.random.default_rng(0).uniform(-0.3, 0.3, (64, 3))
    rest_3mm = KeyframeRule(rest_speed=0.003 / point_spread(cloud))
    rules = (KeyframeRule(), KeyframeRule(corners=0.1), KeyframeRule(gripper=False), rest_3mm)
    g = Sim3.random(translation_range=1.0, generator=torch.Generator().manual_seed(3))
    g = Sim3(g.rotation, g.translation, torch.tensor(s, dtype=torch.float64))
    moved_cloud = g.apply_points(torch.from_numpy(cloud)).numpy()
    np.testing.assert_allclose(point_spread(moved_cloud), s * point_spread(cloud), rtol=1e-9)
    for agent_pos, action in (_pick_episode(), _speeds_episode()):
        moved_pos = g.apply_agent_pos(torch.from_numpy(agent_pos)).numpy().astype(np.float32)
        moved_act = g.apply_action(torch.from_numpy(action)).numpy().astype(np.float32)
        for rule in rules:
            ref = detect_keyframes(agent_pos, action, scale=point_spread(cloud), rule=rule)
            got = detect_keyframes(moved_pos, moved_act, scale=point_spread(moved_cloud), rule=rule)
            np.testing.assert_array_equal(got, ref)
    agent_pos, action = _speeds_episode()
    crawl = detect_keyframes(agent_pos, action, scale=point_spread(cloud), rule=rest_3mm)
    np.testing.assert_array_equal(crawl, [20, 29])  # the crawl's start; the final step
    in_metres = {  # the same 3 mm threshold with the scale held at the canonical one
        f: detect_keyframes(agent_pos * f, action * f, scale=point_spread(cloud), rule=rest_3mm)
        for f in (0.5, 2.0)
    }
    np.testing.assert_array_equal(in_metres[0.5], [10, 20, 29])  # slow steps: a false rest
    np.testing.assert_array_equal(in_metres[2.0], [29])  # the crawl is missed


def test_match_keyframes_is_one_to_one_within_the_tolerance():
    score = match_keyframes([[3, 4, 10], [5]], [[4, 12], [9]], tolerance=1)
    # 4 matches 4 (3 may not match it too); 10 is 2 from 12; 5 is 4 from 9
    assert (score.matched, score.detected, score.recorded) == (1, 4, 3)
    assert score.precision == 0.25 and score.recall == pytest.approx(1 / 3)
    assert match_keyframes([[3, 4, 10], [5]], [[4, 12], [9]], tolerance=2).matched == 2
    with pytest.raises(ValueError, match="2 detected episodes vs 1 recorded"):
        match_keyframes([[1], [2]], [[1]])


def test_bad_input_is_named():
    agent_pos, action = _pick_episode()
    with pytest.raises(ValueError, match=r"action must be \(T=24, 10\)"):
        detect_keyframes(agent_pos, action[:, :9], scale=0.3)
    with pytest.raises(ValueError, match="scale=0.0 must be a positive length"):
        detect_keyframes(agent_pos, action, scale=0.0)
    with pytest.raises(ValueError, match="min_rest=0"):
        KeyframeRule(min_rest=0)
    with pytest.raises(ValueError, match="rest_speed=-1"):
        KeyframeRule(rest_speed=-1)
    still = ReplayStore.from_episodes(
        [{"agent_pos": np.zeros((5, 13), np.float32), "action": np.zeros((5, 10), np.float32)}]
    )
    with pytest.raises(ValueError, match="episode 0 has no length scale.*gripper path"):
        store_keyframes(still)
    narrow = ReplayStore.from_episodes([{"agent_pos": agent_pos[:, :7], "action": action}])
    with pytest.raises(ValueError, match=r"data/agent_pos is \(7,\) per step"):
        store_keyframes(narrow)


# ------------------------------------------------------------------ the benchmark's expert
@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """Two pick_place episodes written by `equimanip collect` (meta/keyframes recorded)."""
    out = tmp_path_factory.mktemp("kf") / "pick.zarr"
    args = Args(
        task="pick_place", episodes=2, out=out, n_points=32, wrist_rgb=False, progress=False
    )
    assert main(args) == 0
    return ReplayStore.open(out)


def test_heuristic_recovers_the_experts_keyframes(collected):
    store = collected
    recorded = [store.keyframes(i) for i in range(store.n_episodes)]
    names = store.attrs["keyframe_names"]
    detected = store_keyframes(store)
    score = match_keyframes(detected, recorded, tolerance=1)
    # measured (2 episodes): every detected keyframe is a recorded one; the grasp / close /
    # place / release waypoints are found, the free-space ones (pre_grasp, lift, pre_place:
    # the expert never stops there) are not -> recall 4/7
    assert score.precision == 1.0 and score.recall == pytest.approx(4 / 7), score
    for det, rec, nm in zip(detected, recorded, names):
        acting = [k for k, n in zip(rec, nm) if n in ("grasp", "close", "place", "release")]
        assert len(acting) == 4 and all(np.abs(det - k).min() <= 1 for k in acting)
    # with path corners (the scripted expert's constant-speed segments) every one is found;
    # the extra ones are its unnamed via-points (above the block)
    corners = match_keyframes(store_keyframes(store, rule=KeyframeRule(corners=0.1)), recorded)
    assert corners.recall == 1.0 and corners.precision >= 0.8, corners


def test_sim3_recording_gives_the_same_keyframes():
    seed = 3
    s = float(sample_transform("sim3", seed).scale)
    assert abs(np.log(s)) > 0.3  # a scene noticeably smaller than the canonical one
    found = {}
    for setting in ("canonical", "sim3"):
        env = make("pick_place", setting=setting, obs_mode="pc", n_points=32)
        arrays, info = collect_episode(env, seed)
        env.close()
        scale = point_spread(arrays["point_cloud"][0])
        found[setting] = (
            detect_keyframes(arrays["agent_pos"], arrays["action"], scale=scale),
            detect_keyframes(
                arrays["agent_pos"], arrays["action"], scale=scale, rule=KeyframeRule(corners=0.1)
            ),
            info["keyframes"],
            scale,
        )
    canon, sim = found["canonical"], found["sim3"]
    assert sim[3] == pytest.approx(s * canon[3], rel=0.05)  # the cloud's spread follows s
    for a, b in zip(canon[:3], sim[:3]):
        np.testing.assert_array_equal(a, b)


def test_episode_scale_is_the_first_clouds_spread(collected):
    sl = collected.episode_slice(1)
    expected = point_spread(collected["point_cloud"][sl.start])
    assert episode_scale(collected, 1) == pytest.approx(expected, rel=1e-12)
    assert 0.2 < expected < 0.5  # the table dominates: ~0.36 m on this benchmark
