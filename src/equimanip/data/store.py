"""The dataset store: diffusion_policy's zarr layout, written atomically, read into memory.

Layout (zarr v2 format, readable by zarr 2 and 3 and by diffusion_policy / DP3 / EquiDiff)::

    store.zarr/
      data/<key>          (T_total, ...)  every episode's steps concatenated along time
      meta/episode_ends   (E,) int64      exclusive end index of each episode
      meta/instructions   (E,) <U         optional, one language instruction per episode
      meta/keyframes      (K,) int64      optional, GLOBAL step indices of keyframes (sorted)
      meta/attrs.json                     optional, JSON metadata (task, settings, seeds, ...)

Keys used by equimanip (world frame, metres, float32; see docs/conventions.md):
``point_cloud`` (T, N, 3[+3]), ``agent_pos`` (T, 13), ``gravity`` (T, 3) unit direction,
``action`` (T, 10), ``wrist_rgb`` (T, H, W, 3) uint8. Step t holds the observation before action t.

Datasets here are small: a reader loads each array into memory on first access.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from ._atomic import recover_dir, replace_dir, temp_sibling

__all__ = ["ReplayStore", "write_store"]

_META_KEYS = ("instructions", "keyframes", "attrs")
_CHUNK_BYTES = 4 << 20


class ReplayStore:
    """Episodes of a diffusion_policy-layout store, in memory.

    Attributes:
        path: where it was read from (``None`` for an in-memory store).
        episode_ends: (E,) int64, exclusive end step of each episode.
        instructions: list of E strings, or ``None``.
        keyframes_global: (K,) int64 global step indices of keyframes, or ``None``.
        attrs: JSON metadata (``{}`` when absent).
    """

    def __init__(
        self,
        data: Mapping[str, np.ndarray],
        episode_ends: np.ndarray,
        *,
        instructions: Sequence[str] | None = None,
        keyframes: np.ndarray | None = None,
        attrs: Mapping[str, Any] | None = None,
        path: str | os.PathLike | None = None,
        _lazy: Any = None,
    ) -> None:
        self.path = None if path is None else Path(path)
        self._data: dict[str, np.ndarray] = dict(data)
        self._lazy = _lazy  # zarr group "data" whose arrays load on first access
        self.episode_ends = np.asarray(episode_ends, dtype=np.int64).reshape(-1)
        _check_episode_ends(self.episode_ends, self._where())
        self.instructions = None if instructions is None else [str(s) for s in instructions]
        if self.instructions is not None and len(self.instructions) != self.n_episodes:
            raise ValueError(
                f"{self._where()}: meta/instructions has {len(self.instructions)} entries "
                f"for {self.n_episodes} episodes"
            )
        self.keyframes_global = (
            None if keyframes is None else np.asarray(keyframes, dtype=np.int64).reshape(-1)
        )
        self.attrs = dict(attrs or {})
        for key, arr in self._data.items():
            self._check_len(key, arr)

    # ---------------------------------------------------------------- construction
    @classmethod
    def open(cls, path: str | os.PathLike) -> ReplayStore:
        """Open a store directory written by :func:`write_store` or by diffusion_policy.

        Raises ValueError naming the path when it is not a zarr group, has no ``data`` group or
        no ``meta/episode_ends``.
        """
        path = Path(path)
        recover_dir(path)
        if not path.exists():
            raise ValueError(f"dataset store path={str(path)!r} does not exist")
        try:
            root = zarr.open_group(str(path), mode="r")
        except Exception as e:  # zarr raises several types for "not a group"
            raise ValueError(f"dataset store path={str(path)!r} is not a zarr group: {e}") from e
        if "meta" not in root or "episode_ends" not in root["meta"]:
            raise ValueError(
                f"dataset store {str(path)!r} has no 'meta/episode_ends' "
                "(not in diffusion_policy layout)"
            )
        if "data" not in root:
            raise ValueError(f"dataset store {str(path)!r} has no 'data' group")
        meta = root["meta"]
        ends = np.asarray(meta["episode_ends"][:], dtype=np.int64)
        instructions = None
        if "instructions" in meta:
            instructions = [str(s) for s in np.asarray(meta["instructions"][:]).tolist()]
        keyframes = np.asarray(meta["keyframes"][:]) if "keyframes" in meta else None
        attrs: dict[str, Any] = {}
        attrs_file = path / "meta" / "attrs.json"
        if attrs_file.exists():
            attrs = json.loads(attrs_file.read_text())
        return cls(
            {},
            ends,
            instructions=instructions,
            keyframes=keyframes,
            attrs=attrs,
            path=path,
            _lazy=root["data"],
        )

    @classmethod
    def from_episodes(
        cls, episodes: Sequence[Mapping[str, np.ndarray]], meta: Mapping[str, Any] | None = None
    ) -> ReplayStore:
        """An in-memory store from a list of episodes (same arguments as :func:`write_store`)."""
        data, ends = _concat_episodes(episodes, "episodes")
        instr, kf, attrs = _parse_meta(meta, ends)
        return cls(data, ends, instructions=instr, keyframes=kf, attrs=attrs)

    # ---------------------------------------------------------------- access
    def keys(self) -> list[str]:
        """Names of the arrays under ``data/``."""
        if self._lazy is not None:
            return sorted(set(self._data) | set(self._lazy.array_keys()))
        return sorted(self._data)

    def __contains__(self, key: str) -> bool:
        return key in self.keys()

    def __getitem__(self, key: str) -> np.ndarray:
        """The whole array ``data/<key>``, (T_total, ...), loaded into memory once."""
        if key not in self._data:
            if self._lazy is None or key not in self._lazy.array_keys():
                raise ValueError(
                    f"{self._where()} has no key {key!r} under data/; keys: {self.keys()}"
                )
            arr = np.asarray(self._lazy[key][:])
            self._check_len(key, arr)
            self._data[key] = arr
        return self._data[key]

    def require(self, keys: Iterable[str], *, needed_by: str = "") -> None:
        """Raise ValueError naming the first missing key (and who needs it)."""
        have = self.keys()
        for key in keys:
            if key not in have:
                who = f" (needed by {needed_by})" if needed_by else ""
                raise ValueError(f"{self._where()} has no key {key!r}{who}; keys: {have}")

    @property
    def n_episodes(self) -> int:
        return int(self.episode_ends.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1]) if self.n_episodes else 0

    @property
    def episode_starts(self) -> np.ndarray:
        """(E,) int64 start step of each episode."""
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    @property
    def episode_lengths(self) -> np.ndarray:
        return self.episode_ends - self.episode_starts

    def episode_slice(self, i: int) -> slice:
        if not -self.n_episodes <= i < self.n_episodes:
            raise ValueError(f"episode index i={i} out of range for {self.n_episodes} episodes")
        i = i % self.n_episodes
        return slice(int(self.episode_starts[i]), int(self.episode_ends[i]))

    def episode(self, i: int, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Episode ``i`` as ``{key: (T_i, ...)}`` (views into the loaded arrays)."""
        sl = self.episode_slice(i)
        return {k: self[k][sl] for k in (self.keys() if keys is None else keys)}

    def keyframes(self, i: int) -> np.ndarray:
        """Keyframe step indices of episode ``i``, local to the episode, (K_i,) int64."""
        if self.keyframes_global is None:
            raise ValueError(f"{self._where()} has no meta/keyframes")
        sl = self.episode_slice(i)
        kf = self.keyframes_global
        return kf[(kf >= sl.start) & (kf < sl.stop)] - sl.start

    def episodes(self, keys: Iterable[str] | None = None) -> list[dict[str, np.ndarray]]:
        return [self.episode(i, keys) for i in range(self.n_episodes)]

    def meta(self) -> dict[str, Any]:
        """The ``meta`` argument that :func:`write_store` would need to reproduce this store."""
        out: dict[str, Any] = {"attrs": dict(self.attrs)}
        if self.instructions is not None:
            out["instructions"] = list(self.instructions)
        if self.keyframes_global is not None:
            out["keyframes"] = [self.keyframes(i) for i in range(self.n_episodes)]
        return out

    def __repr__(self) -> str:
        shapes = {k: tuple(self[k].shape[1:]) for k in self.keys()} if self._lazy is None else {}
        return (
            f"ReplayStore(path={str(self.path)!r}, n_episodes={self.n_episodes}, "
            f"n_steps={self.n_steps}, keys={self.keys() if not shapes else shapes})"
        )

    # ---------------------------------------------------------------- internals
    def _where(self) -> str:
        return "in-memory store" if self.path is None else f"dataset store {str(self.path)!r}"

    def _check_len(self, key: str, arr: np.ndarray) -> None:
        if arr.shape[0] != self.n_steps:
            raise ValueError(
                f"{self._where()}: data/{key} has {arr.shape[0]} steps but "
                f"meta/episode_ends ends at {self.n_steps}"
            )


