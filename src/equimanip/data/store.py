"""The dataset store: diffusion_policy's zarr layout, written atomically, read checked.

Layout (zarr v2 format, readable by zarr 2 and 3 and by diffusion_policy / DP3 / EquiDiff)::

    store.zarr/
      data/<key>          (T_total, ...)  every episode's steps concatenated along time
      meta/episode_ends   (E,) int64      exclusive end index of each episode
      meta/instructions   (E,) <U         optional, one language instruction per episode
      meta/keyframes      (K,) int64      optional, GLOBAL step indices of keyframes (sorted)
      meta/attrs.json                     optional, JSON metadata (task, settings, seeds, ...)
      meta/chunk_crc32.json               CRC-32 of every chunk file as written (equimanip's;
                                          zarr and diffusion_policy ignore it)

Keys used by equimanip (world frame, metres, float32; see docs/conventions.md):
``point_cloud`` (T, N, 3[+3]), ``agent_pos`` (T, 13), ``gravity`` (T, 3) unit direction,
``action`` (T, 10), ``wrist_rgb`` (T, H, W, 3) uint8. Step t holds the observation before action t.

``meta/episode_ends`` is the commit record: readers trust it alone. Steps of ``data/*`` past its
last end, instructions past its length and keyframes past its last step belong to no committed
episode (an append that was interrupted) and are never read. :func:`append_episodes` relies on
this: it writes the new steps past the end, then replaces ``meta/episode_ends/.zarray`` last,
so an interruption at any moment leaves the old episodes or old + new, never a part.

What a reader refuses (:class:`StoreError`, naming the store, the array and the place): a
missing ``data`` group, ``meta/episode_ends`` or required key, inconsistent lengths, a chunk
file missing from disk (zarr would return its fill value, zeros, for it), a chunk that does not
decode, a chunk file whose CRC-32 is not the one recorded in ``meta/chunk_crc32.json`` when it
was written (a flipped bit that blosc would decode silently), and a NaN or inf value (named by
episode and step). Chunks are listed when the store is
opened; an array is decoded and checked, chunk by chunk, when it is first read (datasets here
are small: a reader loads each array into memory).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import shutil
import zlib
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from equimanip.io import recover_dir, replace_dir, temp_sibling, write_text_atomic

from ._lock import StoreLock

__all__ = ["ReplayStore", "StoreError", "append_episodes", "write_store"]

_CHUNK_BYTES = 4 << 20  # data chunks along time
_READ_BYTES = 64 << 20  # rows decoded per read call (several chunks, decoded concurrently)
_META_CHUNK = 4096  # entries per chunk of meta/episode_ends, meta/keyframes
_INSTR_CHUNK = 1024
CHECKSUMS = "meta/chunk_crc32.json"  # CRC-32 of every chunk file equimanip wrote
_LOCK_WAIT = 120.0  # seconds a writer waits for another one to finish
_INSTR_WIDTH = 64  # meta/instructions' width is a multiple: appends rarely need a wider dtype
# every chunk is written, even one equal to the fill value (zarr >= 2.11 and zarr 3 skip those by
# default), so that a missing chunk file always means damage, never zeros
_ZARR_WRITE = {"array.write_empty_chunks": True}


class StoreError(ValueError):
    """A dataset store that cannot be read as written: a missing key or chunk, a chunk that does
    not decode, a NaN / inf value, inconsistent lengths. The message names the store path, the
    array and the place (chunk, or episode and step)."""


class ReplayStore:
    """Episodes of a diffusion_policy-layout store, in memory.

    Attributes:
        path: where it was read from (``None`` for an in-memory store).
        episode_ends: (E,) int64, exclusive end step of each episode.
        instructions: list of E strings, or ``None``.
        keyframes_global: (K,) int64 global step indices of keyframes, or ``None``.
        attrs: JSON metadata (``{}`` when absent).

    Every array is checked finite (float dtypes): an in-memory store's when it is built, an
    opened store's when it is first read.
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
        _lazy: Mapping[str, Any] | None = None,
        _crcs: Mapping[str, Any] | None = None,
    ) -> None:
        self.path = None if path is None else Path(path)
        self._crcs = dict(_crcs or {})  # {array: {chunk key: [CRC-32, ...]}} (CHECKSUMS)
        self._data: dict[str, np.ndarray] = dict(data)
        self._lazy = dict(_lazy or {})  # {key: zarr array}, read on first access
        self.episode_ends = np.asarray(episode_ends, dtype=np.int64).reshape(-1)
        _check_episode_ends(self.episode_ends, self._where())
        self.instructions = None if instructions is None else [str(s) for s in instructions]
        if self.instructions is not None and len(self.instructions) != self.n_episodes:
            raise StoreError(
                f"{self._where()}: meta/instructions has {len(self.instructions)} entries "
                f"for {self.n_episodes} episodes"
            )
        self.keyframes_global = (
            None if keyframes is None else np.asarray(keyframes, dtype=np.int64).reshape(-1)
        )
        self.attrs = dict(attrs or {})
        for key, arr in self._data.items():
            self._check_len(key, arr)
            _check_finite(arr, f"data/{key}", 0, self._where(), self.episode_ends)

    # ---------------------------------------------------------------- construction
    @classmethod
    def open(
        cls,
        path: str | os.PathLike,
        *,
        required: Iterable[str] = ("action",),
        missing_chunks: str = "error",
    ) -> ReplayStore:
        """Open a store directory written by :func:`write_store` or by diffusion_policy.

        Args:
            path: the store directory.
            required: keys that must exist under ``data/``.
            missing_chunks: ``"error"`` (default): a chunk file missing from disk raises;
                ``"fill"``: it reads as the array's fill value, as zarr does (for a store from
                a writer that skips chunks equal to the fill value, to rewrite it).

        Raises StoreError naming the path and the array for a store that is not a zarr group,
        lacks ``data/``, ``meta/episode_ends`` or a required key, has inconsistent lengths,
        or a missing / undecodable chunk of its metadata or a missing chunk of its data.
        """
        if missing_chunks not in ("error", "fill"):
            raise ValueError(f"missing_chunks={missing_chunks!r} must be 'error' or 'fill'")
        path = Path(path)
        recover_dir(path)
        recover_dir(path / "meta" / "instructions")  # a wider-dtype rewrite (append)
        if not path.exists():
            raise StoreError(f"dataset store path={str(path)!r} does not exist")
        try:
            root = zarr.open_group(str(path), mode="r", use_consolidated=False)
        except Exception as e:  # zarr raises several types for "not a group"
            raise StoreError(f"dataset store path={str(path)!r} is not a zarr group: {e}") from e
        where = _where(path)
        if not _has_member(path, "meta"):
            raise StoreError(f"{where} has no 'meta/episode_ends' (not in diffusion_policy layout)")
        if not _has_member(path, "data"):
            raise StoreError(f"{where} has no 'data' group")
        crcs = _read_crcs(path)
        meta = {name: _open_array(root, path, name) for name in _member_arrays(path, "meta")}
        for name, arr in meta.items():
            _check_chunks(arr, path, name, None, missing_chunks)
        ends = _read_episode_ends(meta, path, crcs)
        n_steps = int(ends[-1]) if len(ends) else 0
        data = {}
        for name in _member_arrays(path, "data"):
            arr = _open_array(root, path, name)
            if arr.ndim == 0 or arr.shape[0] < n_steps:
                raise StoreError(
                    f"{where}: {name} has {arr.shape[0] if arr.ndim else 0} steps but "
                    f"meta/episode_ends ends at {n_steps}"
                )
            _check_chunks(arr, path, name, n_steps, missing_chunks)
            data[name.split("/", 1)[1]] = arr
        for key in required:
            if key not in data:
                raise StoreError(
                    f"{where} has no 'data/{key}' (a diffusion_policy-layout store holds "
                    f"data/action and meta/episode_ends); keys under data/: {sorted(data)}"
                )
        return cls(
            {},
            ends,
            instructions=_read_instructions(meta.get("meta/instructions"), len(ends), path, crcs),
            keyframes=_read_keyframes(meta.get("meta/keyframes"), n_steps, path, crcs),
            attrs=_read_attrs(path),
            path=path,
            _lazy=data,
            _crcs=crcs,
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
        return sorted(set(self._data) | set(self._lazy))

    def __contains__(self, key: str) -> bool:
        return key in self._data or key in self._lazy

    def __getitem__(self, key: str) -> np.ndarray:
        """The whole array ``data/<key>``, (T_total, ...), loaded into memory once (decoded and
        checked finite chunk by chunk; StoreError names the chunk, or the episode and step)."""
        if key not in self._data:
            if key not in self._lazy:
                raise ValueError(
                    f"{self._where()} has no key {key!r} under data/; keys: {self.keys()}"
                )
            self._data[key] = _read(
                self._lazy[key],
                f"data/{key}",
                self.n_steps,
                self.path,
                self.episode_ends,
                crcs=self._crcs.get(f"data/{key}"),
            )
        return self._data[key]

    def spec(self, key: str) -> tuple[np.dtype, tuple[int, ...]]:
        """``(dtype, per-step shape)`` of ``data/<key>``, without reading it."""
        arr = self._data.get(key)
        if arr is None:
            if key not in self._lazy:
                raise ValueError(f"{self._where()} has no key {key!r} under data/")
            arr = self._lazy[key]
        return np.dtype(arr.dtype), tuple(arr.shape[1:])

    def verify(self) -> ReplayStore:
        """Read every array now (each chunk decoded, every value checked finite); returns self."""
        for key in self.keys():
            self[key]
        return self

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
        shapes = {k: self.spec(k)[1] for k in self.keys()}
        return (
            f"ReplayStore(path={str(self.path)!r}, n_episodes={self.n_episodes}, "
            f"n_steps={self.n_steps}, keys={shapes})"
        )

    # ---------------------------------------------------------------- internals
    def _where(self) -> str:
        return _where(self.path)

    def _check_len(self, key: str, arr: np.ndarray) -> None:
        if arr.shape[0] != self.n_steps:
            raise StoreError(
                f"{self._where()}: data/{key} has {arr.shape[0]} steps but "
                f"meta/episode_ends ends at {self.n_steps}"
            )


# -------------------------------------------------------------------- writing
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
        append: add the episodes after those already at ``path`` in place (see
            :func:`append_episodes`; created if missing); without it, a store already at
            ``path`` is replaced.

    A new store is built in a temporary sibling directory and swapped in by renames, so an
    interruption never leaves a half-written store at ``path`` nor damages existing episodes.
    Returns the path.
    """
    path = Path(path)
    with StoreLock(path, wait=_LOCK_WAIT):
        return _write_store(path, episodes, meta, append)


def _write_store(path: Path, episodes, meta, append: bool) -> Path:
    recover_dir(path, clean_temp=True)
    if append and path.exists():
        return append_episodes(path, episodes, meta)
    if len(episodes) == 0:
        raise ValueError("write_store: episodes is empty")
    data, ends = _concat_episodes(episodes, "episodes")
    instr, kf, attrs = _parse_meta(meta, ends)
    _check_new_finite(data, ends)
    tmp = temp_sibling(path)
    try:
        _write_dir(tmp, data, ends, instr, kf, attrs)
        replace_dir(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def append_episodes(
    path: str | os.PathLike,
    episodes: Sequence[Mapping[str, np.ndarray]],
    meta: Mapping[str, Any] | None = None,
) -> Path:
    """Add episodes after those of the store at ``path``, in place (arguments: :func:`write_store`).

    Cost: the new steps (and the last partial chunk of each array), not the old episodes. Order:
    (1) data rows past the committed end, (2) ``meta/attrs.json`` (one rename), (3) the new
    entries of ``meta/instructions`` / ``meta/keyframes`` / ``meta/episode_ends``: their chunk
    files first (beyond the old shapes, unseen), then their ``.zarray`` files, the one of
    ``episode_ends`` last: that single rename commits every new episode. Every file is
    replaced by a rename (zarr 3's local store writes a temporary file first), so an
    interruption at any moment leaves the old episodes intact and none of the new ones, or
    all of them. ``attrs`` may then already hold the new values (collect trims its
    per-episode lists to the committed episodes). One writer at a time: the store's lock
    (:class:`~equimanip.data._lock.StoreLock`) is taken, waiting up to 120 s for another
    writer, then refused naming it.
    """
    path = Path(path)
    with StoreLock(path, wait=_LOCK_WAIT):
        return _append_episodes(path, episodes, meta)


def _append_episodes(path: Path, episodes, meta) -> Path:
    recover_dir(path, clean_temp=True)
    old = ReplayStore.open(path, required=())
    where = old._where()
    if not (path / ".zgroup").is_file():
        raise StoreError(f"{where}: appending in place needs a zarr_format=2 store")
    if not episodes:
        instr, kf, attrs = _parse_meta(meta, np.zeros(0, np.int64))
        if instr or (kf is not None and kf.size):
            raise ValueError("write_store(append=True): meta for no episodes")
        if attrs:
            write_text_atomic(path / "meta" / "attrs.json", _attrs_json({**old.attrs, **attrs}))
        return path
    new_data, new_ends = _concat_episodes(episodes, "episodes")
    instr, kf, attrs = _parse_meta(meta, new_ends)
    _check_appendable(old, new_data, instr, kf)
    _check_new_finite(new_data, new_ends)
    t0 = old.n_steps
    _remove_leftovers(path)
    # consolidated metadata (another tool's) would go stale; zarr falls back to each array's
    (path / ".zmetadata").unlink(missing_ok=True)
    written: dict[str, dict[str, int]] = {}  # the new checksums of every chunk rewritten
    with zarr.config.set(_ZARR_WRITE):
        root = zarr.open_group(str(path), mode="r+", use_consolidated=False)
        for key, rows in new_data.items():  # (1): past the end: invisible until the commit
            arr = root[f"data/{key}"]
            arr.resize((t0 + len(rows), *arr.shape[1:]))
            arr[t0:] = rows
            c = arr.chunks
            grid = [range(t0 // c[0], math.ceil(arr.shape[0] / c[0]))]
            grid += [range(math.ceil(n / k)) for n, k in zip(arr.shape[1:], c[1:])]
            keys = [arr.metadata.encode_chunk_key(i) for i in itertools.product(*grid)]
            written[f"data/{key}"] = _chunk_crcs(path / "data" / key, keys)
    # recorded beside the old values: a chunk holding committed rows may have changed (the last,
    # partial one); until the commit below, the old bytes and the new are both right
    _merge_crcs(path, written, keep_old=True)
    if attrs:  # (2)
        write_text_atomic(path / "meta" / "attrs.json", _attrs_json({**old.attrs, **attrs}))
    updates: dict[str, np.ndarray] = {}  # (3), in this order: episode_ends last
    if instr is not None:
        values = np.asarray(list(old.instructions or []) + instr)
        width = np.dtype(_open_meta(path, "instructions").dtype)
        if width.kind == "U" and values.dtype.itemsize > width.itemsize:
            # wider dtype: a new array, swapped in whole
            written["meta/instructions"] = _rewrite_instructions(path, values)
        else:
            updates["instructions"] = values
    if kf is not None:
        updates["keyframes"] = np.concatenate([old.keyframes_global, kf + t0])
    updates["episode_ends"] = np.concatenate([old.episode_ends, new_ends + t0])
    # the committed lengths: entries past them (an interrupted append's) are rewritten
    n_kf = 0 if old.keyframes_global is None else len(old.keyframes_global)
    committed = {"instructions": old.n_episodes, "keyframes": n_kf, "episode_ends": old.n_episodes}
    written.update(_commit_meta(path, updates, committed))
    _merge_crcs(path, written, keep_old=False)  # committed: only the new bytes are right
    return path


def _check_new_finite(data: Mapping[str, np.ndarray], ends: np.ndarray) -> None:
    """A store never takes in a NaN / inf: it could not be read back."""
    for key, arr in data.items():
        _check_finite(arr, f"data/{key}", 0, "write_store: the new episodes", ends)


def _check_appendable(old: ReplayStore, new_data, instr, kf) -> None:
    where = repr(str(old.path))
    old_keys, new_keys = old.keys(), sorted(new_data)
    if old_keys != new_keys:
        raise ValueError(
            f"write_store(append=True): new episodes have keys {new_keys} but "
            f"{where} has keys {old_keys}"
        )
    for k in new_keys:
        (dtype, shape), b = old.spec(k), new_data[k]
        if shape != b.shape[1:] or dtype != b.dtype:
            raise ValueError(
                f"write_store(append=True): data/{k} is {b.dtype}{tuple(b.shape[1:])} "
                f"per step but {where} holds {dtype}{shape}"
            )
    for name, old_v, new_v in (
        ("instructions", old.instructions, instr),
        ("keyframes", old.keyframes_global, kf),
    ):
        if (old_v is None) != (new_v is None):
            has = "has" if old_v is not None else "has no"
            raise ValueError(
                f"write_store(append=True): {where} {has} meta/{name} but "
                f"meta[{name!r}] is {'missing' if new_v is None else 'given'}"
            )


def _commit_meta(
    path: Path, updates: dict[str, np.ndarray], committed: dict[str, int]
) -> dict[str, dict[str, int]]:
    """Set the 1-D arrays ``meta/<name>`` to ``updates[name]``, whose first ``committed[name]``
    entries are those on disk: stage each in a temporary array with the same metadata, move
    its chunk files from the one holding entry ``committed[name]`` on (past what readers
    trust), then its ``.zarray``, in the order of ``updates`` (the last rename commits)."""
    staging = temp_sibling(path)
    try:
        staged = []
        for name, values in updates.items():
            dst = path / "meta" / name
            zmeta = json.loads((dst / ".zarray").read_text())
            zmeta["shape"] = [len(values)]
            tmp = staging / name
            tmp.mkdir(parents=True)
            (tmp / ".zarray").write_text(json.dumps(zmeta))
            with zarr.config.set(_ZARR_WRITE):
                arr = zarr.open_array(str(tmp), mode="r+", zarr_format=2)
                arr[:] = np.asarray(values, dtype=arr.dtype)
            chunk = arr.chunks[0]
            first = committed[name] // chunk
            keys = [arr.metadata.encode_chunk_key((i,)) for i in range(first, arr.nchunks)]
            staged.append((dst, tmp, keys))
        crcs = {f"meta/{dst.name}": _chunk_crcs(tmp, keys) for dst, tmp, keys in staged}
        _merge_crcs(path, crcs, keep_old=True)
        for dst, tmp, keys in staged:  # beyond the old shapes: no reader sees them yet
            for key in keys:
                (dst / key).parent.mkdir(parents=True, exist_ok=True)
                _rename(tmp / key, dst / key)
        for dst, tmp, _ in staged:
            _rename(tmp / ".zarray", dst / ".zarray")
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return crcs


def _rename(src: Path, dst: Path) -> None:
    os.replace(src, dst)  # atomic; replaces dst


def _rewrite_instructions(path: Path, values: np.ndarray) -> dict[str, int]:
    dst = path / "meta" / "instructions"
    tmp = temp_sibling(path)
    try:
        root = zarr.open_group(str(tmp), mode="w", zarr_format=2)
        _create(root, "instructions", _instructions_array(values.tolist()), (_INSTR_CHUNK,))
        crcs = _chunk_crcs(tmp / "instructions")
        _merge_crcs(path, {"meta/instructions": crcs}, keep_old=True)
        replace_dir(tmp / "instructions", dst)  # ReplayStore.open recovers a half-done swap
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return crcs


def _open_meta(path: Path, name: str):
    return zarr.open_array(str(path / "meta" / name), mode="r", zarr_format=2)


_LEFTOVER = re.compile(r"\.[0-9a-f]{32}\.partial$|\.tmp-[0-9a-f]{8}$")


def _remove_leftovers(path: Path) -> None:
    """Temporary files of an interrupted write (zarr's ``*.<uuid>.partial``, ours ``*.tmp-*``)."""
    for dirpath, _, files in os.walk(path):
        for f in files:
            if _LEFTOVER.search(f):
                os.unlink(os.path.join(dirpath, f))


def _create(group, name: str, arr: np.ndarray, chunks: tuple[int, ...]) -> None:
    group.create_array(name, data=arr, chunks=chunks, config={"write_empty_chunks": True})


def _instructions_array(instructions: Sequence[str]) -> np.ndarray:
    longest = max([1] + [len(s) for s in instructions])
    width = _INSTR_WIDTH * math.ceil(longest / _INSTR_WIDTH)
    return np.asarray(instructions, dtype=f"<U{width}")


def _attrs_json(attrs: Mapping[str, Any]) -> str:
    return json.dumps(attrs, indent=1, default=str)


def _write_dir(path, data, ends, instructions, keyframes, attrs) -> None:
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    g = root.require_group("data")
    for key, arr in data.items():
        row = max(1, int(np.prod(arr.shape[1:])) * arr.dtype.itemsize)
        chunk_t = int(max(1, min(arr.shape[0], _CHUNK_BYTES // row)))
        _create(g, key, np.ascontiguousarray(arr), (chunk_t, *arr.shape[1:]))
    m = root.require_group("meta")
    _create(m, "episode_ends", np.asarray(ends, dtype=np.int64), (_META_CHUNK,))
    if instructions is not None:
        _create(m, "instructions", _instructions_array(instructions), (_INSTR_CHUNK,))
    if keyframes is not None:
        _create(m, "keyframes", np.asarray(keyframes, dtype=np.int64), (_META_CHUNK,))
    if attrs:
        (Path(path) / "meta" / "attrs.json").write_text(_attrs_json(attrs))
    _write_crcs(Path(path), _all_crcs(Path(path)))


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


# -------------------------------------------------------------------- checked reading
def _where(path: Path | None) -> str:
    return "in-memory store" if path is None else f"dataset store {str(path)!r}"


def _check_episode_ends(ends: np.ndarray, where: str) -> None:
    if ends.size and (ends[0] < 1 or np.any(np.diff(ends) < 1)):
        raise StoreError(
            f"{where}: meta/episode_ends must be strictly increasing and >= 1; "
            f"got {ends[:10].tolist()}{'...' if ends.size > 10 else ''}"
        )


def _read_int_array(arr, key: str, path: Path, crcs) -> np.ndarray:
    """The whole 1-D integer array ``key`` (checksums verified) as int64."""
    if arr.ndim != 1 or arr.dtype.kind not in "iu":
        raise StoreError(
            f"{_where(path)}: {key} must be a 1-D integer array; got {arr.dtype}{tuple(arr.shape)}"
        )
    return _read(arr, key, arr.shape[0], path, crcs=crcs.get(key)).astype(np.int64)


def _read_episode_ends(meta: Mapping[str, Any], path: Path, crcs) -> np.ndarray:
    arr = meta.get("meta/episode_ends")
    if arr is None:
        if _has_member(path, "meta/episode_ends"):
            raise StoreError(f"{_where(path)}: meta/episode_ends is a group, not an array")
        raise StoreError(
            f"{_where(path)} has no 'meta/episode_ends' (not in diffusion_policy layout)"
        )
    ends = _read_int_array(arr, "meta/episode_ends", path, crcs)
    _check_episode_ends(ends, _where(path))
    return ends


def _read_instructions(arr, n_episodes: int, path: Path, crcs) -> list[str] | None:
    """The first ``n_episodes`` instructions (later ones belong to an uncommitted append)."""
    if arr is None:
        return None
    if arr.ndim != 1 or arr.shape[0] < n_episodes:
        raise StoreError(
            f"{_where(path)}: meta/instructions has {arr.shape[0] if arr.ndim else 0} entries "
            f"for {n_episodes} episodes"
        )
    values = _read(arr, "meta/instructions", n_episodes, path, crcs=crcs.get("meta/instructions"))
    return [str(s) for s in values.tolist()]


def _read_keyframes(arr, n_steps: int, path: Path, crcs) -> np.ndarray | None:
    """Keyframes before ``n_steps`` (later ones belong to an uncommitted append)."""
    if arr is None:
        return None
    kf = _read_int_array(arr, "meta/keyframes", path, crcs)
    return kf[kf < n_steps]


def _read_attrs(path: Path) -> dict[str, Any]:
    file = path / "meta" / "attrs.json"
    if not file.exists():
        return {}
    try:
        return json.loads(file.read_text())
    except (ValueError, OSError) as e:
        raise StoreError(f"{_where(path)}: meta/attrs.json is not valid JSON: {e}") from e


def _has_member(path: Path, name: str) -> bool:
    p = path / name
    return p.is_dir() and any((p / f).is_file() for f in (".zgroup", ".zarray", "zarr.json"))


def _member_arrays(path: Path, group: str) -> list[str]:
    """``group/<name>`` of each array directory in ``group`` (listed on disk: zarr's own listing
    fails as a whole on one damaged member, without naming it)."""
    names = []
    for p in sorted((path / group).iterdir()):
        if p.is_dir() and not p.name.startswith("."):
            if (p / ".zarray").is_file() or _is_v3_array(p):
                names.append(f"{group}/{p.name}")
    return names


def _is_v3_array(p: Path) -> bool:
    try:
        return json.loads((p / "zarr.json").read_text()).get("node_type") == "array"
    except (OSError, ValueError):
        return (p / "zarr.json").is_file()  # damaged: let _open_array name it


def _open_array(root, path: Path, name: str):
    try:
        arr = root[name]
    except Exception as e:
        raise StoreError(
            f"{_where(path)}: {name} cannot be opened (damaged metadata?): {type(e).__name__}: {e}"
        ) from e
    if not isinstance(arr, zarr.Array):
        raise StoreError(f"{_where(path)}: {name} is a group, not an array")
    return arr


def _check_chunks(arr, path: Path, name: str, n_rows: int | None, missing: str) -> None:
    """Every chunk file that rows ``[0, n_rows)`` (all rows: ``None``) need exists on disk, and a
    blosc chunk has the size its header records.

    zarr reads an absent chunk as the fill value by design, so a deleted file would read as
    zeros; and blosc decodes a truncated chunk without an error, into wrong values. This lists
    the array's directory once, compares it with the chunk grid and reads 16 bytes per chunk.
    """
    grid_chunks = getattr(arr, "shards", None) or arr.chunks
    grid = [math.ceil(s / c) for s, c in zip(arr.shape, grid_chunks)]
    if grid and n_rows is not None:
        grid[0] = math.ceil(n_rows / grid_chunks[0])
    if any(g == 0 for g in grid):
        return
    array_dir = path / name
    present = set()
    for dirpath, _, files in os.walk(array_dir):
        rel = Path(dirpath).relative_to(array_dir).as_posix()
        present.update(f if rel == "." else f"{rel}/{f}" for f in files)
    compressor = getattr(arr.metadata, "compressor", None)  # zarr v2 arrays only
    blosc = getattr(compressor, "codec_id", None) == "blosc"
    for idx in itertools.product(*(range(g) for g in grid)):
        key = arr.metadata.encode_chunk_key(idx)
        if key not in present:
            if missing == "fill":
                continue
            rows = ""
            if grid_chunks:
                c = grid_chunks[0]
                rows = f" (rows {idx[0] * c}..{min((idx[0] + 1) * c, arr.shape[0]) - 1})"
            raise StoreError(
                f"{_where(path)}: {name} chunk {key}{rows} is missing from disk "
                f"({str(array_dir / key)!r}): a deleted or lost file, or a writer that skips "
                f"chunks equal to the fill value (write_empty_chunks=False, the default of "
                "zarr >= 2.11 and of zarr 3). "
                f"zarr would read it as {arr.fill_value!r}; refusing. Rewrite the store with "
                "write_empty_chunks=True, or open it with missing_chunks='fill' if that chunk "
                "is known to hold only the fill value"
            )
        if blosc:
            _check_blosc_size(array_dir / key, path, name, key)


def _check_blosc_size(file: Path, path: Path, name: str, key: str) -> None:
    with open(file, "rb") as f:
        header = f.read(16)  # blosc 1 header: ..., bytes 12:16 = compressed size, little endian
        size = f.seek(0, os.SEEK_END)
    recorded = int.from_bytes(header[12:16], "little") if len(header) == 16 else None
    if recorded != size:
        raise StoreError(
            f"{_where(path)}: {name} chunk {key} ({str(file)!r}) is truncated or damaged: "
            f"{size} bytes, its blosc header records {recorded}; blosc would decode it into "
            "wrong values. Restore the store from a copy or collect it again"
        )


def _read(
    arr,
    name: str,
    n_rows: int,
    path: Path | None,
    ends: np.ndarray | None = None,
    *,
    crcs: Mapping[str, list[int]] | None = None,
):
    """Rows ``[0, n_rows)`` of ``arr`` as numpy, read in slabs of whole chunks; a chunk that does
    not decode, a chunk file whose CRC-32 is not the one recorded when it was written (``crcs``,
    from :data:`CHECKSUMS`) and (float arrays, with ``ends``) a NaN / inf raise StoreError
    naming it."""
    out = np.empty((n_rows, *arr.shape[1:]), dtype=arr.dtype)
    if n_rows == 0:
        return out
    chunk = arr.chunks[0]
    row_bytes = max(1, out[:1].nbytes)
    step = chunk * max(1, _READ_BYTES // (chunk * row_bytes))
    for start in range(0, n_rows, step):
        stop = min(start + step, n_rows)
        try:
            block = arr[start:stop]
        except Exception as e:
            raise _decode_error(arr, name, start, stop, path, e) from e
        if crcs and path is not None:
            _check_crcs(arr, name, start, stop, n_rows, path, crcs)
        if ends is not None:
            _check_finite(block, name, start, _where(path), ends)
        out[start:stop] = block
    return out


def _check_crcs(arr, name: str, start: int, stop: int, n_rows: int, path: Path, crcs) -> None:
    """The chunk files holding rows ``[start, stop)`` have a CRC-32 recorded for them.

    A chunk that also holds rows past the committed ``n_rows`` of an array longer than that
    (an append interrupted after writing its rows, before recording their checksums) may differ:
    it is not held against the store."""
    c = arr.chunks
    trailing = [range(math.ceil(s / k)) for s, k in zip(arr.shape[1:], c[1:])]
    for idx in itertools.product(range(start // c[0], math.ceil(stop / c[0])), *trailing):
        key = arr.metadata.encode_chunk_key(idx)
        want = crcs.get(key)
        if not want:
            continue
        file = path / name / key
        got = _crc_of(file)
        if got in want:
            continue
        if arr.shape[0] > n_rows and (idx[0] + 1) * c[0] > n_rows:
            continue  # holds an uncommitted append's rows
        rows = f"rows {idx[0] * c[0]}..{min((idx[0] + 1) * c[0], arr.shape[0]) - 1}"
        raise StoreError(
            f"{_where(path)}: {name} chunk {key} ({rows}, {str(file)!r}) has CRC-32 "
            f"{got:08x}, not the {want[-1]:08x} recorded when it was written ({CHECKSUMS}): "
            "its bytes changed (a flipped bit, a damaged disk or copy). Restore the store from "
            f"a copy or collect it again; if another tool rewrote the store on purpose, delete "
            f"{CHECKSUMS} to read it unchecked"
        )


def _crc_of(file: Path) -> int:
    crc = 0
    with open(file, "rb") as f:
        while block := f.read(1 << 22):
            crc = zlib.crc32(block, crc)
    return crc


def _chunk_crcs(array_dir: Path, keys: Iterable[str] | None = None) -> dict[str, int]:
    """CRC-32 of the chunk files ``keys`` of an array (default: every file but metadata)."""
    if keys is None:
        keys = []
        for dirpath, _, files in os.walk(array_dir):
            rel = Path(dirpath).relative_to(array_dir).as_posix()
            keys += [f if rel == "." else f"{rel}/{f}" for f in files if not f.startswith(".")]
        keys = [k for k in keys if not _LEFTOVER.search(k)]
    return {k: _crc_of(array_dir / k) for k in keys if (array_dir / k).is_file()}


def _read_crcs(path: Path) -> dict[str, dict[str, list[int]]]:
    """The recorded checksums ``{array: {chunk key: [CRC-32, ...]}}``; ``{}`` for a store
    without them (another writer's)."""
    file = path / CHECKSUMS
    if not file.is_file():
        return {}
    try:
        table = json.loads(file.read_text())
        arrays = table["arrays"]
        return {
            str(name): {str(k): [int(x) for x in v] for k, v in chunks.items()}
            for name, chunks in arrays.items()
        }
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise StoreError(
            f"{_where(path)}: {CHECKSUMS} cannot be read ({type(e).__name__}: {e}); restore it "
            "from a copy, or delete it to read the store unchecked"
        ) from e


def _write_crcs(path: Path, table: Mapping[str, Mapping[str, list[int]]]) -> None:
    body = {
        "format": "equimanip chunk checksums",
        "algorithm": "crc32",
        "about": "zlib.crc32 of each chunk file, as written; a reader refuses a chunk whose "
        "file has none of the listed values",
        "arrays": {n: dict(sorted(c.items())) for n, c in sorted(table.items())},
    }
    write_text_atomic(path / CHECKSUMS, json.dumps(body, separators=(",", ":")))


def _all_crcs(path: Path) -> dict[str, dict[str, list[int]]]:
    """Checksums of every chunk of every array of the store at ``path``."""
    return {
        name: {k: [v] for k, v in _chunk_crcs(path / name).items()}
        for group in ("data", "meta")
        for name in _member_arrays(path, group)
    }


def _merge_crcs(path: Path, new: Mapping[str, Mapping[str, int]], *, keep_old: bool) -> None:
    """Record ``new`` checksums: beside the old ones (``keep_old``, before the files change, so
    that an interruption leaves either accepted) or instead of them (after the commit)."""
    table = _read_crcs(path)
    if not table:
        return  # a store without checksums (another writer's) stays without
    for name, chunks in new.items():
        entry = table.setdefault(name, {})
        for key, crc in chunks.items():
            old = entry.get(key, []) if keep_old else []
            entry[key] = [*[x for x in old if x != crc], crc]
    _write_crcs(path, table)


def _decode_error(arr, name: str, start: int, stop: int, path, error: Exception) -> StoreError:
    """Find which chunk of rows ``[start, stop)`` fails to decode (this is the error path)."""
    c = arr.chunks
    trailing = [range(math.ceil(s / k)) for s, k in zip(arr.shape[1:], c[1:])]
    which = f"of rows {start}..{stop - 1}"
    for idx in itertools.product(range(start // c[0], math.ceil(stop / c[0])), *trailing):
        try:
            arr.get_block_selection(idx)
        except Exception as e:
            key, error = arr.metadata.encode_chunk_key(idx), e
            which = f"{key} ({str(path / name / key)!r})" if path is not None else key
            break
    return StoreError(
        f"{_where(path)}: {name} chunk {which} could not be decoded "
        f"({type(error).__name__}: {error}): the file is damaged; restore the store from a "
        "copy or collect it again"
    )


def _check_finite(block: np.ndarray, name: str, start: int, where: str, ends) -> None:
    """Raise StoreError naming the episode and step of the first NaN / inf in ``block``, whose
    first row is global step ``start``."""
    if block.dtype.kind not in "fc" or block.size == 0:
        return
    # one vectorised reduction, no temporary: a NaN or inf anywhere makes the sum non-finite
    # (a finite sum that overflows only costs the exact search below)
    with np.errstate(over="ignore", invalid="ignore"):
        if np.isfinite(block.sum()):
            return
    bad = ~np.isfinite(block.reshape(len(block), -1)).all(axis=1)
    if not bad.any():
        return
    row = int(np.argmax(bad))
    step = start + row
    ep = int(np.searchsorted(ends, step, side="right"))
    local = step - (int(ends[ep - 1]) if ep > 0 else 0)
    word = "NaN" if np.isnan(block[row]).any() else "inf"
    raise StoreError(
        f"{where}: {name} holds {word} at episode {ep}, step {local} (global {step}); "
        "a sensor or simulator fault: drop or re-collect that episode"
    )
