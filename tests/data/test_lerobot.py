"""LeRobot v3.0 export / import: the exact round trip, the layout LeRobot's reader expects, a
foreign dataset's mapping, and the refusals (video, v2, damaged or inconsistent files)."""

import io
import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from equimanip.commands import dataset_export, dataset_import
from equimanip.commands.dataset import ImportLeRobot
from equimanip.data import ReplayStore, make_synthetic_episodes, write_store
from equimanip.data.lerobot import export_lerobot, read_lerobot


def _episodes():
    """Three episodes with every key the layout knows, two instructions, keyframes, attrs."""
    eps, meta = make_synthetic_episodes(3, 12, 16, rgb=True, wrist_rgb=(6, 5), seed=3)
    rng = np.random.default_rng(0)
    for ep in eps:
        ep["point_rgb"] = ep["point_cloud"][..., 3:].copy()
        ep["state"] = rng.standard_normal((len(ep["action"]), 7)).astype(np.float32)
    meta["instructions"] = ["pick up the box", "lift the red box", "pick up the box"]
    meta["attrs"] = {"task": "synthetic_pick", "seed": 3, "control_hz": 10, "nested": {"a": [1]}}
    return eps, meta


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot")
    eps, meta = _episodes()
    store = ReplayStore.open(write_store(root / "demos.zarr", eps, meta))
    out = export_lerobot(store, root / "demos_lerobot")
    return store, out


def _assert_same_store(a: ReplayStore, b: ReplayStore) -> None:
    assert a.keys() == b.keys()
    for k in a.keys():
        assert a[k].dtype == b[k].dtype, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    np.testing.assert_array_equal(a.episode_ends, b.episode_ends)
    assert a.instructions == b.instructions
    np.testing.assert_array_equal(a.keyframes_global, b.keyframes_global)
    assert a.attrs == b.attrs


def test_round_trip_loses_nothing(exported, tmp_path):
    store, out = exported
    episodes, meta = read_lerobot(out)
    back = ReplayStore.open(write_store(tmp_path / "back.zarr", episodes, meta))
    _assert_same_store(store, back)