def write_store(
    path: str | os.PathLike,
    episodes: Sequence[Mapping[str, np.ndarray]],
    meta: Mapping[str, Any] | None = None,
    *,
    append: bool = False,
) -> Path:
    """Write episodes to a zarr store at ``path`` (diffusion_policy layout, zarr_format=2).

    Args:
        path: the store directory (conventionally ``*.zarr``).
        episodes: list of ``{key: array (T_i, ...)}``; every episode has the same keys, trailing
            shapes and dtypes, and all its arrays have the same length T_i >= 1.
        meta: optional dict. ``"instructions"``: list of one string per episode;
            ``"keyframes"``: list of one int array per episode of step indices LOCAL to that
            episode; ``"attrs"``: JSON-serialisable dict. Any other entry is stored in attrs.
            On append, new instructions/keyframes are required iff the store has them;
            attrs are merged (new values win).
        append: add the episodes after those already at ``path`` (created if missing);
            without it, a store already at ``path`` is replaced.

    The store is built in a temporary sibling directory and swapped in by renames, so an
    interruption never leaves a half-written store at ``path`` nor damages existing episodes.
    Returns the path.
    """
    path = Path(path)
    recover_dir(path, clean_temp=True)
    if len(episodes) == 0 and not (append and path.exists()):
        raise ValueError("write_store: episodes is empty")
    new_data, new_ends = _concat_episodes(episodes, "episodes") if episodes else ({}, None)
    instr, kf, attrs = _parse_meta(meta, new_ends if new_ends is not None else np.zeros(0))
    if append and path.exists():
        old = ReplayStore.open(path)
        if episodes:
            old_keys, new_keys = old.keys(), sorted(new_data)
            if old_keys != new_keys:
                raise ValueError(
                    f"write_store(append=True): new episodes have keys {new_keys} but "
                    f"{str(path)!r} has keys {old_keys}"
                )
            for k in new_keys:
                a, b = old[k], new_data[k]
                if a.shape[1:] != b.shape[1:] or a.dtype != b.dtype:
                    raise ValueError(
                        f"write_store(append=True): data/{k} is {b.dtype}{tuple(b.shape[1:])} "
                        f"per step but {str(path)!r} holds {a.dtype}{tuple(a.shape[1:])}"
                    )
            for name, old_v, new_v in (
                ("instructions", old.instructions, instr),
                ("keyframes", old.keyframes_global, kf),
            ):
                if (old_v is None) != (new_v is None):
                    has = "has" if old_v is not None else "has no"
                    raise ValueError(
                        f"write_store(append=True): {str(path)!r} {has} meta/{name} but "
                        f"meta[{name!r}] is {'missing' if new_v is None else 'given'}"
                    )
            data = {k: np.concatenate([old[k], new_data[k]]) for k in new_keys}
            ends = np.concatenate([old.episode_ends, new_ends + old.n_steps])
            if instr is not None:
                instr = list(old.instructions or []) + instr
            if kf is not None:
                kf = np.concatenate([old.keyframes_global, kf + old.n_steps])
        else:
            data = {k: old[k] for k in old.keys()}
            ends, instr, kf = old.episode_ends, old.instructions, old.keyframes_global
        attrs = {**old.attrs, **attrs}
    else:
        data, ends = new_data, new_ends
    tmp = temp_sibling(path)
    try:
        _write_dir(tmp, data, ends, instr, kf, attrs)
        replace_dir(tmp, path)
    except BaseException:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


