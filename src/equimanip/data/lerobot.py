"""LeRobot v3.0 datasets in and out: :func:`export_lerobot` (store -> dataset directory) and
:func:`read_lerobot` (dataset directory -> episodes + meta for :func:`write_store`).

Layout written, as LeRobot's own reader (``LeRobotDatasetMetadata`` / ``LeRobotDataset``,
``CODEBASE_VERSION = "v3.0"``, ``lerobot/datasets/utils.py``) expects it::

    out/
      meta/info.json     codebase_version "v3.0", robot_type, fps, total_episodes, total_frames,
                         total_tasks, chunks_size 1000, data_files_size_in_mb 100,
                         video_files_size_in_mb 200, splits {"train": "0:E"},
                         data_path "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                         video_path null (no video feature), features {name: {dtype, shape, names}}
                         (ours first, then timestamp, frame_index, episode_index, index, task_index)
      meta/stats.json    {feature: {min, max, mean, std, count, q01, q10, q50, q90, q99}} over
                         every frame (:func:`feature_stats`)
      meta/tasks.parquet one row per distinct task string: column task_index, the strings as the
                         pandas index "task" (what ``pd.read_parquet`` gives LeRobot)
      meta/episodes/chunk-000/file-000.parquet
                         one row per episode: episode_index, tasks [str], length,
                         dataset_from_index, dataset_to_index (exclusive), data/chunk_index,
                         data/file_index, meta/episodes/chunk_index, meta/episodes/file_index,
                         stats/<feature>/<stat>
      meta/equimanip.json  ours (LeRobot ignores it): store key <-> feature with dtype and shape,
                         the store's attrs and keyframes -- what makes the round trip exact
      data/chunk-000/file-000.parquet, ...
                         one row per frame: the features, then timestamp (float32, frame_index /
                         fps), frame_index, episode_index, index (global), task_index (int64); one
                         row group per episode, files of at most ~100 MB, 1000 files per chunk

Store key -> feature (:data:`FEATURES`): ``agent_pos`` -> ``observation.state``, ``action`` ->
``action``, ``point_cloud`` -> ``observation.point_cloud``, ``point_rgb`` ->
``observation.point_rgb``, ``gravity`` -> ``observation.gravity``, ``wrist_rgb`` ->
``observation.images.wrist``, ``state`` -> ``observation.environment_state``; any other uint8
(H, W, 3) key ``<cam>[_rgb]`` -> ``observation.images.<cam>``, any other key ->
``observation.<key>``.
The instruction of an episode is its task string (``task_index`` per frame).

Choices where the format leaves one open (each following what LeRobot's reader does):

- Camera frames are ``dtype: "image"``: PNG bytes inside the parquet, in the ``{bytes, path}``
  struct of ``datasets.Image``, which LeRobot decodes as it is. Not ``"video"`` (LeRobot's
  default, mp4 files): PNG is lossless, so the round trip is exact, and the export needs no
  video encoder. Video features of a dataset to import are decoded with PyAV
  (:mod:`equimanip.data._video`).
- N-D features (point clouds (N, C)) are nested fixed-size lists; ``datasets`` casts them to the
  ``Array2D`` that LeRobot's ``get_hf_features_from_features`` declares for a 2-D shape. 1-D
  features are fixed-size lists (its ``Sequence(length=n)``), shape-(1,) features plain scalars.
- Stats follow the ``compute_stats`` of LeRobot >= 0.4.4 (checked against 0.6's
  ``get_feature_stats`` / ``compute_episode_stats``): min, max, mean, std (population), count
  and the quantiles q01, q10, q50, q90, q99 per feature, reduced over every axis but the last
  (a (N, 3) point cloud's stats are (3,)); image stats per channel in [0, 1], shape (3, 1, 1).
  Computed exactly in float64 over every frame (LeRobot estimates quantiles from a histogram,
  samples at most ~10k frames of an image feature, and bounds the global quantiles by the
  episodes' extremes; the per-episode ``stats/*`` columns are the same statistics per episode).
- A store holds one instruction per episode, so an imported episode must have one task; an
  episode whose frames name several tasks is refused.
- Reading is lenient where LeRobot's writer is strict: every ``data/*/*.parquet`` is read and
  ordered by ``index`` (as LeRobot's ``load_nested_dataset`` globs them); ``meta/episodes`` and
  ``meta/tasks.parquet`` are cross-checked when present.
"""

