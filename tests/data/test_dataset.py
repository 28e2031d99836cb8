"""SequenceDataset windows and padding, KeyframeDataset pairs, the episode split."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from equimanip.data import (
    KeyframeDataset,
    ReplayStore,
    SequenceDataset,
    make_synthetic_store,
    split_episodes,
)


def _counting_store(lengths=(20, 18)):
    # step value = global step index, so windows can be read off the data
    eps = []
    t0 = 0
    for L in lengths:
        steps = np.arange(t0, t0 + L, dtype=np.float32)
        eps.append(
            {
                "action": np.repeat(steps[:, None], 10, 1),
                "agent_pos": np.repeat(steps[:, None], 13, 1),
            }
        )
        t0 += L
    return ReplayStore.from_episodes(eps)


def test_windows_and_edge_padding():
    store = _counting_store((20, 18))
    ds = SequenceDataset(store, n_obs_steps=2, horizon=16, n_action_steps=8)
    # per episode: L - horizon + (n_obs - 1) + (n_action - 1) + 1 windows
    assert len(ds) == (20 - 16 + 1 + 7 + 1) + (18 - 16 + 1 + 7 + 1)
    first = ds[0]
    assert first["obs/agent_pos"].shape == (2, 13) and first["action"].shape == (16, 10)
    # the first window starts one step before the episode: the first frame is repeated
    torch.testing.assert_close(first["obs/agent_pos"][:, 0], torch.tensor([0.0, 0.0]))
    torch.testing.assert_close(first["action"][:3, 0], torch.tensor([0.0, 0.0, 1.0]))
    # the last window of episode 0 repeats its last frame (19) and never reads episode 1
    last0 = ds[20 - 16 + 1 + 7 + 1 - 1]
    torch.testing.assert_close(last0["action"][-8:, 0], torch.full((8,), 19.0))
    assert ds.indices.max() == 37 and ds.indices[: len(ds) // 2].max() == 19
    # every window stays inside one episode
    ep_of = np.searchsorted(store.episode_ends, ds.indices, side="right")
    np.testing.assert_array_equal(ep_of.min(1), ep_of.max(1))


def test_get_batch_matches_items():
    store = make_synthetic_store(None, n_episodes=2, episode_len=20, n_points=16)
    ds = SequenceDataset(store, obs_keys=("point_cloud", "agent_pos"))
    batch = ds.get_batch([0, 3, 7])
    for j, i in enumerate([0, 3, 7]):
        item = ds[i]
        for k, v in item.items():
            torch.testing.assert_close(batch[k][j], v)
    assert batch["obs/point_cloud"].shape == (3, 2, 16, 3)
    assert batch["obs/point_cloud"].dtype == torch.float32


def test_horizon_longer_than_episode():
    store = _counting_store((20, 10))
    with pytest.raises(ValueError, match=r"episode 1 has 10 steps.*horizon=16"):
        SequenceDataset(store, horizon=16)
    SequenceDataset(store, horizon=16, episodes=[0])  # episode 1 not used: fine


def test_missing_key():
    store = _counting_store()
    with pytest.raises(ValueError, match=r"no key 'point_cloud' \(needed by dp3\)"):
        SequenceDataset(store, obs_keys=("point_cloud",), needed_by="dp3")


def test_split_by_episode():
    train, val = split_episodes(10, val_ratio=0.2, seed=3)
    assert len(val) == 2 and len(train) == 8
    np.testing.assert_array_equal(np.sort(np.concatenate([train, val])), np.arange(10))
    t2, v2 = split_episodes(10, val_ratio=0.2, seed=3)
    np.testing.assert_array_equal(val, v2)
    assert len(split_episodes(3, 0.1)[1]) == 1 and len(split_episodes(1, 0.5)[0]) == 1
    with pytest.raises(ValueError, match="val_ratio"):
        split_episodes(5, 1.0)
    store = _counting_store((20, 18))
    ds = SequenceDataset(store, episodes=[1])
    assert ds.indices.min() == 20


def test_keyframe_dataset():
    store = make_synthetic_store(None, n_episodes=2, episode_len=12, n_points=16)
    np.testing.assert_array_equal(store.keyframes(1), [6, 11])
    ds = KeyframeDataset(store)
    assert len(ds) == 4  # per episode: (step 0 -> a_6), (step 7 -> a_11)
    item = ds[3]
    assert (int(item["episode"]), int(item["step"]), int(item["keyframe"])) == (1, 7, 11)
    torch.testing.assert_close(item["action"], torch.from_numpy(store["action"][12 + 11])[None])
    torch.testing.assert_close(item["target_agent_pos"], torch.from_numpy(store["agent_pos"][23]))
    torch.testing.assert_close(
        item["obs/point_cloud"], torch.from_numpy(store["point_cloud"][19:20])
    )
    assert item["instruction"] == "pick up the box" and int(item["obs/instruction_id"]) == 0
    dense = KeyframeDataset(store, all_steps=True, episodes=[0])
    assert len(dense) == 12  # steps 0..11, each -> the first keyframe >= it
    np.testing.assert_array_equal(dense.pairs[:, 1], [6] * 7 + [11] * 5)
    sparse = KeyframeDataset(store, all_steps=True, augment_every=4, episodes=[0])
    np.testing.assert_array_equal(sparse.pairs[:, 0], [0, 4, 7, 8])  # every 4th + the sample
    no_kf = ReplayStore.from_episodes(store.episodes())
    with pytest.raises(ValueError, match="no meta/keyframes.*keyframes='store'"):
        KeyframeDataset(no_kf, keyframes="store")


def _hold_store(instructions=("b task", "a task")):
    """Episodes of 12 steps, keyframes [4, 8]; the expert holds a_4 over steps 4..6 (the
    gripper closes) and ends at step 11 before another waypoint. Every array holds its step."""
    eps = []
    for _ in instructions:
        t = np.arange(12, dtype=np.float32)
        action = np.zeros((12, 10), np.float32)
        action[:, 0], action[:, 3], action[:, 7] = t, 1.0, 1.0
        action[:, 9] = np.where(t >= 4, 1.0, -1.0)
        action[5:7] = action[4]  # the hold
        eps.append(
            {
                "action": action,
                "agent_pos": np.repeat(t[:, None], 13, 1),
                "point_cloud": np.repeat(t[:, None, None], 4, 1).repeat(3, 2),
            }
        )
    meta = {"keyframes": [[4, 8]] * len(instructions), "instructions": list(instructions)}
    return ReplayStore.from_episodes(eps, meta)


def test_keyframe_pairs_leave_after_the_hold_and_end_at_the_last_step():
    store = _hold_store()
    ds = KeyframeDataset(store, episodes=[0])
    # step 0 -> a_4; leaving 4 (the hold ends: a_7 differs) -> a_8; leaving 8 -> the last step
    np.testing.assert_array_equal(ds.pairs[:, :2], [[0, 4], [7, 8], [9, 11]])
    batch = ds.get_batch([0, 1, 2])
    torch.testing.assert_close(batch["obs/agent_pos"][:, 0, 0], torch.tensor([0.0, 7.0, 9.0]))
    torch.testing.assert_close(batch["action"][:, 0, 0], torch.tensor([4.0, 8.0, 11.0]))
    # the pose reached: agent_pos on leaving each target keyframe (the last step for the last)
    torch.testing.assert_close(batch["target_agent_pos"][:, 0], torch.tensor([7.0, 9.0, 11.0]))
    short = KeyframeDataset(store, episodes=[0], final_step=False)
    np.testing.assert_array_equal(short.pairs[:, :2], [[0, 4], [7, 8]])


def test_keyframe_get_batch_layout_matches_items():
    store = _hold_store()
    ds = KeyframeDataset(store, obs_keys=("point_cloud", "agent_pos"))
    batch = ds.get_batch([0, 3, 5])
    assert batch["obs/point_cloud"].shape == (3, 1, 4, 3) and batch["obs/agent_pos"].shape == (
        3,
        1,
        13,
    )
    assert batch["action"].shape == (3, 1, 10) and batch["action"].dtype == torch.float32
    assert batch["obs/instruction_id"].shape == (3,)
    # tensors only: the shared policy tests cast every floating value and index every key
    assert all(isinstance(v, torch.Tensor) for v in batch.values())
    for j, i in enumerate([0, 3, 5]):
        item = ds[i]
        assert set(item) == set(batch) | {"instruction"}
        for k, v in batch.items():
            torch.testing.assert_close(v[j], item[k])
    # vocabulary sorted: "a task" = 0 (episode 1), "b task" = 1 (episode 0)
    assert ds.vocabulary == ("a task", "b task")
    np.testing.assert_array_equal(batch["obs/instruction_id"], [1, 0, 0])
    assert ds.instruction_strings([0, 3, 5]) == ["b task", "a task", "a task"]


def test_keyframe_instruction_vocabulary_errors_and_default():
    store = _hold_store()
    with pytest.raises(ValueError, match=r"instruction 'b task' is not in.*\['a task'\]"):
        KeyframeDataset(store, vocabulary=("a task",))
    ds = KeyframeDataset(store, vocabulary=("x", "b task", "a task"))  # a policy's own order
    np.testing.assert_array_equal(ds.get_batch([0, 3])["obs/instruction_id"], [1, 2])
    plain = ReplayStore.from_episodes(store.episodes(), {"keyframes": [[4, 8], [4, 8]]})
    ds = KeyframeDataset(plain)
    assert ds.vocabulary == ("",) and ds[0]["instruction"] == ""


def test_keyframe_dataset_detects_missing_keyframes():
    store = make_synthetic_store(None, n_episodes=2, episode_len=12, n_points=16)
    no_kf = ReplayStore.from_episodes(store.episodes(), {"instructions": store.instructions})
    ds = KeyframeDataset(no_kf)  # keyframes="auto": detected from the gripper command
    # the finger command closes at step 6: 5 (arrival) and 6 (close); the last step 11
    np.testing.assert_array_equal(np.unique(ds.pairs[ds.pairs[:, 3] == 0, 1]), [5, 6, 11])
    forced = KeyframeDataset(store, keyframes="detect")  # ignores the recorded [6, 11]
    np.testing.assert_array_equal(forced.pairs, ds.pairs)
    eps = [{k: v for k, v in ep.items() if k != "action"} for ep in store.episodes()]
    with pytest.raises(ValueError, match="no meta/keyframes and no data/action to find them"):
        KeyframeDataset(ReplayStore.from_episodes(eps))
    with pytest.raises(ValueError, match="horizon=2"):
        KeyframeDataset(store, horizon=2)
    with pytest.raises(ValueError, match="keyframes='recorded'"):
        KeyframeDataset(store, keyframes="recorded")
