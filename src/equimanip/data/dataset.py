"""Samplers over a :class:`ReplayStore`: action-chunk windows and keyframe pairs; episode split.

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

from .store import ReplayStore

__all__ = ["KeyframeDataset", "SequenceDataset", "split_episodes"]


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


def _to_torch(x: np.ndarray) -> torch.Tensor:
    if x.dtype == np.float64 or x.dtype == np.float16:
        x = x.astype(np.float32)
    return torch.from_numpy(np.ascontiguousarray(x))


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
        self.episodes = (
            np.arange(store.n_episodes)
            if episodes is None
            else np.asarray(episodes, dtype=np.int64).reshape(-1)
        )
        if self.episodes.size == 0:
            raise ValueError("SequenceDataset: episodes is empty")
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


class KeyframeDataset(Dataset):
    """(observation at step s -> the expert action at the next keyframe k >= s) pairs.

    Convention (``equimanip collect``): a keyframe is a step k whose action ``a_k`` reaches an
    expert waypoint (grasp, lift, ...); a keyframe policy at step s targets ``a_k`` for the
    first keyframe k >= s. The sample steps of an episode are step 0 and the step after each
    keyframe but the last (the observation on arrival at a waypoint, as in PerAct / EquAct);
    with ``all_steps`` every step before the last keyframe is a sample. Item::

        {"obs/<key>": (1, ...),              observation at step s (world frame)
         "action": (10,),                    a_k: target position + 6-D rotation + finger
         "target_agent_pos": (13,),          agent_pos at step k + 1 (the pose reached;
                                             step k at the end of an episode)
         "instruction": str, "episode": int, "step": int (s, local), "keyframe": int (k)}

    Raises ValueError for a missing key or a store without ``meta/keyframes``.
    """

    def __init__(
        self,
        store: ReplayStore,
        *,
        obs_keys: Sequence[str] = ("point_cloud", "agent_pos"),
        episodes: Sequence[int] | np.ndarray | None = None,
        all_steps: bool = False,
        needed_by: str = "",
    ) -> None:
        self.store = store
        self.obs_keys = tuple(obs_keys)
        store.require((*self.obs_keys, "agent_pos", "action"), needed_by=needed_by)
        if store.keyframes_global is None:
            raise ValueError(f"{store._where()} has no meta/keyframes (KeyframeDataset)")
        for k in (*self.obs_keys, "agent_pos", "action"):
            store[k]  # load before DataLoader workers fork
        self.episodes = (
            np.arange(store.n_episodes)
            if episodes is None
            else np.asarray(episodes, dtype=np.int64).reshape(-1)
        )
        rows = []  # (obs step, keyframe step, last step of the episode, episode), global steps
        for e in self.episodes:
            sl = store.episode_slice(int(e))
            kf = store.keyframes(int(e))
            if kf.size == 0:
                continue
            if all_steps:
                steps = np.arange(0, kf[-1] + 1)
            else:
                steps = np.unique(np.concatenate([[0], kf[:-1] + 1]))
            targets = kf[np.searchsorted(kf, steps, side="left")]
            for s_, k_ in zip(steps, targets):
                rows.append((sl.start + s_, sl.start + k_, sl.stop - 1, int(e)))
        if not rows:
            raise ValueError(f"{store._where()}: the chosen episodes have no keyframes")
        self.pairs = np.asarray(rows, dtype=np.int64)

    def __len__(self) -> int:
        return int(self.pairs.shape[0])

    def __getitem__(self, i: int) -> dict:
        s, k, last, e = (int(v) for v in self.pairs[i])
        out: dict = {f"obs/{key}": _to_torch(self.store[key][s : s + 1]) for key in self.obs_keys}
        out["action"] = _to_torch(self.store["action"][k])
        out["target_agent_pos"] = _to_torch(self.store["agent_pos"][min(k + 1, last)])
        instr = self.store.instructions
        out["instruction"] = instr[e] if instr is not None else ""
        start = int(self.store.episode_starts[e])
        out["episode"], out["step"], out["keyframe"] = e, s - start, k - start
        return out
