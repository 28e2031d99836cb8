"""``equimanip train``: refused commands write nothing; bad numbers are named."""

import dataclasses
import json
import math
import os
import shutil

import pytest
import torch
from _run_files import snapshot

from equimanip.commands.train import Args, main
from equimanip.data import make_synthetic_store
from equimanip.train import RunLock, RunLockedError, load_checkpoint

_TINY_DP3 = dict(
    policy="dp3",
    batch_size=8,
    preset="tiny",
    set=("horizon=8", "n_action_steps=4"),
    device="cpu",
    warmup=1,
    progress=False,
    lr=1e-3,
)


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("stores")
    make_synthetic_store(root / "a.zarr", n_episodes=3, episode_len=20, n_points=32)
    make_synthetic_store(root / "b.zarr", n_episodes=2, episode_len=20, n_points=32)
    return root


@pytest.fixture(scope="module")
def trained_run(stores, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "run"
    assert main(Args(data=stores / "a.zarr", out=out, steps=2, **_TINY_DP3)) == 0
    return out


def _refusals(stores, out):
    a, b = stores / "a.zarr", stores / "b.zarr"
    common = dict(_TINY_DP3, out=out)
    return {
        # the defect: data.json was rewritten with b's task before the trainer refused
        "no_resume_other_data": (
            Args(data=b, steps=4, **common),
            ValueError,
            "already holds checkpoints",
        ),
        "resume_other_data": (
            Args(data=b, steps=4, resume=True, **common),
            ValueError,
            "episodes=2",
        ),
        "resume_other_lr": (
            Args(data=a, steps=4, resume=True, **{**common, "lr": 3e-4}),
            ValueError,
            r"lr: 0.001 -> 0.0003",
        ),
        "locked": (Args(data=a, steps=4, resume=True, **common), RunLockedError, "pid"),
    }


@pytest.mark.parametrize(
    "case", ["no_resume_other_data", "resume_other_data", "resume_other_lr", "locked"]
)
def test_a_refused_command_leaves_the_run_byte_identical(case, stores, trained_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(trained_run, out)
    args, error, message = _refusals(stores, out)[case]
    lock = RunLock(out).acquire() if case == "locked" else None
    try:
        before = snapshot(out)
        with pytest.raises(error, match=message):
            main(args)
        assert snapshot(out) == before
    finally:
        if lock is not None:
            lock.release()
    assert json.loads((out / "data.json").read_text())["episodes"] == 3
    assert load_checkpoint(out)["step"] == 2


def test_override_flag_applies_a_new_lr_on_resume(stores, trained_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(trained_run, out)
    args = Args(
        data=stores / "a.zarr",
        out=out,
        steps=3,
        resume=True,
        override=("lr",),
        **{**_TINY_DP3, "lr": 3e-4},
    )
    with pytest.warns(UserWarning, match="override lr"):
        assert main(args) == 0
    assert json.loads((out / "overrides.json").read_text()) == [
        {"step": 2, "field": "lr", "old": 1e-3, "new": 3e-4}
    ]
    assert load_checkpoint(out)["state"]["scheduler"]["base_lrs"] == [3e-4]


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("steps", 0, "steps=0 must be >= 1"),
        ("minutes", -1.0, "minutes=-1.0 must be > 0"),
        ("minutes", math.inf, "minutes=inf must be > 0"),
        ("batch_size", 0, "batch_size=0 must be >= 1"),
        ("lr", 0.0, "lr=0.0 must be > 0"),
        ("lr", math.nan, "lr=nan must be > 0"),
        ("weight_decay", -1e-3, "weight_decay=-0.001 must be >= 0"),
        ("warmup", -1, "warmup=-1 must be >= 0"),
        ("grad_clip", 0.0, "grad_clip=0.0 must be > 0"),
        ("ckpt_every", -1, "ckpt_every=-1 must be >= 0"),
        ("log_every", -5, "log_every=-5 must be >= 0"),
        ("num_workers", -1, "num_workers=-1 must be >= 0"),
        ("eval_every", -1, "eval_every=-1 must be >= 0"),
        ("eval_episodes", 0, "eval_episodes=0 must be >= 1"),
        ("eval_workers", 0, "eval_workers=0 must be >= 1"),
        ("seed", -1, "seed=-1 must be >= 0"),
    ],
)
def test_args_range_checks_name_field_and_value(field, value, message, tmp_path):
    kw = dict(policy="dp3", data=tmp_path / "d.zarr", out=tmp_path / "r", steps=1)
    kw[field] = value
    with pytest.raises(ValueError, match=message.replace("+", r"\+")):
        Args(**kw)
    assert not os.path.exists(tmp_path / "r")


def test_args_need_a_length_and_a_sensible_override(tmp_path):
    kw = dict(policy="dp3", data=tmp_path / "d.zarr", out=tmp_path / "r")
    with pytest.raises(ValueError, match="steps or minutes"):
        Args(**kw)
    with pytest.raises(ValueError, match="override=.*needs resume"):
        Args(steps=1, override=("lr",), **kw)
    with pytest.raises(ValueError, match="'preset' is not a hyperparameter"):
        Args(steps=1, resume=True, override=("lr,preset",), **kw)
    assert Args(steps=1, resume=True, override=("lr,batch-size", "seed"), **kw).override == (
        "lr",
        "batch_size",
        "seed",
    )


def _field_helps() -> dict[str, str]:
    """Each Args field's own help (commands/train.py's HELP: the Args are built from it and
    from TrainConfig's fields)."""
    from equimanip.commands.train import HELP

    return {name: " ".join(text.split()) for name, text in HELP.items()}


def test_train_help_shows_each_options_own_help(capsys, monkeypatch):
    """`equimanip train --help`: every option has a help of its own, shown once (the comment
    above --set once stood under every option after it: tyro gives a comment above a field to
    each field that follows it without a blank line)."""
    import tyro

    monkeypatch.setenv("COLUMNS", "100")
    with pytest.raises(SystemExit):
        tyro.cli(Args, args=["--help"], prog="equimanip train")
    shown = "".join(capsys.readouterr().out.replace("│", "").split())  # (wrapped anywhere)
    helps = _field_helps()
    assert set(helps) == {f.name for f in dataclasses.fields(Args)}, "a field without help"
    assert len(set(helps.values())) == len(helps), "two fields share a help"
    for name, text in helps.items():
        assert shown.count("".join(text.split())) == 1, (name, text)
    assert shown.count("every--setaddstothelist") == 1


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--eval-task", "bogus"], "eval_task='bogus' is not a benchmark task"),
        (["--eval-task", "bogus", "--eval-every", "1"], "eval_task='bogus' is not a benchmark"),
        (["--eval-every", "1", "--eval-settings", "upside"], "eval_settings: ['upside'] are not"),
        # the store's task (synthetic_pick) is no benchmark task: refused before writing
        (
            ["--eval-every", "1"],
            "needs eval_task, a benchmark task (the store's task is 'synthetic_pick'",
        ),
        (["--device", "cuda"], "device='cuda': "),
        (["--device", "gpu"], "device='gpu' must be auto, cpu, cuda, cuda:i or mps"),
    ],
)
def test_a_refused_train_is_one_line_and_leaves_no_run_folder(
    extra, message, stores, tmp_path, capsys, monkeypatch
):
    """A train refused for a bad argument writes nothing, not even the run folder (an unknown
    --eval-task left one behind, or trained with it unused); a device this torch cannot use is
    one line naming it (it was an internal error with a traceback)."""
    from equimanip import cli

    monkeypatch.delenv("EQUIMANIP_DEBUG", raising=False)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # a CPU-only torch
    out = tmp_path / "run"
    argv = ["train", "--policy", "dp3", "--data", str(stores / "a.zarr"), "--out", str(out),
            "--steps", "2", "--preset", "tiny", "--batch-size", "8", "--set", "horizon=8",
            "n_action_steps=4", "--no-progress", "--warmup", "1", *extra]  # fmt: skip
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.splitlines()[0].startswith("equimanip train: error: "), err
    assert message in err.splitlines()[0], err
    assert "Traceback" not in err
    assert not out.exists(), sorted(p.name for p in out.iterdir())


def test_the_store_rate_reaches_the_run_and_the_servers_metadata(tmp_path):
    """A store recorded elsewhere (a LeRobot import: its fps as control_hz, no benchmark task):
    the run records the rate, the server reports it; its task stays null, as docs/serve.md
    says."""
    from equimanip.data import make_synthetic_episodes, write_store
    from equimanip.serve import PolicyServer

    eps, meta = make_synthetic_episodes(2, 20, 32)
    meta["attrs"] = {"source": "lerobot", "control_hz": 15, "robot_type": "so100"}
    write_store(tmp_path / "s.zarr", eps, meta)
    out = tmp_path / "run"
    assert main(Args(data=tmp_path / "s.zarr", out=out, steps=1, **_TINY_DP3)) == 0
    assert json.loads((out / "data.json").read_text())["control_hz"] == 15
    m = PolicyServer.from_run(out).metadata
    assert m["control_hz"] == 15.0 and m["run"]["task"] is None