def test_layout_is_lerobot_v3(exported):
    store, out = exported
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 36, 2)
    assert info["fps"] == 10 and info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    ft = info["features"]
    assert ft["observation.state"]["shape"] == [13] and ft["action"]["shape"] == [10]
    assert ft["observation.point_cloud"] == {
        "dtype": "float32",
        "shape": [16, 6],
        "names": ["points", "channels"],
    }
    assert ft["observation.images.wrist"]["dtype"] == "image"
    assert ft["observation.images.wrist"]["shape"] == [6, 5, 3]
    assert ft["observation.gravity"]["shape"] == [3]
    assert ft["observation.environment_state"]["shape"] == [7]
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert ft[k]["shape"] == [1]

    data = pq.read_table(out / info["data_path"].format(chunk_index=0, file_index=0))
    assert data.num_rows == 36
    assert pa.types.is_fixed_size_list(data.schema.field("observation.point_cloud").type)
    wrist = data.column("observation.images.wrist").combine_chunks()
    frame = np.asarray(Image.open(io.BytesIO(wrist.field("bytes")[13].as_py())))
    np.testing.assert_array_equal(frame, store["wrist_rgb"][13])  # PNG: lossless
    np.testing.assert_array_equal(data.column("index").to_numpy(), np.arange(36))
    np.testing.assert_allclose(data.column("timestamp").to_numpy()[12:14], [0.0, 0.1], atol=1e-7)

    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert eps["episode_index"] == [0, 1, 2] and eps["length"] == [12, 12, 12]
    assert eps["dataset_from_index"] == [0, 12, 24] and eps["dataset_to_index"] == [12, 24, 36]
    assert eps["tasks"] == [["pick up the box"], ["lift the red box"], ["pick up the box"]]
    assert eps["data/file_index"] == [0, 0, 0]
    assert np.asarray(eps["stats/observation.state/mean"][1]).shape == (13,)

    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.to_pydict() == {
        "task_index": [0, 1],
        "task": ["pick up the box", "lift the red box"],
    }
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    np.testing.assert_array_equal(data.column("task_index").to_numpy()[11:13], [0, 1])

    stats = json.loads((out / "meta/stats.json").read_text())
    np.testing.assert_allclose(stats["action"]["mean"], store["action"].mean(0), atol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"], store["action"].std(0), atol=1e-6)
    assert np.asarray(stats["observation.images.wrist"]["mean"]).shape == (3, 1, 1)
    assert stats["index"]["count"] == [36]


def test_cli_export_import_then_train(exported, tmp_path):
    """The commands end to end, and a store that came in this way trains as it is."""
    from equimanip.commands.train import Args as TrainArgs
    from equimanip.commands.train import main as train
    from equimanip.policies import load_policy

    store, _ = exported
    tyro = pytest.importorskip("tyro")
    out = tmp_path / "lr"
    args = tyro.cli(dataset_export.Args, args=["lerobot", str(store.path), "--out", str(out)])
    assert dataset_export.main(args) == 0
    back = tmp_path / "back.zarr"
    args = tyro.cli(dataset_import.Args, args=["lerobot", str(out), "--out", str(back)])
    assert dataset_import.main(args) == 0
    _assert_same_store(store, ReplayStore.open(back))
    run = tmp_path / "run"
    tiny = dict(preset="tiny", set=("horizon=8", "n_action_steps=4"), batch_size=4, warmup=1)
    assert (
        train(
            TrainArgs(
                policy="dp3", data=back, out=run, steps=2, device="cpu", progress=False, **tiny
            )
        )
        == 0
    )
    assert load_policy(run / "policy").config.name == "dp3"


def _foreign(root, *, action_dim=10, video=False, version="v3.0", two_tasks=False):
    """A small LeRobot-written-like dataset (no meta/equimanip.json): state 13, action, a camera."""
    rng = np.random.default_rng(1)
    lengths = [5, 4]
    n = sum(lengths)
    state = rng.standard_normal((n, 13)).astype(np.float32)
    q, _ = np.linalg.qr(rng.standard_normal((n, 3, 3)))  # a gripper pose: the rotation block
    state[:, 3:12] = (q * np.sign(np.linalg.det(q))[:, None, None]).reshape(n, 9)
    action = rng.standard_normal((n, action_dim)).astype(np.float32)
    img = rng.integers(0, 256, (n, 4, 3, 3), dtype=np.uint8)
    ep = np.repeat([0, 1], lengths)
    frame = np.concatenate([np.arange(k) for k in lengths])
    task = ep.copy()
    if two_tasks:
        task[1] = 1
    png = []
    for f in img:
        buf = io.BytesIO()
        Image.fromarray(f).save(buf, format="PNG")
        png.append(buf.getvalue())
    cols = {
        "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), 13),
        "action": pa.FixedSizeListArray.from_arrays(pa.array(action.reshape(-1)), action_dim),
        "observation.images.top": pa.StructArray.from_arrays(
            [pa.array(png, pa.binary()), pa.array([None] * n, pa.string())], ["bytes", "path"]
        ),
        "timestamp": pa.array((frame / 30).astype(np.float32)),
        "frame_index": pa.array(frame),
        "episode_index": pa.array(ep),
        "index": pa.array(np.arange(n)),
        "task_index": pa.array(task),
    }
    (root / "data/chunk-000").mkdir(parents=True)
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    pq.write_table(pa.table(cols), root / "data/chunk-000/file-000.parquet")
    features = {
        "observation.state": {"dtype": "float32", "shape": [13], "names": None},
        "action": {"dtype": "float32", "shape": [action_dim], "names": None},
        "observation.images.top": {
            "dtype": "image",
            "shape": [4, 3, 3],
            "names": ["height", "width", "channels"],
        },
    }
    if video:
        features["observation.images.front"] = {"dtype": "video", "shape": [4, 3, 3]}
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        features[k] = {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1]}
    info = {
        "codebase_version": version,
        "fps": 30,
        "total_episodes": 2,
        "total_frames": n,
        "robot_type": "so100",
        "features": features,
    }
    (root / "meta/info.json").write_text(json.dumps(info))
    pq.write_table(
        pa.table({"episode_index": [0, 1], "length": lengths, "tasks": [["push"], ["pull"]]}),
        root / "meta/episodes/chunk-000/file-000.parquet",
    )
    pq.write_table(
        pa.table({"task_index": [0, 1], "task": ["push the block", "pull the block"]}),
        root / "meta/tasks.parquet",
    )
    return state, action, img


