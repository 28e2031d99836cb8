"""The presets of every family (one table per config class), the shared field names and the
old names that saved runs still use."""

import dataclasses
import json
import warnings

import pytest
import torch

from equimanip.data import make_synthetic_store
from equimanip.policies import (
    config_class,
    config_from_dict,
    config_to_dict,
    load_policy,
    make_policy,
    policy_names,
    preset_names,
    save_policy,
    setting_name,
)
from equimanip.policies.components import SchedulerConfig
from equimanip.policies.equibot import EquiBotConfig

NAMES = policy_names()


@pytest.mark.parametrize("name", NAMES)
def test_preset_names_and_the_named_classmethods(name):
    cls = config_class(name)
    names = preset_names(name)
    assert names == tuple(sorted(names)) and "default" in names and "tiny" in names
    assert cls.preset("default") == cls()
    for p in ("tiny", "cpu", "paper"):
        if p in names:  # the classmethods are the table's entries
            assert getattr(cls, p)() == cls.preset(p)


def test_paper_where_the_family_has_it():
    for name in ("equibot", "e3flow", "sdp", "equact"):
        assert "paper" in preset_names(name)
    assert preset_names("dp") == ("cpu", "default", "tiny")


def test_unknown_preset_names_the_policy_the_name_and_the_valid_ones():
    with pytest.raises(ValueError, match=r"'e3flow'.*'huge'.*cpu, default, paper, tiny"):
        config_class("e3flow").preset("huge")
    with pytest.raises(ValueError, match="no field"):
        EquiBotConfig.preset("cpu", widht=(8,))


def test_nested_overrides_name_only_the_fields_they_change():
    paper = EquiBotConfig.preset("paper", scheduler={"num_inference_steps": 10})
    assert paper.scheduler == SchedulerConfig(
        kind="ddpm", num_train_timesteps=100, num_inference_steps=10
    )
    sched = SchedulerConfig(kind="ddim", num_inference_steps=3)
    assert EquiBotConfig.preset("paper", scheduler=sched).scheduler == sched
    with pytest.raises(ValueError, match="no field"):
        EquiBotConfig.preset("paper", scheduler={"steps": 10})


OLD_NAMES = [
    ("e3flow", {"encoder_points": "input_points", "edge_r_max": "r_max"}),
    ("sdp", {"encoder_points": "input_points", "edge_r_max": "r_max"}),
    ("equibot", {"encoder_points": "input_points"}),
]


@pytest.mark.parametrize("name,renamed", OLD_NAMES)
def test_a_saved_config_with_old_field_names_loads_to_the_same_config(name, renamed):
    cfg = config_class(name).preset("cpu")
    doc = config_to_dict(cfg)
    for old, new in renamed.items():
        doc[old] = doc.pop(new)
    doc = json.loads(json.dumps(doc))
    with pytest.warns(DeprecationWarning) as record:
        loaded = config_from_dict(type(cfg), doc)
    assert loaded == cfg
    text = " ".join(str(w.message) for w in record)
    for old, new in renamed.items():
        assert f"'{old}' is now '{new}'" in text
        assert getattr(loaded, old) == getattr(loaded, new)  # the read-only alias
    with pytest.raises(ValueError, match="both"):
        config_from_dict(type(cfg), {**doc, "input_points": 256})


@pytest.mark.parametrize("name,renamed", OLD_NAMES)
def test_old_names_as_settings_and_preset_overrides(name, renamed):
    cls = config_class(name)
    for old, new in renamed.items():
        with pytest.warns(DeprecationWarning, match=f"'{old}' is now '{new}'"):
            assert setting_name(cls, old) == new
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert setting_name(cls, "scheduler.kind" if name != "e3flow" else "image.width")
    with pytest.warns(DeprecationWarning):
        assert cls.preset("tiny", encoder_points=40).input_points == 40


def test_a_run_saved_under_the_old_names_loads_and_acts_the_same(tmp_path):
    """A run whose config.json holds ``encoder_points`` / ``edge_r_max`` (E3Flow's names before
    they became EquAct's ``input_points`` / ``r_max``) loads with the same weights and actions."""
    torch.manual_seed(0)
    policy = make_policy(config_class("e3flow").tiny(obs_keys=("point_cloud", "agent_pos")))
    store = make_synthetic_store(None, n_episodes=2, episode_len=20, n_points=32, seed=0)
    data = policy.make_dataset(store)
    policy.fit_normalizer(data)
    batch = data.get_batch([0, 5])
    run = save_policy(policy, tmp_path / "run")
    doc = json.loads((run / "config.json").read_text())
    doc["config"]["encoder_points"] = doc["config"].pop("input_points")
    doc["config"]["edge_r_max"] = doc["config"].pop("r_max")
    (run / "config.json").write_text(json.dumps(doc))
    with pytest.warns(DeprecationWarning, match="'edge_r_max' is now 'r_max'"):
        loaded = load_policy(run)
    assert dataclasses.asdict(loaded.config) == dataclasses.asdict(policy.config)
    policy.eval()
    obs = {k: v for k, v in batch.items() if k.startswith("obs/")}
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(1))
    b = loaded.predict_action(obs, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