from __future__ import annotations

import io
import json
import os
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from equimanip.io import replace_dir, temp_sibling

from . import _video
from ._convert import add_gravity, check_out
from .store import ReplayStore

__all__ = ["CODEBASE_VERSION", "FEATURES", "export_lerobot", "feature_name", "read_lerobot"]

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
CHUNKS_SIZE = 1000  # files per chunk directory (LeRobot's DEFAULT_CHUNK_SIZE)
DATA_FILE_MB = 100  # LeRobot's DEFAULT_DATA_FILE_SIZE_IN_MB
VIDEO_FILE_MB = 200
OURS = "meta/equimanip.json"

# store key -> LeRobot feature: the names LeRobot's policies and tools look for
FEATURES: dict[str, str] = {
    "agent_pos": "observation.state",
    "action": "action",
    "point_cloud": "observation.point_cloud",
    "point_rgb": "observation.point_rgb",
    "gravity": "observation.gravity",
    "wrist_rgb": "observation.images.wrist",
    "state": "observation.environment_state",
}
_KEYS = {f: k for k, f in FEATURES.items()}
_ROT = [f"r{i}{j}" for i in range(3) for j in range(3)]
_NAMES: dict[str, Any] = {
    "agent_pos": ["x", "y", "z", *_ROT, "opening"],
    "action": ["x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21", "finger"],
    "gravity": ["x", "y", "z"],
}
# LeRobot's DEFAULT_FEATURES: every frame carries them
_DEFAULT = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:  # pragma: no cover - a dependency
        raise ImportError("LeRobot datasets need pyarrow: pip install pyarrow") from e
    return pa, pq


def _is_image(dtype: np.dtype, shape: tuple[int, ...]) -> bool:
    return np.dtype(dtype) == np.uint8 and len(shape) == 3 and shape[2] == 3


def feature_name(key: str, dtype: np.dtype, shape: tuple[int, ...]) -> str:
    """The LeRobot feature a store key is exported as (module docstring)."""
    if key in FEATURES:
        return FEATURES[key]
    if _is_image(dtype, shape):
        return f"observation.images.{key.removesuffix('_rgb')}"
    return f"observation.{key}"


def _default_key(feature: str) -> str:
    """The store key a foreign dataset's feature is imported as."""
    if feature in _KEYS:
        return _KEYS[feature]
    if feature.startswith("observation.images."):
        return feature.removeprefix("observation.images.").replace(".", "_") + "_rgb"
    return feature.removeprefix("observation.").replace(".", "_")