def test_foreign_dataset_default_mapping(tmp_path):
    state, action, img = _foreign(tmp_path / "lr")
    episodes, meta = read_lerobot(tmp_path / "lr", gravity=np.float32([0, 0, -1]))
    assert [sorted(e) for e in episodes] == [["action", "agent_pos", "gravity", "top_rgb"]] * 2
    np.testing.assert_array_equal(np.concatenate([e["agent_pos"] for e in episodes]), state)
    np.testing.assert_array_equal(np.concatenate([e["action"] for e in episodes]), action)
    np.testing.assert_array_equal(episodes[1]["top_rgb"], img[5:])
    np.testing.assert_array_equal(episodes[0]["gravity"], np.tile([0, 0, -1], (5, 1)))
    assert meta["instructions"] == ["push the block", "pull the block"]
    assert meta["attrs"]["control_hz"] == 30 and meta["attrs"]["source"] == "lerobot"


def test_foreign_action_layout_refused(tmp_path):
    _foreign(tmp_path / "lr", action_dim=6)
    tyro = pytest.importorskip("tyro")
    args = tyro.cli(
        dataset_import.Args,
        args=["lerobot", str(tmp_path / "lr"), "--out", str(tmp_path / "s.zarr")],
    )
    with pytest.raises(
        ValueError, match=r"key 'action' is float32\(6,\).*equimanip's 'action' is \(10,\)"
    ):
        dataset_import.main(args)
    assert not (tmp_path / "s.zarr").exists()


def test_video_feature_refused_unless_dropped(tmp_path, monkeypatch):
    """Without PyAV a video feature is refused, naming it, PyAV and --drop; with it, a video
    feature that meta/episodes does not place in a file is named."""
    from equimanip.data import _video

    _foreign(tmp_path / "lr", video=True)
    with pytest.raises(ValueError, match=r"'observation.images.front'.*no videos/"):
        read_lerobot(tmp_path / "lr")
    monkeypatch.setattr(_video, "available", lambda: False)
    with pytest.raises(
        ValueError, match=r"'observation.images.front' is stored as video.*pip install av.*--drop"
    ):
        read_lerobot(tmp_path / "lr")
    episodes, _ = read_lerobot(tmp_path / "lr", drop=["observation.images.front"])
    assert "front_rgb" not in episodes[0]


def test_version_2_refused(tmp_path):
    _foreign(tmp_path / "lr", version="v2.1")
    with pytest.raises(ValueError, match=r"codebase_version='v2.1'.*v3"):
        read_lerobot(tmp_path / "lr")


def test_episode_with_two_tasks_refused(tmp_path):
    _foreign(tmp_path / "lr", two_tasks=True)
    with pytest.raises(ValueError, match=r"episode 0 has 2 tasks .*one instruction per episode"):
        read_lerobot(tmp_path / "lr")


