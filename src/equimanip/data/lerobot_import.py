"""LeRobot v3.0 import: :func:`read_lerobot` (dataset directory -> episodes + meta for
:func:`~equimanip.data.store.write_store`), lenient where LeRobot's writer is strict and
cross-checking ``meta/episodes`` / ``meta/tasks.parquet`` when present. The layout is described
in :mod:`equimanip.data.lerobot`."""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from . import _video
from ._convert import add_gravity
from ._lerobot_format import _DEFAULT, OURS, _default_key, _pa

__all__ = ["ROTATION_TOL", "read_lerobot"]


def read_lerobot(
    root: str | os.PathLike,
    *,
    rename: Mapping[str, str] | None = None,
    drop: Iterable[str] = (),
    gravity: np.ndarray | None = None,
    notes: list[str] | None = None,
    video_size: tuple[int, int] | None = None,
    kinematics: str | os.PathLike | None = None,
    ee_site: str | None = None,
    gripper_joint: str | None = None,
) -> tuple[list[dict[str, np.ndarray]], dict[str, Any]]:
    """Read a LeRobot v3 dataset directory into ``(episodes, meta)`` for :func:`write_store`.

    Args:
        rename: ``{feature: store key}`` overriding the default mapping (module docstring).
        drop: features to leave out.
        gravity: a constant unit gravity direction (3,) added as the ``gravity`` key.
        notes: if given, a line is appended for each feature not imported because it holds no
            numbers (LeRobot 0.6's ``language`` annotations, audio, a text feature not used as
            the instructions), and for a text feature used as the instructions.
        video_size: (H, W) to resize video frames to while decoding (e.g. a policy's image
            size); default their size in the files.
        kinematics: a robot model (MJCF .xml or URDF) for a dataset whose state (the feature
            imported as ``agent_pos``, ``observation.state`` by default) holds joint positions:
            its columns are the model's hinge / slide joints in model order (then the gripper,
            unless ``gripper_joint`` is one of them), turned into the 13-value gripper pose by
            forward kinematics to ``ee_site`` (:class:`equimanip.data.kinematics.Kinematics`);
            a width that does not fit the model is refused by name.
        ee_site: the end-effector site (or body) of ``kinematics`` whose pose is ``agent_pos``.
        gripper_joint: the model joint whose position, normalised by its range, is the finger
            opening; default the state's last column, normalised over the dataset.

    Without ``kinematics``, a 13-value state whose rotation block (values 3..11 as a row-major
    3x3) is not a rotation (|R R^T - I| > 1e-3 or det < 0) is refused naming the episode and
    frame: it is not the gripper pose the policies read (joint positions, most often).

    Video features (mp4 files under ``videos/``) are decoded with PyAV (``pip install av``)
    into uint8 (T, H, W, 3) arrays, e.g. ``observation.images.wrist`` -> ``wrist_rgb``.

    Text features (dtype ``string``) are instructions where the dataset has no
    ``meta/tasks.parquet`` and the text is one string per episode; other non-numeric features
    are skipped with a note.

    A dataset that :func:`export_lerobot` wrote (it has ``meta/equimanip.json``) comes back
    exactly: keys, dtypes, shapes, instructions, keyframes and attrs. Raises ValueError naming
    the file, feature, episode or frame for a dataset that is not v3, a missing or damaged file,
    a video feature, frames that do not match ``meta/episodes`` or ``info.json``, or an episode
    with several tasks.
    """
    pa, pq = _pa()
    root = Path(root)
    where = f"LeRobot dataset {str(root)!r}"
    info = _read_info(root, where)
    features: dict[str, dict[str, Any]] = info["features"]
    rename, drop = dict(rename or {}), list(drop)
    for name in [*rename, *drop]:
        if name not in features:
            raise ValueError(
                f"{where} has no feature {name!r} to rename or drop; features: {sorted(features)}"
            )
    ours = _read_ours(root, where)
    plan = _import_plan(features, ours, rename, drop, where)  # feature -> (key, dtype, shape)
    notes = [] if notes is None else notes
    fk, fk_feature = _kinematics_plan(plan, kinematics, ee_site, gripper_joint, where)
    text, skipped = _non_numeric(features, plan, ours, rename, drop, where)
    notes.extend(skipped)
    video = [f for f in plan if features[f]["dtype"] == "video"]  # mp4 files, not parquet
    columns = [*(f for f in plan if f not in video), "episode_index", "frame_index", "index"]
    columns.append("task_index")
    frames = _read_frames(pa, pq, root, columns, plan, where)
    order = np.argsort(frames["index"], kind="stable")
    frames = {k: v[order] for k, v in frames.items()}
    if np.any(np.diff(frames["index"]) <= 0):
        raise ValueError(f"{where}: the 'index' column repeats a frame index")
    starts, ids = _episode_runs(frames, where)
    n = len(frames["index"])
    if info.get("total_frames") not in (None, n):
        raise ValueError(
            f"{where}: meta/info.json has total_frames={info['total_frames']} but the data files "
            f"hold {n} frames (a partly copied dataset?)"
        )
    if info.get("total_episodes") not in (None, len(ids)):
        raise ValueError(
            f"{where}: meta/info.json has total_episodes={info['total_episodes']} but the data "
            f"files hold {len(ids)} episodes"
        )
    bounds = list(zip(starts, [*starts[1:], n]))
    _check_episode_table(pq, root, ids, bounds, where)
    if fk is not None:
        unit = fk.unit_note(frames[fk_feature])
        if unit is not None:
            notes.append(f"{fk_feature}: {unit}")
        frames[fk_feature] = fk.agent_pos(frames[fk_feature])
        notes.append(
            f"{fk_feature} (joint positions {fk.joints}"
            + ("" if fk.gripper_joint else " + gripper")
            + f") -> agent_pos: the pose of {ee_site!r} in {fk.name} by forward kinematics"
        )
    else:
        _check_pose(plan, frames, ids, starts, where)
    instructions = None
    if ours is None or ours.get("instructions", True):
        instructions = _instructions(pa, pq, root, frames["task_index"], ids, bounds, where)
    if instructions is None and text:
        instructions = _text_instructions(pq, root, text, bounds, ids, where, notes)
    else:
        notes.extend(
            f"text feature {f!r} is not imported: the episodes' tasks (meta/tasks.parquet) are "
            "their instructions"
            for f in text
        )
    episodes = [
        {key: frames[feature][a:b] for feature, (key, _, _) in plan.items() if feature not in video}
        for a, b in bounds
    ]
    if video:
        rows = _episode_rows(pq, root, where)
        lengths = [b - a for a, b in bounds]
        for feature in video:
            key, _, shape = plan[feature]
            clips = _video.decode_video_feature(
                root, info, feature, rows, ids, lengths, shape, video_size, where
            )
            for ep, clip in zip(episodes, clips):
                ep[key] = clip
    add_gravity(episodes, gravity, where)
    if ours is not None:
        attrs = dict(ours.get("attrs") or {})
    else:
        attrs = {
            "source": "lerobot",
            "source_path": str(root),
            "control_hz": info.get("fps"),
            "robot_type": info.get("robot_type"),
            "lerobot_episode_index": [int(i) for i in ids],
        }
        if fk is not None:
            attrs["kinematics"] = {
                "model": str(fk.path),
                "ee_site": ee_site,
                "gripper_joint": gripper_joint,
                "joints": fk.joints,
            }
    meta: dict[str, Any] = {"attrs": attrs}
    if instructions is not None:
        meta["instructions"] = instructions
    if ours is not None and ours.get("keyframes") is not None:
        meta["keyframes"] = ours["keyframes"]
    return episodes, meta


