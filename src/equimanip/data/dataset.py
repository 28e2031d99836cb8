"""Samplers over a :class:`ReplayStore`: action-chunk windows and keyframe pairs; episode split.

(KeyframeDataset: see its docstring for which observation pairs with which keyframe.)

SequenceDataset follows Diffusion Policy's sampler: a window of ``horizon`` steps starting
``n_obs_steps - 1`` steps before the current step may begin up to ``n_obs_steps - 1`` steps
before the episode and end up to ``n_action_steps - 1`` steps after it; out-of-episode steps
repeat the edge frame. Item::

    {"obs/<key>": (n_obs_steps, ...), "action": (horizon, 10)}      torch, world frame

(float arrays as float32; uint8 images stay uint8).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from .keyframes import KeyframeRule, store_keyframes
from .store import ReplayStore

__all__ = ["KeyframeDataset", "SequenceDataset", "instruction_vocabulary", "split_episodes"]


def split_episodes(
    n_episodes: int, val_ratio: float = 0.1, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Random split of episode indices -> (train, val), both sorted int64.

    ``val_ratio`` > 0 with >= 2 episodes gives at least one validation episode; the training
    split is never empty.
    """
    if n_episodes < 1:
        raise ValueError(f"split_episodes: n_episodes={n_episodes} must be >= 1")
    if not 0.0 <= val_ratio < 1.0:
        raise ValueError(f"split_episodes: val_ratio={val_ratio} must be in [0, 1)")
    n_val = int(round(n_episodes * val_ratio))
    if val_ratio > 0 and n_episodes >= 2:
        n_val = max(1, n_val)
    n_val = min(n_val, n_episodes - 1)
    perm = np.random.default_rng(seed).permutation(n_episodes)
    return np.sort(perm[n_val:]).astype(np.int64), np.sort(perm[:n_val]).astype(np.int64)


def instruction_vocabulary(store: ReplayStore) -> tuple[str, ...]:
    """The distinct instructions of ``store`` (``meta/instructions``), sorted: what an
    ``instruction_id`` indexes. A store without instructions has the one instruction ``""``."""
    return tuple(sorted(set(store.instructions or [""])))


def _to_torch(x: np.ndarray) -> torch.Tensor:
    if x.dtype == np.float64 or x.dtype == np.float16:
        x = x.astype(np.float32)
    return torch.from_numpy(np.ascontiguousarray(x))


def _episode_indices(store, episodes, owner: str) -> np.ndarray:
    """The episodes a dataset samples from: ``episodes`` as int64 (all the store's if None);
    ValueError naming ``owner`` when it is empty."""
    out = (
        np.arange(store.n_episodes)
        if episodes is None
        else np.asarray(episodes, dtype=np.int64).reshape(-1)
    )
    if out.size == 0:
        raise ValueError(f"{owner}: episodes is empty")
    return out