def test_truncated_or_missing_data_refused(exported, tmp_path):
    _, out = exported
    lr = tmp_path / "lr"
    shutil.copytree(out, lr)
    data = lr / "data/chunk-000/file-000.parquet"
    table = pq.read_table(data)
    pq.write_table(table.slice(0, 30), data)  # the last episode loses 6 frames
    with pytest.raises(ValueError, match=r"total_frames=36 but the data files hold 30 frames"):
        read_lerobot(lr)
    info = json.loads((lr / "meta/info.json").read_text())
    info["total_frames"] = 30
    (lr / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(
        ValueError, match=r"episode 2 has 6 frames but meta/episodes says length 12"
    ):
        read_lerobot(lr)
    data.write_bytes(b"not parquet")
    with pytest.raises(ValueError, match=r"data/chunk-000/file-000.parquet cannot be read"):
        read_lerobot(lr)


def test_existing_out_is_kept(exported, tmp_path):
    store, out = exported
    target = tmp_path / "lr"
    export_lerobot(store, target)
    before = (target / "meta/info.json").read_text()
    with pytest.raises(ValueError, match="already exists: pass --overwrite"):
        export_lerobot(store, target)
    export_lerobot(store, target, overwrite=True, fps=20)
    assert json.loads((target / "meta/info.json").read_text())["fps"] == 20
    assert before != (target / "meta/info.json").read_text()
    assert [p.name for p in tmp_path.iterdir()] == ["lr"]  # no temporary directory left
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(ValueError, match="is not a LeRobot dataset: refusing to replace it"):
        export_lerobot(store, other, overwrite=True)
    assert (other / "keep.txt").read_text() == "mine"
    with pytest.raises(ValueError, match="is not a zarr store: refusing"):
        dataset_import.main(ImportLeRobot(src=out, out=other, overwrite=True))


def test_fractional_fps_refused(exported, tmp_path):
    store, _ = exported
    with pytest.raises(ValueError, match=r"fps=12.5.*integer"):
        export_lerobot(store, tmp_path / "lr", fps=12.5)
    assert not (tmp_path / "lr").exists()


def test_plain_store_round_trip_over_several_files(tmp_path):
    """No instructions, keyframes or images; scalar and bool keys; small data files: the
    episodes go to files 0, 1, 2."""
    eps, _ = make_synthetic_episodes(3, 10, 16, seed=2)
    for i, ep in enumerate(eps):
        ep["reward"] = np.linspace(0, 1, 10, dtype=np.float32) * i  # (T,)
        ep["success"] = (np.arange(10) > 7)[:, None]  # (T, 1) bool
    store = ReplayStore.open(write_store(tmp_path / "s.zarr", eps, {"attrs": {"task": "t"}}))
    out = export_lerobot(store, tmp_path / "lr", data_file_mb=0.001)
    files = sorted(p.name for p in (out / "data/chunk-000").iterdir())
    assert files == ["file-000.parquet", "file-001.parquet", "file-002.parquet"]
    table = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert table["data/file_index"] == [0, 1, 2] and table["tasks"] == [["t"]] * 3
    episodes, meta = read_lerobot(out)
    back = ReplayStore.open(write_store(tmp_path / "back.zarr", episodes, meta))
    assert back.instructions is None and back.keyframes_global is None
    assert back.keys() == store.keys()
    for k in store.keys():
        assert back[k].dtype == store[k].dtype and back[k].shape == store[k].shape, k
        np.testing.assert_array_equal(back[k], store[k])
    assert back.attrs == store.attrs


def test_nan_in_foreign_data_named(tmp_path):
    _foreign(tmp_path / "lr")
    data = tmp_path / "lr/data/chunk-000/file-000.parquet"
    table = pq.read_table(data)
    state = table.column("observation.state").combine_chunks().flatten().to_numpy().copy()
    state[6 * 13 + 2] = np.nan  # episode 1, frame 1
    column = pa.FixedSizeListArray.from_arrays(pa.array(state), 13)
    pq.write_table(table.set_column(0, "observation.state", column), data)
    args = ImportLeRobot(src=tmp_path / "lr", out=tmp_path / "s.zarr")
    with pytest.raises(ValueError, match=r"data/agent_pos holds NaN at episode 1, step 1"):
        dataset_import.main(args)
    assert not (tmp_path / "s.zarr").exists()


def _language_columns(n: int, ep: np.ndarray):
    """LeRobot 0.6's language columns (lerobot/datasets/language.py): per frame a list of
    {role, content, style, timestamp, camera, tool_calls} rows (events: no timestamp)."""
    persistent_row = pa.struct(
        [
            pa.field("role", pa.string(), nullable=False),
            pa.field("content", pa.string()),
            pa.field("style", pa.string()),
            pa.field("timestamp", pa.float32(), nullable=False),
            pa.field("camera", pa.string()),
            pa.field("tool_calls", pa.list_(pa.string())),
        ]
    )
    event_row = pa.struct([f for f in persistent_row if f.name != "timestamp"])
    persistent = [
        [
            {
                "role": "assistant",
                "content": f"subtask {int(e)}",
                "style": "subtask",
                "timestamp": 0.0,
                "camera": None,
                "tool_calls": None,
            }
        ]
        for e in ep
    ]
    events = [[] for _ in range(n)]
    events[2] = [
        {
            "role": "user",
            "content": "stop",
            "style": "interjection",
            "camera": None,
            "tool_calls": None,
        }
    ]
    return pa.array(persistent, pa.list_(persistent_row)), pa.array(events, pa.list_(event_row))


def _add_columns(root, columns: dict, features: dict) -> None:
    data = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(data)
    for name, column in columns.items():
        table = table.append_column(name, column)
    pq.write_table(table, data)
    info = json.loads((root / "meta/info.json").read_text())
    info["features"].update(features)
    (root / "meta/info.json").write_text(json.dumps(info))


def test_language_and_other_non_numeric_columns(tmp_path):
    """LeRobot 0.6's language columns and a text column are skipped with a note (the task is
    the instruction); without meta/tasks.parquet a per-episode text column is the instruction.
    Before, the import failed with TypeError: data type 'language' not understood."""
    root = tmp_path / "lr"
    state, action, _ = _foreign(root)
    ep = np.repeat([0, 1], [5, 4])
    persistent, events = _language_columns(len(ep), ep)
    prompt = pa.array(["open the drawer" if e == 0 else "close the drawer" for e in ep])
    _add_columns(
        root,
        {
            "language_persistent": persistent,
            "language_events": events,
            "prompt": prompt,
            "observation.meta": pa.array([json.dumps({"e": int(e)}) for e in ep]),
        },
        {
            "language_persistent": {"dtype": "language", "shape": [1], "names": None},
            "language_events": {"dtype": "language", "shape": [1], "names": None},
            "prompt": {"dtype": "string", "shape": [1], "names": None},
            "observation.meta": {"dtype": "json", "shape": [1], "names": None},
        },
    )
    notes: list[str] = []
    episodes, meta = read_lerobot(root, notes=notes)
    assert sorted(episodes[0]) == ["action", "agent_pos", "top_rgb"]
    np.testing.assert_array_equal(np.concatenate([e["action"] for e in episodes]), action)
    assert meta["instructions"] == ["push the block", "pull the block"]  # the tasks
    text = "\n".join(notes)
    assert "'language_persistent' (dtype 'language'" in text
    assert "'language_events' (dtype 'language'" in text
    assert "'observation.meta' (dtype 'json') is not imported" in text
    assert "text feature 'prompt' is not imported: the episodes' tasks" in text

    (root / "meta/tasks.parquet").unlink()  # no tasks: the per-episode text is the instruction
    notes = []
    episodes, meta = read_lerobot(root, notes=notes)
    assert meta["instructions"] == ["open the drawer", "close the drawer"]
    assert "text feature 'prompt' is each episode's instruction" in notes

    with pytest.raises(ValueError, match=r"'language_events' has dtype 'language', not numbers"):
        read_lerobot(root, rename={"language_events": "events"})

    out = tmp_path / "s.zarr"  # the command prints the notes and writes the store
    assert dataset_import.main(ImportLeRobot(src=root, out=out)) == 0
    assert ReplayStore.open(out).instructions == ["open the drawer", "close the drawer"]


def _reference_stats(x: np.ndarray, image: bool) -> dict[str, np.ndarray]:
    """float64 numpy, in the shapes of LeRobot's compute_episode_stats (lerobot >= 0.4.4): all
    axes but the last reduced; images per channel in [0, 1] as (3, 1, 1)."""
    x = np.asarray(x, dtype=np.float64)
    if image:
        v, shape = x.reshape(-1, x.shape[-1]) / 255.0, (x.shape[-1], 1, 1)
    else:
        v = x.reshape(len(x), 1) if x.ndim == 1 else x.reshape(-1, x.shape[-1])
        shape = (v.shape[1],)
    out = {
        "min": v.min(0),
        "max": v.max(0),
        "mean": v.mean(0),
        "std": v.std(0),
        "count": np.array([len(x)]),
    }
    for q in (1, 10, 50, 90, 99):
        out[f"q{q:02d}"] = np.quantile(v, q / 100, axis=0)
    return {k: (val if k == "count" else val.reshape(shape)) for k, val in out.items()}


def test_stats_as_current_lerobot_computes_them(exported):
    """meta/stats.json and the episodes' stats/* columns: LeRobot >= 0.4.4's shapes ((6,) for
    a (16, 6) point cloud, not per point) and the quantiles q01 ... q99 that quantile
    normalisation needs, equal to a float64 recomputation."""
    store, out = exported
    stats = json.loads((out / "meta/stats.json").read_text())
    info = json.loads((out / "meta/info.json").read_text())
    assert set(stats) == set(info["features"])
    keys = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    shapes = {
        "observation.point_cloud": (6,),
        "observation.point_rgb": (3,),
        "observation.state": (13,),
        "action": (10,),
        "observation.images.wrist": (3, 1, 1),
        "index": (1,),
    }
    for feature, shape in shapes.items():
        assert set(stats[feature]) == keys, feature
        assert np.asarray(stats[feature]["q01"]).shape == shape, feature
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    ends = store.episode_ends
    for key, feature in [
        ("point_cloud", "observation.point_cloud"),
        ("agent_pos", "observation.state"),
        ("action", "action"),
        ("wrist_rgb", "observation.images.wrist"),
        ("state", "observation.environment_state"),
    ]:
        image = feature.startswith("observation.images.")
        ref = _reference_stats(store[key], image)
        for name, value in ref.items():
            np.testing.assert_allclose(
                stats[feature][name], value, rtol=1e-12, atol=1e-12, err_msg=f"{feature} {name}"
            )
        ep = _reference_stats(store[key][ends[0] : ends[1]], image)  # episode 1
        for name, value in ep.items():
            got = np.asarray(eps[f"stats/{feature}/{name}"][1], dtype=np.float64)
            np.testing.assert_allclose(got, value, rtol=1e-12, atol=1e-12, err_msg=feature)
    np.testing.assert_allclose(stats["index"]["q50"], [17.5])
    assert stats["index"]["count"] == [36]


def _column_chunk(path, prefix: str) -> tuple[int, int]:
    """(offset, size) in the file of the first column chunk whose leaf path starts ``prefix``."""
    md = pq.ParquetFile(path).metadata
    for j in range(md.num_columns):
        col = md.row_group(0).column(j)
        if col.path_in_schema.startswith(prefix):
            start = col.dictionary_page_offset or col.data_page_offset
            return start, col.total_compressed_size
    raise AssertionError(prefix)


def test_damaged_parquet_is_refused_by_name(tmp_path):
    """64 bytes overwritten in the middle of a foreign data file's point cloud (LeRobot writes no
    page checksums): it imported with exit 0, coordinates up to 3.4e38, then trained. The
    coordinate check (±1e3 m) names key, episode and step; nothing is written."""
    root = tmp_path / "lr"
    _foreign(root)
    data = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(data)
    rng = np.random.default_rng(4)
    cloud = rng.uniform(-0.5, 0.5, (table.num_rows, 32, 3)).astype(np.float32)
    column = pa.FixedSizeListArray.from_arrays(
        pa.FixedSizeListArray.from_arrays(pa.array(cloud.reshape(-1)), 3), 32
    )
    table = table.append_column("observation.point_cloud", column)
    pq.write_table(table, data, compression="none", use_dictionary=False)  # plain floats
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.point_cloud"] = {"dtype": "float32", "shape": [32, 3]}
    (root / "meta/info.json").write_text(json.dumps(info))
    offset, size = _column_chunk(data, "observation.point_cloud")
    raw = bytearray(data.read_bytes())
    middle = offset + size // 2
    raw[middle : middle + 64] = b"\x7f" * 64
    data.write_bytes(bytes(raw))
    out = tmp_path / "s.zarr"
    with pytest.raises(
        ValueError,
        match=r"key 'point_cloud' holds the coordinate 3\.39\d*e\+38 at episode \d, step",
    ):
        dataset_import.main(ImportLeRobot(src=root, out=out))
    assert not out.exists()


def test_flipped_byte_in_an_exported_data_file_fails_its_page_checksum(exported, tmp_path):
    """``export lerobot`` writes parquet page checksums (CRC-32) and the import verifies them:
    one flipped bit anywhere in a data page is an error naming the file (it decoded silently)."""
    _, out = exported
    lr = tmp_path / "lr"
    shutil.copytree(out, lr)
    data = lr / "data/chunk-000/file-000.parquet"
    offset, size = _column_chunk(data, "observation.state")
    raw = bytearray(data.read_bytes())
    raw[offset + size - 9] ^= 0x01  # inside the last value bytes of the page
    data.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"data/chunk-000/file-000\.parquet cannot be read.*CRC"):
        read_lerobot(lr)