def _agent_pos_feature(plan) -> str | None:
    return next((f for f, (key, _, _) in plan.items() if key == "agent_pos"), None)


def _kinematics_plan(plan, kinematics, ee_site, gripper_joint, where):
    """The :class:`Kinematics` and the feature it turns into ``agent_pos`` (None, None without
    ``kinematics``); the plan's entry for that feature becomes float32 (13,)."""
    if kinematics is None:
        if ee_site is not None or gripper_joint is not None:
            raise ValueError("--ee-site / --gripper-joint need --kinematics MODEL")
        return None, None
    if ee_site is None:
        raise ValueError(
            "--kinematics needs --ee-site NAME: the model's end-effector site (or body)"
        )
    from .kinematics import Kinematics

    feature = _agent_pos_feature(plan)
    if feature is None:
        raise ValueError(
            f"{where}: --kinematics turns the joint positions imported as agent_pos "
            "(observation.state by default) into the gripper pose, but no feature is imported "
            "as agent_pos (use --rename FEATURE=agent_pos)"
        )
    fk = Kinematics(kinematics, ee_site, gripper_joint)
    key, _, shape = plan[feature]
    fk.check_width(int(np.prod(shape)) if shape else 1, feature, where)
    plan[feature] = (key, "float64", (fk.width,))
    return fk, feature


