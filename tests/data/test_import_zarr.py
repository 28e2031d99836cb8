"""`equimanip import zarr`: a DP3-layout store recorded elsewhere gains the constant gravity key
that equibot, e3flow and sdp observe; keys renamed / dropped; the layout checked."""

import numpy as np
import pytest

from equimanip.commands import dataset_import
from equimanip.commands.dataset import ImportZarr
from equimanip.commands.train import build_policy_config
from equimanip.data import ReplayStore, make_synthetic_episodes, write_store
from equimanip.data._convert import parse_gravity
from equimanip.policies import make_policy


@pytest.fixture
def dp3_store(tmp_path):
    """A store as DP3's tools write it: point_cloud, agent_pos, action; no gravity."""
    eps, meta = make_synthetic_episodes(2, 12, 16, seed=5)
    eps = [{k: v for k, v in ep.items() if k != "gravity"} for ep in eps]
    return write_store(tmp_path / "dp3.zarr", eps, {"attrs": {"task": "elsewhere"}})


def _equibot():
    return make_policy(build_policy_config("equibot", "tiny", ("horizon=4", "n_action_steps=2")))


def test_gravity_option_lets_equibot_train_on_a_dp3_store(dp3_store, tmp_path):
    store = ReplayStore.open(dp3_store)
    with pytest.raises(ValueError, match="gravity"):  # the reported defect
        _equibot().make_dataset(store)
    out = tmp_path / "with_gravity.zarr"
    args = ImportZarr(src=dp3_store, out=out, gravity="0,0,-2")
    assert dataset_import.main(args) == 0
    new = ReplayStore.open(out)
    np.testing.assert_array_equal(new["gravity"], np.tile([0, 0, -1], (24, 1)).astype(np.float32))
    for k in store.keys():
        np.testing.assert_array_equal(new[k], store[k])
    assert new.attrs == store.attrs
    assert len(_equibot().make_dataset(new)) > 0


def test_in_place_with_overwrite_and_refusals(dp3_store):
    with pytest.raises(ValueError, match="already exists: pass --overwrite"):
        dataset_import.main(ImportZarr(src=dp3_store, out=dp3_store, gravity="0,0,-1"))
    assert "gravity" not in ReplayStore.open(dp3_store)  # untouched
    dataset_import.main(ImportZarr(src=dp3_store, out=dp3_store, gravity="0,0,-1", overwrite=True))
    assert "gravity" in ReplayStore.open(dp3_store)
    with pytest.raises(ValueError, match="already has a 'gravity' key"):
        dataset_import.main(
            ImportZarr(src=dp3_store, out=dp3_store, gravity="0,0,-1", overwrite=True)
        )


def test_rename_and_layout_check(tmp_path):
    eps, _ = make_synthetic_episodes(2, 8, 16, seed=1)
    renamed = [
        {"state": e["agent_pos"], "action": e["action"], "point_cloud": e["point_cloud"]}
        for e in eps
    ]
    src = write_store(tmp_path / "a.zarr", renamed)
    out = tmp_path / "b.zarr"
    dataset_import.main(ImportZarr(src=src, out=out, rename=("state=agent_pos",), drop=()))
    assert ReplayStore.open(out).keys() == ["action", "agent_pos", "point_cloud"]
    bad = [{"agent_pos": e["agent_pos"][:, :7], "action": e["action"]} for e in eps]
    src = write_store(tmp_path / "c.zarr", bad)
    with pytest.raises(ValueError, match=r"'agent_pos' is float32\(7,\) per step.*\(13,\)"):
        dataset_import.main(ImportZarr(src=src, out=tmp_path / "d.zarr"))
    assert not (tmp_path / "d.zarr").exists()
    with pytest.raises(ValueError, match="has no key 'nope'"):
        dataset_import.main(ImportZarr(src=src, out=tmp_path / "d.zarr", drop=("nope",)))


@pytest.mark.parametrize("text", ["0,0", "0,0,0", "a,b,c", "0,nan,1"])
def test_bad_gravity_named(text):
    with pytest.raises(ValueError, match=r"gravity="):
        parse_gravity(text)
    with pytest.raises(ValueError, match=r"gravity="):
        ImportZarr(src="x", out="y", gravity=text)
