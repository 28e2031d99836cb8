"""Stores that cannot read wrong: missing / corrupt chunks, non-finite values, missing keys and
inconsistent lengths each give an error naming the key, the place and the store path."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

from equimanip.data import ReplayStore, write_store
from equimanip.data import store as store_mod
from equimanip.data.store import StoreError


def _episodes(n=3, T=20, seed=0):
    rng = np.random.default_rng(seed)
    return [
        {
            "action": rng.standard_normal((T, 10)).astype(np.float32),
            "agent_pos": rng.standard_normal((T, 13)).astype(np.float32),
            "point_cloud": rng.standard_normal((T, 16, 3)).astype(np.float32),
        }
        for _ in range(n)
    ]


@pytest.fixture
def small_chunks(monkeypatch):
    """Chunks of a few steps, so a store of 60 steps has several chunks per array."""
    monkeypatch.setattr(store_mod, "_CHUNK_BYTES", 16 * 16 * 3 * 4)  # 16 steps of point_cloud


def _chunk_files(array_dir):
    return sorted(p.name for p in array_dir.iterdir() if not p.name.startswith("."))


def test_deleted_chunk_is_an_error_not_zeros(tmp_path, small_chunks):
    path = write_store(tmp_path / "d.zarr", _episodes())
    pc = path / "data" / "point_cloud"
    assert _chunk_files(pc) == ["0.0.0", "1.0.0", "2.0.0", "3.0.0"]
    (pc / "1.0.0").unlink()
    with pytest.raises(StoreError, match=r"d\.zarr.*data/point_cloud.*chunk 1\.0\.0.*missing"):
        ReplayStore.open(path)
    # a missing chunk of meta/episode_ends too
    path2 = write_store(tmp_path / "e.zarr", _episodes())
    (path2 / "meta" / "episode_ends" / "0").unlink()
    with pytest.raises(StoreError, match=r"e\.zarr.*meta/episode_ends.*chunk 0.*missing"):
        ReplayStore.open(path2)


def test_all_fill_chunks_are_written(tmp_path, small_chunks):
    """zarr 3 skips chunks equal to the fill value by default (write_empty_chunks=False):
    a store of zeros would then be indistinguishable from one whose chunks were deleted."""
    eps = _episodes()
    for ep in eps:
        ep["point_cloud"][:] = 0.0
    path = write_store(tmp_path / "d.zarr", eps)
    assert _chunk_files(path / "data" / "point_cloud") == ["0.0.0", "1.0.0", "2.0.0", "3.0.0"]
    np.testing.assert_array_equal(ReplayStore.open(path)["point_cloud"], 0.0)


def test_store_from_a_writer_that_skips_empty_chunks(tmp_path):
    """A store written with zarr 3's defaults lacks its all-zero chunks: refused with a clear
    message, readable on request (``missing_chunks="fill"``) to rewrite it."""
    root = zarr.open_group(str(tmp_path / "z3.zarr"), mode="w", zarr_format=2)
    action = np.ones((8, 10), np.float32)
    action[4:] = 0.0
    root.require_group("data").create_array("action", data=action, chunks=(4, 10))
    root.require_group("meta").create_array("episode_ends", data=np.array([8]))
    with pytest.raises(StoreError, match=r"data/action.*chunk 1\.0.*write_empty_chunks"):
        ReplayStore.open(tmp_path / "z3.zarr")
    s = ReplayStore.open(tmp_path / "z3.zarr", missing_chunks="fill")
    np.testing.assert_array_equal(s["action"], action)
    with pytest.raises(ValueError, match="missing_chunks='zero'"):
        ReplayStore.open(tmp_path / "z3.zarr", missing_chunks="zero")


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty"])
def test_corrupt_chunk_names_key_chunk_and_path(tmp_path, small_chunks, damage):
    """Garbage fails blosc's decoder (``error during blosc decompression: -1``, no key, no
    path); a truncated chunk even decodes, into wrong values, unless its size is checked."""
    path = write_store(tmp_path / "d.zarr", _episodes())
    f = path / "data" / "point_cloud" / "2.0.0"
    raw = f.read_bytes()
    f.write_bytes(
        {"garbage": b"\x07" * len(raw), "truncated": raw[: len(raw) // 2], "empty": b""}[damage]
    )
    with pytest.raises(
        StoreError, match=r"d\.zarr.*data/point_cloud chunk 2\.0\.0 .*(decoded|truncated)"
    ):
        ReplayStore.open(path).verify()


def test_undecodable_chunk_fails_when_its_array_is_read(tmp_path, small_chunks):
    path = write_store(tmp_path / "d.zarr", _episodes())
    f = path / "data" / "point_cloud" / "1.0.0"
    header = f.read_bytes()[:16]  # a valid header: only the decoder can tell
    f.write_bytes(header + b"\xff" * (len(f.read_bytes()) - 16))
    s = ReplayStore.open(path)
    np.testing.assert_array_equal(s["action"], np.concatenate([e["action"] for e in _episodes()]))
    with pytest.raises(StoreError, match=r"d\.zarr.*data/point_cloud chunk 1\.0\.0 .*decoded"):
        s["point_cloud"]


def test_corrupt_metadata_names_the_array(tmp_path):
    path = write_store(tmp_path / "d.zarr", _episodes())
    (path / "data" / "agent_pos" / ".zarray").write_text("{not json")
    with pytest.raises(StoreError, match=r"d\.zarr.*data/agent_pos"):
        ReplayStore.open(path)


def _poke(path, key, step, value):
    """Set one value of step ``step`` of ``data/<key>`` as another writer would (one that keeps
    no checksums: the store then has none, as a store another tool wrote)."""
    (path / store_mod.CHECKSUMS).unlink()
    arr = zarr.open_array(str(path / "data" / key), mode="r+", config={"write_empty_chunks": True})
    row = arr[step]
    row.flat[2] = value
    arr[step] = row


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("key", ["point_cloud", "agent_pos", "action"])
def test_non_finite_value_names_key_episode_and_step(tmp_path, small_chunks, key, bad):
    eps = _episodes()
    path = write_store(tmp_path / "d.zarr", eps)
    _poke(path, key, 27, bad)  # episode 1 (steps 20..39), step 7
    s = ReplayStore.open(path)
    word = "NaN" if np.isnan(bad) else "inf"
    with pytest.raises(
        StoreError, match=rf"d\.zarr.*data/{key} holds {word} at episode 1, step 7 \(global 27\)"
    ):
        s[key]
    # an in-memory store checks its arrays too, and a writer never takes such a value in
    eps[1][key][7].flat[2] = bad
    with pytest.raises(StoreError, match=rf"data/{key} holds {word} at episode 1, step 7"):
        ReplayStore.from_episodes(eps)
    with pytest.raises(StoreError, match=rf"new episodes: data/{key} holds {word} at episode 1"):
        write_store(tmp_path / "new.zarr", eps)
    assert not (tmp_path / "new.zarr").exists()


def test_verify_reads_every_array(tmp_path):
    path = write_store(tmp_path / "d.zarr", _episodes())
    assert ReplayStore.open(path).verify().n_episodes == 3
    _poke(path, "point_cloud", 43, np.nan)
    with pytest.raises(StoreError, match=r"data/point_cloud holds NaN at episode 2, step 3"):
        ReplayStore.open(path).verify()


def test_missing_required_keys_name_key_and_path(tmp_path):
    root = zarr.open_group(str(tmp_path / "noact.zarr"), mode="w", zarr_format=2)
    root.require_group("data").create_array("agent_pos", data=np.ones((5, 13), np.float32))
    root.require_group("meta").create_array("episode_ends", data=np.array([2, 5]))
    with pytest.raises(StoreError, match=r"noact\.zarr.*no 'data/action'"):
        ReplayStore.open(tmp_path / "noact.zarr")
    assert ReplayStore.open(tmp_path / "noact.zarr", required=()).n_episodes == 2

    root = zarr.open_group(str(tmp_path / "nodata.zarr"), mode="w", zarr_format=2)
    root.require_group("meta").create_array("episode_ends", data=np.array([2, 5]))
    with pytest.raises(StoreError, match=r"nodata\.zarr.*no 'data' group"):
        ReplayStore.open(tmp_path / "nodata.zarr")

    path = write_store(tmp_path / "grp.zarr", _episodes())
    import shutil

    shutil.rmtree(path / "meta" / "episode_ends")
    (path / "meta" / "episode_ends").mkdir()
    (path / "meta" / "episode_ends" / ".zgroup").write_text(json.dumps({"zarr_format": 2}))
    with pytest.raises(StoreError, match=r"grp\.zarr.*meta/episode_ends.*not an array"):
        ReplayStore.open(path)


def test_inconsistent_lengths_name_key_and_path(tmp_path):
    root = zarr.open_group(str(tmp_path / "short.zarr"), mode="w", zarr_format=2)
    data = root.require_group("data")
    data.create_array("action", data=np.ones((5, 10), np.float32))
    data.create_array("agent_pos", data=np.ones((4, 13), np.float32))
    root.require_group("meta").create_array("episode_ends", data=np.array([2, 5]))
    with pytest.raises(StoreError, match=r"short\.zarr.*data/agent_pos has 4 steps.*ends at 5"):
        ReplayStore.open(tmp_path / "short.zarr")

    root = zarr.open_group(str(tmp_path / "instr.zarr"), mode="w", zarr_format=2)
    root.require_group("data").create_array("action", data=np.ones((5, 10), np.float32))
    meta = root.require_group("meta")
    meta.create_array("episode_ends", data=np.array([2, 5]))
    meta.create_array("instructions", data=np.array(["only one"]))
    with pytest.raises(StoreError, match=r"instr\.zarr.*meta/instructions has 1 entries"):
        ReplayStore.open(tmp_path / "instr.zarr")

    root = zarr.open_group(str(tmp_path / "ends.zarr"), mode="w", zarr_format=2)
    root.require_group("data").create_array("action", data=np.ones((5, 10), np.float32))
    root.require_group("meta").create_array("episode_ends", data=np.array([[2, 5]]))
    with pytest.raises(StoreError, match=r"ends\.zarr.*meta/episode_ends.*1-D integer"):
        ReplayStore.open(tmp_path / "ends.zarr")


def test_arrays_longer_than_episode_ends_are_trimmed(tmp_path):
    """Steps past ``meta/episode_ends`` belong to no committed episode (an append that was
    interrupted): readers trust episode_ends and never see them."""
    root = zarr.open_group(str(tmp_path / "long.zarr"), mode="w", zarr_format=2)
    action = np.arange(70, dtype=np.float32).reshape(7, 10)
    root.require_group("data").create_array(
        "action", data=action, config={"write_empty_chunks": True}
    )
    root.require_group("meta").create_array("episode_ends", data=np.array([2, 5]))
    s = ReplayStore.open(tmp_path / "long.zarr")
    assert s.n_steps == 5
    np.testing.assert_array_equal(s["action"], action[:5])


def _flip(file, offset, bit=0):
    raw = bytearray(file.read_bytes())
    raw[offset] ^= 1 << bit
    file.write_bytes(bytes(raw))


def test_flipped_bit_in_a_chunk_names_array_chunk_and_file(tmp_path, small_chunks):
    """One bit flipped past a chunk's blosc header: blosc decodes it without an error (into wrong
    values, which trained silently); the CRC-32 recorded per chunk file
    (meta/chunk_crc32.json) names array, chunk, rows and file. Other arrays still read."""
    eps = _episodes()
    path = write_store(tmp_path / "d.zarr", eps)
    table = json.loads((path / store_mod.CHECKSUMS).read_text())
    assert table["algorithm"] == "crc32"
    assert sorted(table["arrays"]["data/point_cloud"]) == ["0.0.0", "1.0.0", "2.0.0", "3.0.0"]
    f = path / "data" / "point_cloud" / "2.0.0"
    _flip(f, len(f.read_bytes()) - 5)  # inside the compressed data: the header stays valid
    s = ReplayStore.open(path)
    np.testing.assert_array_equal(s["action"], np.concatenate([e["action"] for e in eps]))
    with pytest.raises(
        StoreError,
        match=r"d\.zarr.*data/point_cloud chunk 2\.0\.0 \(rows 32\.\.47, .*2\.0\.0'\) has "
        r"CRC-32 [0-9a-f]{8}, not the [0-9a-f]{8} recorded",
    ):
        s["point_cloud"]
    # the metadata arrays too (read when the store is opened)
    path2 = write_store(tmp_path / "e.zarr", eps)
    _flip(path2 / "meta" / "episode_ends" / "0", 20, bit=3)
    with pytest.raises(StoreError, match=r"e\.zarr.*meta/episode_ends chunk 0 .*(CRC-32|decoded)"):
        ReplayStore.open(path2)


def test_checksums_follow_appends_and_stay_readable_by_zarr(tmp_path, small_chunks):
    """Appends keep the checksums current (the last partial chunk is rewritten, instructions
    widened); the store stays a plain zarr v2 group (the sidecar is a file, not an array)."""
    path = write_store(tmp_path / "d.zarr", _episodes(2), {"instructions": ["a", "b"]})
    long = "a much longer instruction " * 4
    for i in range(3):
        write_store(path, _episodes(1, T=7, seed=i), {"instructions": [long]}, append=True)
    s = ReplayStore.open(path).verify()
    assert s.n_episodes == 5 and s.instructions[-1] == long
    assert json.loads((path / store_mod.CHECKSUMS).read_text())["arrays"] == {
        name: {k: [v] for k, v in store_mod._chunk_crcs(path / name).items()}
        for name in [
            "data/action",
            "data/agent_pos",
            "data/point_cloud",
            "meta/episode_ends",
            "meta/instructions",
        ]
    }
    root = zarr.open_group(str(path), mode="r")
    assert sorted(root["meta"].array_keys()) == ["episode_ends", "instructions"]
    np.testing.assert_array_equal(root["data/action"][:], s["action"])
