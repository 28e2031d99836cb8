"""What every dataset importer shares: the equimanip layout check, a constant gravity key, key
renames, and the checked write of the imported episodes (see docs/datasets.md).

The equimanip layout (world frame, metres; docs/conventions.md) of the keys a policy reads:

    agent_pos   (T, 13)       gripper position + rotation matrix row-major + finger opening [0, 1]
    action      (T, 10)       target position + [R[:,0], R[:,1]] + finger command (+1 close)
    point_cloud (T, N, 3|6)   xyz (+ rgb in [0, 1])
    point_rgb   (T, N, 3)     each point's colour in [0, 1] (same N as point_cloud)
    gravity     (T, 3)        unit direction of gravity
    wrist_rgb   (T, H, W, 3)  uint8 wrist-camera image
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from equimanip.io import recover_dir

from .store import ReplayStore, write_store

__all__ = [
    "LAYOUT",
    "add_gravity",
    "check_layout",
    "check_out",
    "check_range",
    "import_zarr",
    "parse_gravity",
    "parse_renames",
    "write_imported",
]

# key -> (what it holds, per-step shape check)
LAYOUT: dict[str, str] = {
    "agent_pos": "(13,) = gripper position (3) + rotation matrix row-major (9) + opening in [0, 1]",
    "action": "(10,) = target position (3) + 6-D rotation [R[:,0], R[:,1]] (6) + finger ±1",
    "point_cloud": "(N, 3) xyz or (N, 6) xyz + rgb in [0, 1], float",
    "point_rgb": "(N, 3) colour in [0, 1] of each point_cloud point, float",
    "gravity": "(3,) unit direction of gravity, float",
    "wrist_rgb": "(H, W, 3) uint8 image",
}


def _shape_ok(key: str, dtype: np.dtype, shape: tuple[int, ...]) -> bool:
    floating = dtype.kind == "f"
    if key == "agent_pos":
        return floating and shape == (13,)
    if key == "action":
        return floating and shape == (10,)
    if key == "point_cloud":
        return floating and len(shape) == 2 and shape[1] in (3, 6) and shape[0] >= 1
    if key == "point_rgb":
        return floating and len(shape) == 2 and shape[1] == 3
    if key == "gravity":
        return floating and shape == (3,)
    if key == "wrist_rgb":
        return dtype == np.uint8 and len(shape) == 3 and shape[2] == 3
    return True


def check_layout(episodes: Sequence[Mapping[str, np.ndarray]], source: str) -> None:
    """Raise ValueError naming the key, its per-step dtype and shape, and the layout it must
    have, for a key of the equimanip layout (:data:`LAYOUT`) whose arrays do not fit it."""
    if not episodes:
        raise ValueError(f"{source}: no episodes to import")
    first = episodes[0]
    for key, arr in first.items():
        arr = np.asarray(arr)
        if key in LAYOUT and not _shape_ok(key, arr.dtype, tuple(arr.shape[1:])):
            raise ValueError(
                f"{source}: key {key!r} is {arr.dtype}{tuple(arr.shape[1:])} per step, but "
                f"equimanip's {key!r} is {LAYOUT[key]} (docs/datasets.md): convert it, or "
                "import it under another name (--rename)"
            )
    if "point_rgb" in first and "point_cloud" in first:
        n_rgb, n_pc = np.shape(first["point_rgb"])[1], np.shape(first["point_cloud"])[1]
        if n_rgb != n_pc:
            raise ValueError(
                f"{source}: point_rgb has {n_rgb} points per step but point_cloud has {n_pc}"
            )


MAX_COORDINATE = 1e3  # metres: a position beyond this is damage or another unit, not a scene

# key -> the coordinates (metres, world frame) in each step's values
_POSITIONS = {
    "agent_pos": lambda a: a[:, :3],
    "action": lambda a: a[:, :3],
    "point_cloud": lambda a: a[..., :3],
}


def check_range(episodes: Sequence[Mapping[str, np.ndarray]], source: str) -> None:
    """Raise ValueError naming key, episode, step and value for a position coordinate of
    ``agent_pos``, ``action`` or ``point_cloud`` beyond ±:data:`MAX_COORDINATE` m: a damaged file
    (a few random bytes decode as 1e34) or a dataset in other units. NaN and inf are refused by
    the store writer, also by name."""
    for i, ep in enumerate(episodes):
        for key, coords in _POSITIONS.items():
            if key not in ep:
                continue
            arr = np.asarray(ep[key])
            if arr.dtype.kind != "f" or arr.ndim < 2:
                continue
            v = coords(arr)
            with np.errstate(invalid="ignore"):
                bad = np.abs(v) > MAX_COORDINATE
            if not bad.any():
                continue
            step = int(np.argmax(bad.reshape(len(v), -1).any(axis=1)))
            value = float(v[step][bad[step]].flat[0])
            raise ValueError(
                f"{source}: key {key!r} holds the coordinate {value:.6g} at episode {i}, step "
                f"{step}: positions are metres in the world frame, refused beyond "
                f"±{MAX_COORDINATE:g} m (a damaged file, or another unit: convert it first)"
            )


def parse_gravity(text: str | Sequence[float] | None) -> np.ndarray | None:
    """``"x,y,z"`` (or three numbers) -> the unit direction (3,) float32; ``None`` / ``"none"``
    -> None. ValueError for anything else (not three finite numbers, a zero vector)."""
    if text is None or (isinstance(text, str) and text.strip().lower() in ("", "none")):
        return None
    parts = text.split(",") if isinstance(text, str) else list(text)
    try:
        g = np.asarray([float(p) for p in parts], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"gravity={text!r} must be three numbers 'x,y,z' (e.g. 0,0,-1)") from e
    norm = float(np.linalg.norm(g)) if g.shape == (3,) else math.nan
    if g.shape != (3,) or not math.isfinite(norm) or norm < 1e-9:
        raise ValueError(
            f"gravity={text!r} must be three finite numbers 'x,y,z', not all zero (e.g. 0,0,-1)"
        )
    return (g / norm).astype(np.float32)


def add_gravity(
    episodes: Sequence[dict[str, np.ndarray]], gravity: np.ndarray | None, source: str
) -> None:
    """Add the constant ``gravity`` (3,) as ``data/gravity`` (T, 3) float32 to every episode, in
    place. A source that already has a ``gravity`` key is refused (which one would be right?)."""
    if gravity is None:
        return
    for i, ep in enumerate(episodes):
        if "gravity" in ep:
            raise ValueError(
                f"{source} already has a 'gravity' key (episode {i}); leave out --gravity"
            )
        length = len(next(iter(ep.values())))
        ep["gravity"] = np.tile(np.asarray(gravity, np.float32), (length, 1))


def parse_renames(items: Iterable[str], what: str = "rename") -> dict[str, str]:
    """``["OLD=NEW", ...]`` -> ``{OLD: NEW}``; ValueError naming a malformed or repeated item."""
    out: dict[str, str] = {}
    for item in items:
        old, sep, new = item.partition("=")
        old, new = old.strip(), new.strip()
        if not sep or not old or not new or "/" in new:
            raise ValueError(f"{what}: {item!r} must be OLD=NEW (NEW a key without '/')")
        if old in out:
            raise ValueError(f"{what}: {old!r} is renamed twice")
        out[old] = new
    if len(set(out.values())) != len(out):
        raise ValueError(f"{what}: two names are renamed to one key: {out}")
    return out


def _is_store(path: Path) -> bool:
    return any((path / f).is_file() for f in (".zgroup", "zarr.json"))


def check_out(out: Path, *, overwrite: bool, kind: str, is_kind) -> None:
    """Refuse (ValueError) an ``out`` that exists, unless ``overwrite`` and it is a ``kind``
    (``is_kind(out)``): never replace something that is not what this command writes."""
    out = Path(out)
    recover_dir(out, clean_temp=True)
    if not out.exists():
        return
    if out.is_dir() and not any(out.iterdir()):
        return
    if not overwrite:
        raise ValueError(f"out={str(out)!r} already exists: pass --overwrite to replace it")
    if not (out.is_dir() and is_kind(out)):
        raise ValueError(
            f"out={str(out)!r} exists and is not a {kind}: refusing to replace it (even with "
            "--overwrite); choose another out"
        )


def write_imported(
    out: str | os.PathLike,
    episodes: Sequence[Mapping[str, np.ndarray]],
    meta: Mapping[str, Any],
    *,
    source: str,
    overwrite: bool = False,
) -> Path:
    """Check the episodes against the equimanip layout, then write them atomically to the zarr
    store ``out`` (an existing store is replaced only with ``overwrite``)."""
    out = Path(out)
    check_layout(episodes, source)
    check_range(episodes, source)
    check_out(out, overwrite=overwrite, kind="zarr store", is_kind=_is_store)
    return write_store(out, episodes, meta)


def import_zarr(
    src: str | os.PathLike,
    out: str | os.PathLike,
    *,
    gravity: np.ndarray | None = None,
    rename: Mapping[str, str] | None = None,
    drop: Iterable[str] = (),
    overwrite: bool = False,
) -> Path:
    """Copy a diffusion_policy / DP3-layout zarr store into an equimanip store at ``out``:
    keys renamed (``{old: new}``) or dropped, a constant ``gravity`` added (see
    :func:`add_gravity`), the layout checked. ``out`` may be ``src`` (with ``overwrite``): the
    store is read whole first and replaced atomically."""
    src = Path(src)
    store = ReplayStore.open(src).verify()
    where = f"zarr store {str(src)!r}"
    rename, drop = dict(rename or {}), list(drop)
    for name in [*rename, *drop]:
        if name not in store:
            raise ValueError(f"{where} has no key {name!r} to rename or drop; keys: {store.keys()}")
    keys = [k for k in store.keys() if k not in drop]
    target = {k: rename.get(k, k) for k in keys}
    if len(set(target.values())) != len(target):
        raise ValueError(f"{where}: the renames {rename} make two keys one: {target}")
    episodes = [{target[k]: np.array(v) for k, v in ep.items()} for ep in store.episodes(keys=keys)]
    add_gravity(episodes, gravity, where)
    return write_imported(out, episodes, store.meta(), source=where, overwrite=overwrite)
