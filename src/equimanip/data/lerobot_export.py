"""LeRobot v3.0 export: :func:`export_lerobot` (store -> dataset directory) and the statistics
LeRobot's ``meta/stats.json`` holds (:func:`feature_stats`). The layout written is described in
:mod:`equimanip.data.lerobot`."""

from __future__ import annotations

import io
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from equimanip.io import replace_dir, temp_sibling

from ._convert import check_out
from ._lerobot_format import (
    _DEFAULT,
    _NAMES,
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILE_MB,
    DATA_PATH,
    EPISODES_PATH,
    OURS,
    VIDEO_FILE_MB,
    _is_image,
    _pa,
    feature_name,
)
from .store import ReplayStore

__all__ = ["QUANTILES", "export_lerobot", "feature_stats"]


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
