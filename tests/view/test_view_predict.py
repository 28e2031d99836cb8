"""A run's predictions along an episode: the policy's observation window, lazily computed and
cached; chunks and keyframes; a store that lacks what the policy observes."""

import numpy as np
import pytest
import torch
from _view_fakes import FakeKeyframePolicy, episodes

from equimanip.data import ReplayStore
from equimanip.view.predict import RunPredictions


def test_chunks_are_predicted_on_first_request_then_cached(store_path, tiny_run):
    store = ReplayStore.open(store_path)
    preds = RunPredictions(tiny_run, store, 1)
    assert preds.kind == "chunk" and preds.n_predictions == 0  # nothing at open time
    chunk = preds(3)
    assert chunk.shape == (preds.horizon, 10) and np.isfinite(chunk).all()
    again = preds(3)
    assert preds.n_predictions == 1
    np.testing.assert_array_equal(again, chunk)
    again[:] = 0  # the caller's copy: the cache keeps its own
    np.testing.assert_array_equal(preds(3), chunk)
    # the cached answer is the policy's for that window and seed (seed + step)
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        direct = preds.policy.predict_action(preds.observation(3), generator=gen)[0]
    np.testing.assert_allclose(chunk, direct.double().numpy())


def test_the_observation_window_is_the_trainers(store_path, tiny_run):
    store = ReplayStore.open(store_path)
    preds = RunPredictions(tiny_run, store, 1)
    assert preds.n_obs_steps == 2
    start = int(store.episode_starts[1])  # episode 1: its steps, not episode 0's
    pc = store["point_cloud"]
    obs = preds.observation(0)
    assert obs["obs/point_cloud"].shape == (1, 2, 64, 3)
    for frame in obs["obs/point_cloud"][0]:  # before the start: the first frame repeated
        np.testing.assert_array_equal(frame.numpy(), pc[start])
    obs = preds.observation(5)
    np.testing.assert_array_equal(obs["obs/point_cloud"][0].numpy(), pc[start + 4 : start + 6])
    np.testing.assert_array_equal(
        obs["obs/agent_pos"][0].numpy(), store["agent_pos"][start + 4 : start + 6]
    )
    with pytest.raises(ValueError, match="step=12 is out of range"):
        preds.observation(12)


def test_a_keyframe_policy_gets_the_instruction_and_answers_one_pose(store_path):
    store = ReplayStore.open(store_path)
    policy = FakeKeyframePolicy()
    preds = RunPredictions(policy, store, 0)
    assert preds.kind == "keyframe" and preds.horizon == 1
    key = preds(4)
    assert key.shape == (1, 10)
    agent = store.episode(0)["agent_pos"][4]
    np.testing.assert_allclose(key[0, :3], agent[:3] + [0, 0, 0.1], atol=1e-6)
    (batch,) = policy.batches
    assert batch["instruction"] == [store.instructions[0]]
    assert batch["obs/point_cloud"].shape == (1, 1, 64, 3)


def test_a_store_without_what_the_policy_observes_is_named(tiny_run):
    eps, meta = episodes(1)
    for ep in eps:
        del ep["agent_pos"]
    store = ReplayStore.from_episodes(eps, meta)
    with pytest.raises(ValueError, match=r"no key 'agent_pos' \(needed by run '.*run'\)"):
        RunPredictions(tiny_run, store, 0)


def test_a_policy_error_names_the_run_and_step(store_path):
    class Broken(FakeKeyframePolicy):
        def predict_action(self, batch, generator=None):
            raise ValueError("observation 'point_cloud' must be (b, 1, n, 6)")

    preds = RunPredictions(Broken(), ReplayStore.open(store_path), 0)
    with pytest.raises(ValueError, match=r"run 'Broken' on episode 0, step 2: observation"):
        preds(2)
    assert preds.n_predictions == 0  # nothing cached: a retry predicts again


def test_equact_predicts_one_keyframe_per_step():
    """The real keyframe family (tiny, untrained): its (b, 1, 10) answer through the viewer's
    window, with the episode's instruction."""
    from equimanip.policies import config_class, make_policy

    eps, meta = episodes(1, length=8, n_points=64)
    store = ReplayStore.from_episodes(eps, meta)
    torch.manual_seed(0)
    policy = make_policy(config_class("equact").tiny())
    policy.fit_normalizer(store)
    preds = RunPredictions(policy, store, 0)
    assert preds.kind == "keyframe"
    key = preds(2)
    assert key.shape == (1, 10) and np.isfinite(key).all()
    assert key[0, 9] in (-1.0, 1.0)  # the opening command