# ------------------------------------------------------------------------------------ export
def export_lerobot(
    store: ReplayStore | str | os.PathLike,
    out: str | os.PathLike,
    *,
    fps: int | None = None,
    robot_type: str | None = None,
    overwrite: bool = False,
    data_file_mb: float = DATA_FILE_MB,
) -> Path:
    """Write ``store`` (a :class:`ReplayStore` or its path) as a LeRobot v3.0 dataset at ``out``.

    Args:
        fps: frames per second (LeRobot's ``fps``, timestamps = frame_index / fps); default the
            store's ``control_hz`` / ``fps`` attribute, else 10.
        robot_type: LeRobot's ``robot_type`` (default the store's ``robot_type`` attr, or null).
        overwrite: replace a LeRobot dataset already at ``out`` (anything else is refused).
        data_file_mb: start a new data file past this size (episodes never straddle files).

    The dataset is built in a temporary sibling directory and renamed into place: an
    interruption leaves the old ``out`` or the new one, never a part. Returns ``out``.
    """
    pa, pq = _pa()
    if not isinstance(store, ReplayStore):
        store = ReplayStore.open(store)
    out = Path(out)
    check_out(out, overwrite=overwrite, kind="LeRobot dataset", is_kind=_is_lerobot)
    fps = _fps(store, fps)
    specs = _export_specs(store)
    tasks, task_of_episode = _export_tasks(store)
    tmp = temp_sibling(out)
    try:
        tmp.mkdir(parents=True)
        episode_rows, stats = _write_frames(tmp, store, specs, task_of_episode, fps, data_file_mb)
        features = {s["feature"]: s["lerobot"] for s in specs.values()}
        features.update({k: {"dtype": d, "shape": [1], "names": None} for k, d in _DEFAULT.items()})
        _write_table(
            pq,
            pa.table(_columns(pa, episode_rows)),
            tmp / EPISODES_PATH.format(chunk_index=0, file_index=0),
        )
        _write_tasks(pa, pq, tmp / "meta" / "tasks.parquet", tasks)
        (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type if robot_type is not None else store.attrs.get("robot_type"),
            "total_episodes": store.n_episodes,
            "total_frames": store.n_steps,
            "total_tasks": len(tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": data_file_mb,
            "video_files_size_in_mb": VIDEO_FILE_MB,
            "fps": fps,
            "splits": {"train": f"0:{store.n_episodes}"},
            "data_path": DATA_PATH,
            "video_path": None,
            "features": features,
        }
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4))
        ours = {
            "format": "equimanip",
            "version": 1,
            "keys": {
                k: {"feature": s["feature"], "dtype": s["dtype"], "shape": list(s["shape"])}
                for k, s in specs.items()
            },
            "instructions": store.instructions is not None,
            "keyframes": store.meta().get("keyframes"),
            "attrs": store.attrs,
        }
        (tmp / OURS).write_text(json.dumps(ours, indent=1, default=_json_default))
        replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _json_default(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON-serialisable: {type(x).__name__}")


def _is_lerobot(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


def _fps(store: ReplayStore, fps: int | None) -> int:
    value = fps
    if value is None:
        value = store.attrs.get("control_hz", store.attrs.get("fps", 10))
    if isinstance(value, bool) or not isinstance(value, int | float) or value <= 0:
        raise ValueError(f"fps={value!r} must be a positive integer (LeRobot's fps)")
    if float(value) != int(value):
        raise ValueError(
            f"fps={value!r}: LeRobot's fps is an integer; pass --fps with the frame rate"
        )
    return int(value)


def _export_specs(store: ReplayStore) -> dict[str, dict[str, Any]]:
    specs: dict[str, dict[str, Any]] = {}
    seen: dict[str, str] = {}
    where = "in-memory store" if store.path is None else f"dataset store {str(store.path)!r}"
    for key in store.keys():
        dtype, shape = store.spec(key)
        feature = feature_name(key, dtype, shape)
        if feature in seen or feature in _DEFAULT:
            raise ValueError(
                f"{where}: keys {seen.get(feature, feature)!r} and {key!r} would both be "
                f"exported as LeRobot feature {feature!r}; rename one"
            )
        seen[feature] = key
        image = _is_image(dtype, shape)
        if not image and len(shape) > 5:
            raise ValueError(
                f"{where}: key {key!r} has {len(shape)} dimensions per step; "
                "LeRobot features have at most 5"
            )
        if dtype.kind not in "biuf":
            raise ValueError(f"{where}: key {key!r} has dtype {dtype}, not a number")
        if image:
            lerobot = {"dtype": "image", "shape": list(shape)}
            names: Any = ["height", "width", "channels"]
        else:
            lerobot = {"dtype": dtype.name, "shape": list(shape) if shape else [1]}
            names = _NAMES.get(key)
            if names is None and len(shape) == 2:
                names = ["points", "channels"] if key in ("point_cloud", "point_rgb") else None
        lerobot["names"] = names
        specs[key] = {
            "feature": feature,
            "dtype": dtype.name,
            "shape": tuple(shape),
            "image": image,
            "lerobot": lerobot,
        }
    return specs


def _export_tasks(store: ReplayStore) -> tuple[list[str], list[int]]:
    """Distinct task strings (in order of first use) and each episode's task index."""
    texts = store.instructions
    if texts is None:  # LeRobot needs a task per frame: the store's task name, or ""
        texts = [str(store.attrs.get("task", "") or "")] * store.n_episodes
    tasks: list[str] = []
    index: dict[str, int] = {}
    of_episode = []
    for t in texts:
        if t not in index:
            index[t] = len(tasks)
            tasks.append(t)
        of_episode.append(index[t])
    return tasks, of_episode


def _numeric_column(pa, arr: np.ndarray):
    """(T, *shape) -> a scalar column (shape () or (1,)) or nested fixed-size lists."""
    t, shape = arr.shape[0], arr.shape[1:]
    if shape in ((), (1,)):
        return pa.array(np.ascontiguousarray(arr).reshape(t))
    values = pa.array(np.ascontiguousarray(arr).reshape(-1))
    for size in reversed(shape):
        values = pa.FixedSizeListArray.from_arrays(values, size)
    return values


def _png(frame: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame, mode="RGB").save(buf, format="PNG", compress_level=3)
    return buf.getvalue()


def _image_column(pa, frames: np.ndarray):
    data = pa.array([_png(f) for f in frames], type=pa.binary())
    paths = pa.array([None] * len(frames), type=pa.string())
    return pa.StructArray.from_arrays([data, paths], names=["bytes", "path"])


def _hf_feature(spec: dict[str, Any]) -> dict[str, Any]:
    """The ``datasets`` feature of a column (schema metadata, so that the Hub's viewer and a
    plain ``datasets`` reader decode images): Image, Value, Sequence(length) or ArrayND."""
    if spec["image"]:
        return {"_type": "Image"}
    shape, dtype = spec["shape"], spec["dtype"]
    if shape in ((), (1,)):
        return {"dtype": dtype, "_type": "Value"}
    if len(shape) == 1:
        return {
            "feature": {"dtype": dtype, "_type": "Value"},
            "length": shape[0],
            "_type": "Sequence",
        }
    return {"shape": list(shape), "dtype": dtype, "_type": f"Array{len(shape)}D"}


QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's DEFAULT_QUANTILES, keys q01 ... q99


def _quantile_key(q: float) -> str:
    return f"q{round(q * 100):02d}"


def feature_stats(x: np.ndarray, image: bool) -> dict[str, list]:
    """A feature's statistics over frames ``x`` (T, *shape), in the shapes LeRobot's
    ``compute_episode_stats`` gives (lerobot >= 0.4.4): every axis but the last is reduced, so
    (1,) for a scalar, (C,) for a (T, C) vector or a (T, N, C) point cloud; an image's are per
    channel in [0, 1], (3, 1, 1). min, max, mean, std (population), count [T], and the
    quantiles q01, q10, q50, q90, q99, all computed exactly in float64 (numpy's linear
    quantiles; LeRobot estimates them from a 5000-bin histogram). Images are counted by value
    (uint8: 256 bins), so a whole camera costs no float copy."""
    x = np.asarray(x)
    n = len(x)
    if image:
        channels = x.shape[-1]
        flat = x.reshape(-1, channels)
        columns = [_counted_stats(np.bincount(flat[:, c], minlength=256)) for c in range(channels)]
        shape: tuple[int, ...] = (channels, 1, 1)
        scale = 255.0
    else:
        v = x.reshape(n, 1) if x.ndim == 1 else x.reshape(-1, x.shape[-1])
        columns = [_column_stats(v[:, c]) for c in range(v.shape[1])]
        shape = (v.shape[1],)
        scale = 1.0
    names = ["min", "max", "mean", "std", *map(_quantile_key, QUANTILES)]
    out: dict[str, list] = {}
    for i, name in enumerate(names):
        values = np.array([col[i] for col in columns], dtype=np.float64) / scale
        out[name] = values.reshape(shape).tolist()
        if name == "std":
            out["count"] = [int(n)]
    return {k: out[k] for k in ["min", "max", "mean", "std", "count", *names[4:]]}


def _column_stats(col: np.ndarray) -> list[float]:
    c = np.asarray(col, dtype=np.float64).ravel()
    qs = np.quantile(c, QUANTILES)
    return [c.min(), c.max(), c.mean(), c.std(), *qs]


def _counted_stats(counts: np.ndarray) -> list[float]:
    """The statistics of integer values 0..len(counts)-1 given how often each occurs (exactly
    what :func:`_column_stats` gives on the values themselves)."""
    values = np.arange(len(counts), dtype=np.float64)
    n = counts.sum()
    present = np.flatnonzero(counts)
    mean = float((values * counts).sum() / n)
    var = float((((values - mean) ** 2) * counts).sum() / n)
    cum = np.cumsum(counts)

    def order_stat(k: int) -> float:  # the k-th smallest value (0-based)
        return float(np.searchsorted(cum, k, side="right"))

    qs = []
    for q in QUANTILES:  # numpy's "linear": position (n - 1) q between two order statistics
        h = (n - 1) * q
        lo = int(np.floor(h))
        a, b = order_stat(lo), order_stat(min(lo + 1, n - 1))
        qs.append(a + (h - lo) * (b - a))
    return [float(present[0]), float(present[-1]), mean, float(np.sqrt(var)), *qs]


def _write_frames(root: Path, store, specs, task_of_episode, fps: int, file_mb: float):
    """Write data/chunk-*/file-*.parquet; return the episodes table's rows and stats.json."""
    pa, pq = _pa()
    defaults_all: dict[str, list[np.ndarray]] = {k: [] for k in _DEFAULT}
    hf = {s["feature"]: _hf_feature(s) for s in specs.values()}
    hf.update({k: {"dtype": d, "_type": "Value"} for k, d in _DEFAULT.items()})
    limit = file_mb * (1 << 20)
    chunk, file, written, writer, schema = 0, 0, 0, None, None
    rows: list[dict[str, Any]] = []
    try:
        for e in range(store.n_episodes):
            sl = store.episode_slice(e)
            length = sl.stop - sl.start
            cols, ep_stats = {}, {}
            for key, s in specs.items():
                x = store[key][sl]
                cols[s["feature"]] = _image_column(pa, x) if s["image"] else _numeric_column(pa, x)
                ep_stats[s["feature"]] = feature_stats(x, s["image"])
            frame = np.arange(length, dtype=np.int64)
            defaults = {
                "timestamp": (frame / fps).astype(np.float32),
                "frame_index": frame,
                "episode_index": np.full(length, e, np.int64),
                "index": np.arange(sl.start, sl.stop, dtype=np.int64),
                "task_index": np.full(length, task_of_episode[e], np.int64),
            }
            for k, v in defaults.items():
                cols[k] = pa.array(v)
                ep_stats[k] = feature_stats(v, False)
                defaults_all[k].append(v)
            table = pa.table(cols)
            if schema is None:
                schema = table.schema.with_metadata(
                    {"huggingface": json.dumps({"info": {"features": hf}})}
                )
            table = table.cast(schema)
            if writer is not None and written and written + table.nbytes > limit:
                writer.close()
                writer, written = None, 0
                file += 1
                if file == CHUNKS_SIZE:
                    chunk, file = chunk + 1, 0
            if writer is None:
                path = root / DATA_PATH.format(chunk_index=chunk, file_index=file)
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(
                    str(path), schema, compression="snappy", write_page_checksum=True
                )
            writer.write_table(table, row_group_size=max(1, length))
            written += table.nbytes
            row = {
                "episode_index": e,
                "tasks": [_task_text(store, e)],
                "length": length,
                "data/chunk_index": chunk,
                "data/file_index": file,
                "dataset_from_index": sl.start,
                "dataset_to_index": sl.stop,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
            }
            for feature, st in ep_stats.items():
                for name, value in st.items():
                    row[f"stats/{feature}/{name}"] = value
            rows.append(row)
    finally:
        if writer is not None:
            writer.close()
    # over every frame (not pooled from the episodes: LeRobot's aggregate_stats can only bound
    # the quantiles by the episodes' extremes)
    stats = {s["feature"]: feature_stats(store[key], s["image"]) for key, s in specs.items()}
    stats.update({k: feature_stats(np.concatenate(v), False) for k, v in defaults_all.items()})
    return rows, stats


def _task_text(store: ReplayStore, e: int) -> str:
    if store.instructions is not None:
        return store.instructions[e]
    return str(store.attrs.get("task", "") or "")


def _columns(pa, rows: list[dict[str, Any]]) -> dict[str, Any]:
    cols = {}
    for name in rows[0]:
        values = [r[name] for r in rows]
        if name == "tasks":
            cols[name] = pa.array(values, type=pa.list_(pa.string()))
        elif isinstance(values[0], int):
            cols[name] = pa.array(values, type=pa.int64())
        else:
            cols[name] = pa.array(values)
    return cols


def _write_table(pq, table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, str(path), compression="snappy")


def _write_tasks(pa, pq, path: Path, tasks: list[str]) -> None:
    """tasks.parquet as ``pandas.DataFrame({"task_index": ...}, index=Index(tasks, name="task"))
    .to_parquet()`` writes it: LeRobot reads it with ``pd.read_parquet`` and looks tasks up in the
    index."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    table = pa.table(
        {
            "task_index": pa.array(range(len(tasks)), type=pa.int64()),
            "task": pa.array(tasks, type=pa.string()),
        }
    ).replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
    _write_table(pq, table, path)


# ------------------------------------------------------------------------------------ import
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