# -------------------------------------------------------------------- helpers
def _write_dir(path, data, ends, instructions, keyframes, attrs) -> None:
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    g = root.require_group("data")
    for key, arr in data.items():
        row = max(1, int(np.prod(arr.shape[1:])) * arr.dtype.itemsize)
        chunk_t = int(max(1, min(arr.shape[0], _CHUNK_BYTES // row)))
        g.create_array(key, data=np.ascontiguousarray(arr), chunks=(chunk_t, *arr.shape[1:]))
    m = root.require_group("meta")
    m.create_array("episode_ends", data=np.asarray(ends, dtype=np.int64))
    if instructions is not None:
        width = max([1] + [len(s) for s in instructions])
        m.create_array("instructions", data=np.asarray(instructions, dtype=f"<U{width}"))
    if keyframes is not None:
        m.create_array("keyframes", data=np.asarray(keyframes, dtype=np.int64))
    if attrs:
        (Path(path) / "meta" / "attrs.json").write_text(json.dumps(attrs, indent=1, default=str))


def _concat_episodes(
    episodes: Sequence[Mapping[str, np.ndarray]], name: str
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    if len(episodes) == 0:
        raise ValueError(f"{name} is empty")
    keys = sorted(episodes[0])
    if not keys:
        raise ValueError(f"{name}[0] has no arrays")
    lengths = []
    for i, ep in enumerate(episodes):
        if sorted(ep) != keys:
            raise ValueError(f"{name}[{i}] has keys {sorted(ep)}, {name}[0] has {keys}")
        t = {k: np.asarray(ep[k]).shape[0] if np.ndim(ep[k]) else -1 for k in keys}
        if len(set(t.values())) != 1 or min(t.values()) < 1:
            raise ValueError(f"{name}[{i}] arrays must share one length T >= 1; got {t}")
        lengths.append(next(iter(t.values())))
    data = {}
    for k in keys:
        arrs = [np.asarray(ep[k]) for ep in episodes]
        for i, a in enumerate(arrs):
            if a.shape[1:] != arrs[0].shape[1:] or a.dtype != arrs[0].dtype:
                raise ValueError(
                    f"{name}[{i}][{k!r}] is {a.dtype}{tuple(a.shape[1:])} per step, "
                    f"{name}[0][{k!r}] is {arrs[0].dtype}{tuple(arrs[0].shape[1:])}"
                )
        data[k] = np.concatenate(arrs)
    return data, np.cumsum(lengths).astype(np.int64)


def _parse_meta(
    meta: Mapping[str, Any] | None, ends: np.ndarray
) -> tuple[list[str] | None, np.ndarray | None, dict[str, Any]]:
    meta = dict(meta or {})
    n_ep = len(ends)
    starts = np.concatenate([[0], ends[:-1]]).astype(np.int64) if n_ep else np.zeros(0, np.int64)
    instr = meta.pop("instructions", None)
    if instr is not None:
        if isinstance(instr, str):
            raise ValueError("meta['instructions'] must be a list of strings, one per episode")
        instr = [str(s) for s in instr]
        if len(instr) != n_ep:
            raise ValueError(f"meta['instructions'] has {len(instr)} entries for {n_ep} episodes")
    kf = meta.pop("keyframes", None)
    if kf is not None:
        if len(kf) != n_ep:
            raise ValueError(f"meta['keyframes'] has {len(kf)} entries for {n_ep} episodes")
        parts = []
        for i, k in enumerate(kf):
            k = np.asarray(k, dtype=np.int64).reshape(-1)
            length = int(ends[i] - starts[i])
            if k.size and (k.min() < 0 or k.max() >= length or np.any(np.diff(k) <= 0)):
                raise ValueError(
                    f"meta['keyframes'][{i}]={k.tolist()} must be increasing step indices "
                    f"in [0, {length}) (local to the episode)"
                )
            parts.append(k + starts[i])
        kf = np.concatenate(parts) if parts else np.zeros(0, np.int64)
    attrs = dict(meta.pop("attrs", None) or {})
    attrs.update(meta)  # any other entry is metadata
    try:
        json.dumps(attrs)
    except TypeError as e:
        raise ValueError(f"meta attrs must be JSON-serialisable: {e}") from e
    return instr, kf, attrs


def _check_episode_ends(ends: np.ndarray, where: str) -> None:
    if ends.size and (ends[0] < 1 or np.any(np.diff(ends) < 1)):
        raise ValueError(
            f"{where}: meta/episode_ends must be strictly increasing and >= 1; "
            f"got {ends[:10].tolist()}{'...' if ends.size > 10 else ''}"
        )