ROTATION_TOL = 1e-3  # |R R^T - I| (max entry) a 13-value state's rotation block may have


def _check_pose(plan, frames, ids, starts, where) -> None:
    """A 13-value ``agent_pos`` must be a pose: refuse the first frame whose rotation block is
    not a rotation, naming episode and frame (NaN is left to the store writer, which names it)."""
    feature = _agent_pos_feature(plan)
    if feature is None or tuple(plan[feature][2]) != (13,):
        return
    r = np.asarray(frames[feature][:, 3:12], dtype=np.float64).reshape(-1, 3, 3)
    err = np.abs(r @ r.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(r)
    bad = np.flatnonzero((err > ROTATION_TOL) | (det < 0))
    if not len(bad):
        return
    i = int(bad[0])
    k = int(np.searchsorted(starts, i, side="right")) - 1
    raise ValueError(
        f"{where}: {feature} has 13 values per frame but is not a gripper pose (position + "
        "rotation matrix row-major + opening): its rotation block (values 3..11 as a 3x3) is not "
        f"a rotation at episode {ids[k]}, frame {i - starts[k]} (max |R R^T - I| = "
        f"{err[i]:.3g}, det {det[i]:.3g}; {len(bad)} of {len(r)} frames). If it holds joint "
        "positions, import it with the robot's model: --kinematics MODEL.xml|URDF --ee-site NAME"
    )


def _read_json(path: Path, where: str) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise
    except (OSError, ValueError) as e:
        raise ValueError(f"{where}: {path.name} cannot be read as JSON ({e})") from e


def _read_info(root: Path, where: str) -> dict[str, Any]:
    path = root / "meta" / "info.json"
    if not root.is_dir():
        raise ValueError(f"{where} is not a directory")
    if not path.is_file():
        raise ValueError(f"{where} has no meta/info.json (not a LeRobot dataset)")
    info = _read_json(path, where)
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise ValueError(
            f"{where}: codebase_version={version!r}; equimanip reads LeRobot v3 datasets "
            "(convert a v2.x one with LeRobot's convert_dataset_v21_to_v30 script)"
        )
    features = info.get("features")
    if not isinstance(features, dict) or not features:
        raise ValueError(f"{where}: meta/info.json has no 'features'")
    for name, ft in features.items():
        if not isinstance(ft, dict) or "dtype" not in ft or "shape" not in ft:
            raise ValueError(f"{where}: feature {name!r} in meta/info.json lacks dtype / shape")
    missing = [k for k in ("episode_index", "frame_index", "index") if k not in features]
    if missing:
        raise ValueError(f"{where}: meta/info.json lacks the frame features {missing}")
    return info


def _read_ours(root: Path, where: str) -> dict[str, Any] | None:
    path = root / OURS
    if not path.is_file():
        return None
    ours = _read_json(path, where)
    if ours.get("format") != "equimanip" or not isinstance(ours.get("keys"), dict):
        raise ValueError(f"{where}: {OURS} is not equimanip's (format / keys missing)")
    return ours


def _import_plan(features, ours, rename, drop, where) -> dict[str, tuple[str, str, tuple]]:
    """feature -> (store key, numpy dtype, per-step shape) of every feature to import."""
    plan: dict[str, tuple[str, str, tuple]] = {}
    if ours is not None:
        for key, spec in ours["keys"].items():
            feature = spec.get("feature")
            if feature in drop:
                continue
            if feature not in features:
                raise ValueError(
                    f"{where}: {OURS} lists key {key!r} as feature {feature!r}, which "
                    "meta/info.json does not have (an edited dataset?)"
                )
            key = rename.get(feature, key)
            plan[feature] = (key, spec["dtype"], tuple(spec["shape"]))
    else:
        for feature, ft in features.items():
            if feature in _DEFAULT or feature in drop:
                continue
            kind = str(ft["dtype"])
            if kind in _TEXT or kind in _SKIPPED or not _numeric(kind) and kind not in _ARRAYS:
                continue  # text and other non-numeric columns: see _non_numeric
            dtype = "uint8" if kind in _ARRAYS else kind
            plan[feature] = (rename.get(feature, _default_key(feature)), dtype, tuple(ft["shape"]))
    for feature in plan:
        if features[feature]["dtype"] == "video" and not _video.available():
            raise ValueError(
                f"{where}: feature {feature!r} is stored as video (mp4 files), which needs "
                "PyAV to decode (pip install av): install it, or leave the feature out with "
                f"--drop {feature}"
            )
    keys = [k for k, _, _ in plan.values()]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ValueError(f"{where}: several features map to the store key(s) {dup}; use --rename")
    if not plan:
        raise ValueError(f"{where}: no feature left to import")
    return plan


_TEXT = ("string", "str")  # one string per frame: an instruction if constant per episode
_SKIPPED = ("language", "audio")  # LeRobot 0.6's language rows (role/content/style...), audio
_ARRAYS = ("image", "video")


def _numeric(kind: str) -> bool:
    try:
        return np.dtype(kind).kind in "biuf"
    except TypeError:
        return False


def _non_numeric(features, plan, ours, rename, drop, where) -> tuple[list[str], list[str]]:
    """The text features (read as strings, for instructions) and a note for each feature that is
    not imported because it holds no numbers (language annotations, audio, unknown dtypes)."""
    text, notes = [], []
    if ours is not None:
        return text, notes
    for feature, ft in features.items():
        if feature in _DEFAULT or feature in drop or feature in plan:
            continue
        kind = str(ft["dtype"])
        if feature in rename:
            raise ValueError(
                f"{where}: feature {feature!r} has dtype {kind!r}, not numbers: it cannot be "
                f"imported as store key {rename[feature]!r}"
            )
        if kind in _TEXT:
            text.append(feature)
        elif kind == "language":
            notes.append(
                f"feature {feature!r} (dtype 'language': LeRobot's language annotations, rows of "
                "role / content / style per frame) is not imported: a store holds one "
                "instruction per episode, its task (meta/tasks.parquet)"
            )
        else:
            notes.append(
                f"feature {feature!r} (dtype {kind!r}) is not imported: equimanip stores numbers "
                "and images only"
            )
    return text, notes


def _read_text(pq, root: Path, feature: str, where: str) -> np.ndarray:
    """A text feature's strings in index order, (frames,) object."""
    parts, index = [], []
    for f in sorted((root / "data").glob("*/*.parquet")):
        t = pq.read_table(str(f), columns=[feature, "index"])
        parts.extend(t.column(feature).to_pylist())
        index.append(t.column("index").to_numpy())
    order = np.argsort(np.concatenate(index), kind="stable")
    return np.asarray(parts, dtype=object)[order]


def _text_instructions(pq, root, text, bounds, ids, where, notes) -> list[str] | None:
    """Instructions from the first text feature that holds one string per episode; a note for
    each text feature not used."""
    chosen = None
    for feature in text:
        values = _read_text(pq, root, feature, where)
        per_episode = [set(values[a:b].tolist()) for a, b in bounds]
        if chosen is None and all(len(s) == 1 and None not in s for s in per_episode):
            chosen = [str(next(iter(s))) for s in per_episode]
            notes.append(f"text feature {feature!r} is each episode's instruction")
            continue
        why = (
            "another text feature gives the instructions"
            if chosen is not None
            else "its text changes within an episode (a store holds one instruction per episode)"
        )
        notes.append(f"text feature {feature!r} is not imported: {why}")
    return chosen


def _read_frames(pa, pq, root: Path, columns, plan, where) -> dict[str, np.ndarray]:
    files = sorted((root / "data").glob("*/*.parquet"))
    if not files:
        raise ValueError(f"{where} has no data/*/*.parquet files")
    parts: dict[str, list[np.ndarray]] = {c: [] for c in columns}
    for f in files:
        rel = f.relative_to(root).as_posix()
        try:  # pyarrow raises several types (ArrowInvalid is a ValueError) for a damaged file
            names = pq.read_schema(str(f)).names
            table = pq.read_table(
                str(f),
                columns=[c for c in columns if c in names],
                page_checksum_verification=True,  # where the writer recorded them (ours)
            )
        except Exception as e:
            raise ValueError(f"{where}: {rel} cannot be read ({type(e).__name__}: {e})") from e
        missing = [c for c in columns if c not in names and c != "task_index"]
        if missing:
            raise ValueError(f"{where}: {rel} has no column(s) {missing}")
        n = table.num_rows
        for c in columns:
            if c not in table.column_names:  # no task_index: one task per dataset
                parts[c].append(np.zeros(n, np.int64))
            elif c in plan:
                _, dtype, shape = plan[c]
                parts[c].append(_decode(pa, table.column(c), dtype, shape, root, f"{rel}: {c!r}"))
            else:
                parts[c].append(_decode(pa, table.column(c), "int64", (), root, f"{rel}: {c!r}"))
    return {c: np.concatenate(v) for c, v in parts.items()}


def _decode(pa, column, dtype: str, shape: tuple, root: Path, what: str) -> np.ndarray:
    """A parquet column -> (rows, *shape) numpy of ``dtype``; images decoded (PNG, JPEG, ...)."""
    import pyarrow.compute as pc

    arr = column.combine_chunks()
    n = len(arr)
    if arr.null_count:
        raise ValueError(f"{what} has {arr.null_count} missing (null) values")
    if pa.types.is_struct(arr.type) or pa.types.is_binary(arr.type):
        return _decode_images(arr, shape, root, what)
    values, dims = arr, []
    while (
        pa.types.is_list(values.type)
        or pa.types.is_large_list(values.type)
        or (pa.types.is_fixed_size_list(values.type))
    ):
        lengths = pc.list_value_length(values).to_numpy(zero_copy_only=False)
        if len(lengths) and (lengths != lengths[0]).any():
            raise ValueError(f"{what} holds lists of different lengths")
        dims.append(int(lengths[0]) if len(lengths) else 0)
        values = values.flatten()
        if values.null_count:
            raise ValueError(f"{what} has missing (null) values inside its lists")
    flat = values.to_numpy(zero_copy_only=False)
    size = int(np.prod(shape)) if shape else 1
    if flat.size != n * size:
        raise ValueError(
            f"{what} has {flat.size // max(n, 1)} values per frame ({dims or 'scalar'}), but "
            f"meta/info.json declares shape {list(shape) or [1]}"
        )
    return flat.astype(np.dtype(dtype), copy=False).reshape(n, *shape)


def _decode_images(arr, shape: tuple, root: Path, what: str) -> np.ndarray:
    from PIL import Image

    if hasattr(arr, "field"):
        data = arr.field("bytes").to_pylist()
        paths = arr.field("path").to_pylist() if arr.type.get_field_index("path") >= 0 else None
    else:
        data, paths = arr.to_pylist(), None
    out = np.empty((len(data), *shape), dtype=np.uint8)
    for i, blob in enumerate(data):
        try:
            if blob is None:
                if not paths or not paths[i]:
                    raise ValueError("neither bytes nor a path")
                blob = (root / paths[i]).read_bytes()
            with Image.open(io.BytesIO(blob)) as im:
                frame = np.asarray(im.convert("RGB") if shape[-1:] == (3,) else im)
        except Exception as e:
            raise ValueError(f"{what}: image of row {i} cannot be decoded ({e})") from e
        if frame.shape != tuple(shape):
            raise ValueError(
                f"{what}: image of row {i} is {frame.shape}, meta/info.json declares {list(shape)}"
            )
        out[i] = frame
    return out


def _episode_runs(frames: dict[str, np.ndarray], where: str) -> tuple[list[int], list[int]]:
    """Start row and episode index of each run of frames of one episode (in index order);
    each episode must be one run with frame_index 0, 1, ... ."""
    ep = frames["episode_index"]
    if len(ep) == 0:
        raise ValueError(f"{where}: the data files hold no frames")
    starts = [0, *(np.flatnonzero(np.diff(ep)) + 1).tolist()]
    ids = [int(ep[s]) for s in starts]
    if len(set(ids)) != len(ids):
        again = next(i for i in ids if ids.count(i) > 1)
        raise ValueError(f"{where}: the frames of episode {again} are not contiguous in 'index'")
    bounds = zip(starts, [*starts[1:], len(ep)])
    for e, (a, b) in zip(ids, bounds):
        if not np.array_equal(frames["frame_index"][a:b], np.arange(b - a)):
            raise ValueError(
                f"{where}: episode {e}'s frame_index is not 0..{b - a - 1} in order (missing or "
                "repeated frames)"
            )
    return starts, ids


def _episode_rows(pq, root: Path, where: str) -> dict[int, dict[str, Any]]:
    """Every row of meta/episodes, by episode index."""
    rows: dict[int, dict[str, Any]] = {}
    for f in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        try:
            table = pq.read_table(str(f)).to_pylist()
        except Exception as e:
            raise ValueError(
                f"{where}: {f.relative_to(root).as_posix()} cannot be read "
                f"({type(e).__name__}: {e})"
            ) from e
        rows.update({int(r["episode_index"]): r for r in table})
    return rows


def _check_episode_table(pq, root: Path, ids, bounds, where: str) -> None:
    """meta/episodes (when present) must list the same episodes with the same lengths."""
    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        return
    length_of: dict[int, int] = {}
    for f in files:
        try:
            t = pq.read_table(str(f), columns=["episode_index", "length"]).to_pydict()
        except Exception as e:
            raise ValueError(
                f"{where}: {f.relative_to(root).as_posix()} cannot be read "
                f"({type(e).__name__}: {e})"
            ) from e
        length_of.update(zip(t["episode_index"], t["length"]))
    for e, (a, b) in zip(ids, bounds):
        if e not in length_of:
            raise ValueError(f"{where}: episode {e} has frames but no row in meta/episodes")
        if length_of[e] != b - a:
            raise ValueError(
                f"{where}: episode {e} has {b - a} frames but meta/episodes says length "
                f"{length_of[e]} (a truncated data file?)"
            )
    missing = sorted(set(length_of) - set(ids))
    if missing:
        raise ValueError(
            f"{where}: meta/episodes lists episode(s) {missing[:5]} that have no frames in data/ "
            "(a data file is missing?)"
        )


def _task_table(pa, pq, root: Path, where: str) -> dict[int, str] | None:
    path = root / "meta" / "tasks.parquet"
    if not path.is_file():
        return None
    try:
        table = pq.read_table(str(path))
    except Exception as e:
        raise ValueError(f"{where}: meta/tasks.parquet cannot be read ({e})") from e
    names = table.column_names
    text = "task" if "task" in names else next((c for c in names if c != "task_index"), None)
    if "task_index" not in names or text is None:
        raise ValueError(f"{where}: meta/tasks.parquet has no task_index / task columns: {names}")
    d = table.select(["task_index", text]).to_pydict()
    return {int(i): str(s) for i, s in zip(d["task_index"], d[text])}


def _instructions(pa, pq, root, task_index, ids, bounds, where) -> list[str] | None:
    tasks = _task_table(pa, pq, root, where)
    if tasks is None:
        return None
    out = []
    for e, (a, b) in zip(ids, bounds):
        used = sorted(set(task_index[a:b].tolist()))
        unknown = [t for t in used if t not in tasks]
        if unknown:
            raise ValueError(
                f"{where}: episode {e} uses task_index {unknown}, which meta/tasks.parquet lacks"
            )
        if len(used) > 1:
            raise ValueError(
                f"{where}: episode {e} has {len(used)} tasks {[tasks[t] for t in used]}; an "
                "equimanip store holds one instruction per episode: split the episode first"
            )
        out.append(tasks[used[0]])
    return out