class SequenceDataset(Dataset):
    """Windows of (n_obs_steps observations, horizon actions) from chosen episodes.

    Args:
        store: the replay store.
        n_obs_steps, horizon, n_action_steps: the window (a policy config's fields).
        obs_keys: observation keys; ``action_key`` the action key.
        episodes: episode indices to draw from (default: all), e.g. from :func:`split_episodes`.
        needed_by: name shown in the error of a missing key (e.g. the policy name).

    Raises ValueError for a missing key (naming it and the store) and for an episode shorter
    than ``horizon`` (naming the episode, its length and the horizon).
    """

    def __init__(
        self,
        store: ReplayStore,
        *,
        n_obs_steps: int = 2,
        horizon: int = 16,
        n_action_steps: int = 8,
        obs_keys: Sequence[str] = ("agent_pos",),
        action_key: str = "action",
        episodes: Sequence[int] | np.ndarray | None = None,
        needed_by: str = "",
    ) -> None:
        if n_obs_steps < 1 or horizon < 1 or n_action_steps < 1:
            raise ValueError(
                f"SequenceDataset: {n_obs_steps=}, {horizon=}, {n_action_steps=} must be >= 1"
            )
        if n_obs_steps > horizon:
            raise ValueError(f"SequenceDataset: {n_obs_steps=} must be <= {horizon=}")
        self.store = store
        self.n_obs_steps, self.horizon, self.n_action_steps = n_obs_steps, horizon, n_action_steps
        self.obs_keys, self.action_key = tuple(obs_keys), action_key
        store.require((*self.obs_keys, action_key), needed_by=needed_by)
        for k in (*self.obs_keys, action_key):
            store[k]  # load now, before DataLoader workers fork (one copy, shared)
        self.episodes = _episode_indices(store, episodes, "SequenceDataset")
        pad_before, pad_after = n_obs_steps - 1, n_action_steps - 1
        rows = []
        for e in self.episodes:
            sl = store.episode_slice(int(e))
            length = sl.stop - sl.start
            if length < horizon:
                raise ValueError(
                    f"{store._where()}: episode {int(e)} has {length} steps, shorter than "
                    f"{horizon=}"
                )
            starts = np.arange(-pad_before, length - horizon + pad_after + 1)
            idx = np.clip(starts[:, None] + np.arange(horizon)[None], 0, length - 1) + sl.start
            rows.append(idx)
        self.indices = np.concatenate(rows).astype(np.int64)  # (W, horizon) global steps

    def __len__(self) -> int:
        return int(self.indices.shape[0])

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        idx = self.indices[i]
        out = {f"obs/{k}": _to_torch(self.store[k][idx[: self.n_obs_steps]]) for k in self.obs_keys}
        out["action"] = _to_torch(self.store[self.action_key][idx])
        return out

    def get_batch(self, items: Sequence[int] | np.ndarray) -> dict[str, torch.Tensor]:
        """A collated batch ``{"obs/<key>": (b, n_obs_steps, ...), "action": (b, horizon, 10)}``
        by one fancy-indexing gather per key (faster than collating items)."""
        idx = self.indices[np.asarray(items, dtype=np.int64)]
        out = {
            f"obs/{k}": _to_torch(self.store[k][idx[:, : self.n_obs_steps]]) for k in self.obs_keys
        }
        out["action"] = _to_torch(self.store[self.action_key][idx])
        return out


KEYFRAME_SOURCES = ("auto", "store", "detect")