def _write_mp4(path, frames: np.ndarray, fps: int) -> None:
    """LeRobot's camera files: one mp4 holding several episodes one after another (h264,
    lossless here: crf 0, 4:4:4)."""
    av = pytest.importorskip("av")
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        stream = c.add_stream("libx264", rate=fps)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv444p"
        stream.options = {"crf": "0"}
        for img in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(packet)
        for packet in stream.encode():
            c.mux(packet)


def _video_dataset(root, h=16, w=16):
    """_foreign's dataset plus a wrist camera as video, in LeRobot v3's layout:
    videos/observation.images.wrist/chunk-000/file-000.mp4 with both episodes, meta/episodes
    naming each episode's file and from_timestamp."""
    state, action, _ = _foreign(root)
    n, fps = len(state), 30
    yy, xx = np.mgrid[0:h, 0:w]
    frames = np.stack(
        [
            np.stack([(xx * 12 + 9 * t) % 256, (yy * 12) % 256, np.full_like(xx, 20 * t)], -1)
            for t in range(n)
        ]
    ).astype(np.uint8)
    _write_mp4(root / "videos/observation.images.wrist/chunk-000/file-000.mp4", frames, fps)
    info = json.loads((root / "meta/info.json").read_text())
    info["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    info["features"]["observation.images.wrist"] = {
        "dtype": "video",
        "shape": [h, w, 3],
        "names": ["height", "width", "channels"],
        "info": {"video.codec": "h264", "video.fps": fps},
    }
    (root / "meta/info.json").write_text(json.dumps(info))
    episodes = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    col = "videos/observation.images.wrist/"
    for name, values in [
        ("chunk_index", [0, 0]),
        ("file_index", [0, 0]),
        ("from_timestamp", [0.0, 5 / fps]),
        ("to_timestamp", [5 / fps, 9 / fps]),
    ]:
        episodes = episodes.append_column(col + name, pa.array(values))
    pq.write_table(episodes, root / "meta/episodes/chunk-000/file-000.parquet")
    return frames