class KeyframeDataset(Dataset):
    """Keyframe samples: (observation at step s -> the expert action at the next keyframe).

    The window is ``n_obs_steps = horizon = n_action_steps = 1``. Keyframes are local steps k
    whose action ``a_k`` reaches a waypoint (``meta/keyframes``, as ``equimanip collect``
    records them; or found by :func:`~equimanip.data.keyframes.detect_keyframes` for a store
    that has none). Which observation pairs with which target, as in PerAct / RVT / EquAct:

    * step 0 (the episode's start) -> the first keyframe k_0;
    * the observation on *leaving* keyframe k_i -> the next keyframe k_{i+1}. Leaving is the
      first step d > k_i whose action differs from ``a_{k_i}`` (the expert's hold at k_i is
      over: the gripper has closed, the hand has settled), so d = k_i + 1 without a hold. This
      is the observation the keyframe controller asks on, once the gripper has reached k_i and
      come to rest. A keyframe reached again inside the hold (same action) is skipped;
    * with ``final_step`` the episode's last step T - 1 is a keyframe too: an episode ends when
      its task succeeds, often before the last waypoint (an insertion, a pull) is reached, and
      without it that motion would never be a target;
    * with ``all_steps`` (PerAct's demo augmentation) also every ``augment_every``-th step s
      before the last keyframe -> the first keyframe k >= s.

    The target is the whole action ``a_k`` (position, 6-D rotation, finger command), world
    frame. Item (and :meth:`get_batch`, stacked along a new first axis b)::

        {"obs/<key>": (1, ...)              observation at step s (world frame)
         "action": (1, 10)                  a_k
         "obs/instruction_id": () int64     index of the episode's instruction in vocabulary
         "target_agent_pos": (13,)          agent_pos on leaving k (the pose reached; the
                                            episode's last step if it ends first)
         "episode", "step" (s), "keyframe" (k): () int64, local steps
         "instruction": str}                items only: get_batch returns tensors only
                                            (instruction_strings() gives its strings)

    Args:
        store: the replay store.
        obs_keys: observation keys.
        episodes: episode indices to draw from (default: all), e.g. from :func:`split_episodes`.
        all_steps, augment_every: demo augmentation (see above).
        keyframes: ``"auto"`` (the store's ``meta/keyframes`` if it has them, else detected),
            ``"store"`` (recorded ones only), ``"detect"`` (always the heuristic).
        rule: the detection heuristic's settings (``KeyframeRule()`` by default).
        final_step: the last step of every episode is a keyframe.
        vocabulary: the instructions ``instruction_id`` indexes (e.g. a trained policy's);
            default :func:`instruction_vocabulary` (the store's own, sorted).
        n_obs_steps, horizon, n_action_steps: a policy config's window; must be 1.
        needed_by: name shown in the error of a missing key (e.g. the policy name).

    Raises ValueError for a missing key, a window other than 1/1/1, ``keyframes="store"`` on a
    store without ``meta/keyframes``, a store with neither keyframes nor the ``agent_pos`` /
    ``action`` signals to detect them, an episode instruction not in ``vocabulary`` (naming it
    and the known ones), and episodes without any sample.
    """

    def __init__(
        self,
        store: ReplayStore,
        *,
        obs_keys: Sequence[str] = ("point_cloud", "agent_pos"),
        episodes: Sequence[int] | np.ndarray | None = None,
        all_steps: bool = False,
        augment_every: int = 1,
        keyframes: str = "auto",
        rule: KeyframeRule | None = None,
        final_step: bool = True,
        vocabulary: Sequence[str] | None = None,
        n_obs_steps: int = 1,
        horizon: int = 1,
        n_action_steps: int = 1,
        needed_by: str = "",
    ) -> None:
        if (n_obs_steps, horizon, n_action_steps) != (1, 1, 1):
            raise ValueError(
                f"KeyframeDataset: {n_obs_steps=}, {horizon=}, {n_action_steps=} must all be 1 "
                "(one observation -> one keyframe)"
            )
        if keyframes not in KEYFRAME_SOURCES:
            raise ValueError(f"KeyframeDataset: keyframes={keyframes!r} not in {KEYFRAME_SOURCES}")
        if augment_every < 1:
            raise ValueError(f"KeyframeDataset: {augment_every=} must be >= 1")
        self.store = store
        self.obs_keys = tuple(obs_keys)
        store.require(self.obs_keys, needed_by=needed_by)
        self.episodes = _episode_indices(store, episodes, "KeyframeDataset")
        per_episode = self._keyframes(keyframes, rule)  # before require: its message is clearer
        store.require(("agent_pos", "action"), needed_by=needed_by)
        for k in (*self.obs_keys, "agent_pos", "action"):
            store[k]  # load before DataLoader workers fork
        given = vocabulary is not None
        self.vocabulary = tuple(vocabulary) if given else instruction_vocabulary(store)
        if len(set(self.vocabulary)) != len(self.vocabulary):
            raise ValueError(f"KeyframeDataset: vocabulary={self.vocabulary} repeats an entry")
        self._episode_instruction = self._instruction_ids()
        action = store["action"]
        rows = []  # (obs step, keyframe step, reached step, episode): global steps
        for e, kf in zip(self.episodes, per_episode):
            sl = store.episode_slice(int(e))
            last = sl.stop - sl.start - 1
            if final_step and (kf.size == 0 or kf[-1] != last):
                kf = np.append(kf, last)
            if kf.size == 0:
                continue
            leave = _leaving_steps(action[sl], kf)  # (K,), -1: never left
            steps = [0] + [int(d) for d in leave[:-1] if d >= 0]
            if all_steps:
                steps += range(0, int(kf[-1]) + 1, augment_every)
            steps = np.unique(np.asarray(steps, dtype=np.int64))
            steps = steps[steps <= kf[-1]]
            j = np.searchsorted(kf, steps, side="left")  # first keyframe >= s
            reached = np.where(leave[j] >= 0, leave[j], last)
            for s_, k_, r_ in zip(steps, kf[j], reached):
                rows.append((sl.start + s_, sl.start + k_, sl.start + r_, int(e)))
        if not rows:
            raise ValueError(f"{store._where()}: the chosen episodes have no keyframe samples")
        self.pairs = np.asarray(rows, dtype=np.int64)  # (N, 4)

    def _keyframes(self, source: str, rule: KeyframeRule | None) -> list[np.ndarray]:
        store = self.store
        if source == "store" or (source == "auto" and store.keyframes_global is not None):
            if store.keyframes_global is None:
                raise ValueError(
                    f"{store._where()} has no meta/keyframes (KeyframeDataset with "
                    "keyframes='store'); use keyframes='auto' to detect them"
                )
            return [store.keyframes(int(e)) for e in self.episodes]
        return store_keyframes(store, rule=rule, episodes=self.episodes)

    def _instruction_ids(self) -> dict[int, int]:
        instr = self.store.instructions
        index = {s: i for i, s in enumerate(self.vocabulary)}
        out = {}
        for e in self.episodes:
            text = instr[int(e)] if instr is not None else ""
            if text not in index:
                raise ValueError(
                    f"{self.store._where()}: episode {int(e)}'s instruction {text!r} is not in "
                    f"the vocabulary; known instructions: {list(self.vocabulary)}"
                )
            out[int(e)] = index[text]
        return out

    def __len__(self) -> int:
        return int(self.pairs.shape[0])

    def __getitem__(self, i: int) -> dict:
        out: dict = {k: v[0] for k, v in self.get_batch([i]).items()}
        out["instruction"] = self.vocabulary[int(out["obs/instruction_id"])]
        return out

    def get_batch(self, items: Sequence[int] | np.ndarray) -> dict[str, torch.Tensor]:
        """A collated batch by one gather per key (layout in the class docstring):
        ``obs/<key>`` (b, 1, ...), ``action`` (b, 1, 10), ``obs/instruction_id`` (b,) int64,
        ``target_agent_pos`` (b, 13), ``episode`` / ``step`` / ``keyframe`` (b,) int64."""
        rows = self.pairs[np.asarray(items, dtype=np.int64).reshape(-1)]
        s, k, reached, e = rows.T
        store = self.store
        out = {f"obs/{key}": _to_torch(store[key][s[:, None]]) for key in self.obs_keys}
        out["action"] = _to_torch(store["action"][k[:, None]])
        out["obs/instruction_id"] = torch.tensor(
            [self._episode_instruction[int(x)] for x in e], dtype=torch.int64
        )
        out["target_agent_pos"] = _to_torch(store["agent_pos"][reached])
        start = store.episode_starts[e]
        out["episode"] = torch.from_numpy(e.copy())
        out["step"] = torch.from_numpy(s - start)
        out["keyframe"] = torch.from_numpy(k - start)
        return out

    def instruction_strings(self, items: Sequence[int] | np.ndarray) -> list[str]:
        """The instruction of each sample of ``items`` (what ``obs/instruction_id`` indexes)."""
        rows = self.pairs[np.asarray(items, dtype=np.int64).reshape(-1)]
        return [self.vocabulary[self._episode_instruction[int(e)]] for e in rows[:, 3]]


def _leaving_steps(action: np.ndarray, keyframes: np.ndarray) -> np.ndarray:
    """For each keyframe k of one episode (``action`` (T, 10)), the first step d > k whose
    action differs from a_k (the hold at k is over), or -1 if none does -> (K,) int64."""
    out = np.full(len(keyframes), -1, dtype=np.int64)
    for i, k in enumerate(keyframes):
        differs = np.flatnonzero(np.any(action[k + 1 :] != action[k], axis=1))
        if differs.size:
            out[i] = k + 1 + differs[0]
    return out