def test_video_feature_decoded_resized_and_trained(tmp_path):
    """A camera stored as video (most Hub datasets) is decoded with PyAV into wrist_rgb (it was
    refused, asking for --drop), resized on request, and dp trains on it."""
    pytest.importorskip("av")
    from equimanip.commands.train import Args as TrainArgs
    from equimanip.commands.train import main as train

    root = tmp_path / "lr"
    frames = _video_dataset(root)
    episodes, _ = read_lerobot(root, drop=["observation.images.top"])
    got = np.concatenate([e["wrist_rgb"] for e in episodes])
    assert got.shape == frames.shape and got.dtype == np.uint8
    assert np.abs(got.astype(int) - frames).max() <= 3  # 4:4:4 lossless up to RGB <-> YUV
    episodes, _ = read_lerobot(root, drop=["observation.images.top"], video_size=(84, 84))
    assert episodes[1]["wrist_rgb"].shape == (4, 84, 84, 3)

    out = tmp_path / "s.zarr"
    args = ImportLeRobot(src=root, out=out, drop=("observation.images.top",), video_size="84,84")
    assert dataset_import.main(args) == 0
    assert ReplayStore.open(out).spec("wrist_rgb") == (np.dtype(np.uint8), (84, 84, 3))
    sets = ('obs_keys=["agent_pos","wrist_rgb"]', "horizon=4", "n_action_steps=2")
    run = tmp_path / "run"
    train_args = TrainArgs(
        policy="dp",
        data=out,
        out=run,
        steps=10,
        device="cpu",
        progress=False,
        preset="tiny",
        set=sets,
        batch_size=2,
        warmup=1,
    )
    assert train(train_args) == 0

    # a truncated video: the missing frame is named
    file = root / "videos/observation.images.wrist/chunk-000/file-000.mp4"
    _write_mp4(file, frames[:7], 30)
    with pytest.raises(
        ValueError, match=r"'observation.images.wrist', episode 1, frame 2: no frame"
    ):
        read_lerobot(root, drop=["observation.images.top"])
