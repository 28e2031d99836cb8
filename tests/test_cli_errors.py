"""Errors a user can act on: ``equimanip <command>: error: <message>`` and exit 2, with the
traceback only under ``--debug`` / EQUIMANIP_DEBUG=1; a bug keeps its traceback (exit 1)."""

import os
import subprocess
import sys
import types
from dataclasses import dataclass
from pathlib import Path

import pytest

from equimanip import cli
from equimanip.eval import EvaluationError


@dataclass(kw_only=True)
class _BoomArgs:
    kind: str


def _boom(args: _BoomArgs) -> int:
    errors = {
        "value": ValueError("episodes=0 must be >= 1"),
        "missing": FileNotFoundError(2, "No such file or directory", "/no/such/store.zarr"),
        "key": KeyError("action"),
        "own": EvaluationError("evaluation stopped at episode ...", episode={}, results={}),
        "oom": MemoryError("cannot allocate 40 GiB"),
        "bug": TypeError("unsupported operand type(s) for +: 'int' and 'str'"),
        "interrupt": KeyboardInterrupt(),
    }
    raise errors[args.kind]


@pytest.fixture
def boom(monkeypatch):
    """A command `equimanip boom --kind K` whose main raises the error named K."""
    module = types.ModuleType("_equimanip_boom")
    module.Args, module.main = _BoomArgs, _boom
    monkeypatch.setitem(sys.modules, "_equimanip_boom", module)
    monkeypatch.setitem(cli.COMMANDS, "boom", ("_equimanip_boom", "raises an error"))
    monkeypatch.delenv("EQUIMANIP_DEBUG", raising=False)


@pytest.mark.parametrize(
    "kind, message",
    [
        ("value", "episodes=0 must be >= 1"),
        ("missing", "No such file or directory: '/no/such/store.zarr'"),
        ("key", "missing key 'action'"),
        ("own", "evaluation stopped at episode ..."),
        ("oom", "cannot allocate 40 GiB"),
    ],
)
def test_expected_error_is_one_line_and_exit_2(boom, capsys, kind, message):
    assert cli.main(["boom", "--kind", kind]) == 2
    captured = capsys.readouterr()
    assert captured.err.splitlines()[0] == f"equimanip boom: error: {message}"
    assert "Traceback" not in captured.err and "--debug" in captured.err
    assert captured.out == ""


def test_debug_flag_and_env_var_show_the_traceback(boom, capsys, monkeypatch):
    assert cli.main(["--debug", "boom", "--kind", "value"]) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "in _boom" in err
    assert err.splitlines()[-1] == "equimanip boom: error: episodes=0 must be >= 1"
    monkeypatch.setenv("EQUIMANIP_DEBUG", "1")
    assert cli.main(["boom", "--kind", "missing"]) == 2
    assert "Traceback (most recent call last)" in capsys.readouterr().err


def test_bug_keeps_its_traceback_and_asks_for_a_report(boom, capsys):
    assert cli.main(["boom", "--kind", "bug"]) == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "in _boom" in err
    assert "equimanip boom: internal error: TypeError: unsupported operand" in err
    assert "This is a bug in equimanip" in err


def test_interrupt_is_one_line_and_exit_130(boom, capsys):
    assert cli.main(["boom", "--kind", "interrupt"]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "equimanip boom: interrupted"


def test_tyro_argument_errors_keep_their_behaviour(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["eval", "--run", "r", "--episodes", "many"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "many" in err and "equimanip eval: error" not in err


def test_eval_of_a_missing_run_is_an_error_not_a_traceback(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("EQUIMANIP_DEBUG", raising=False)
    assert cli.main(["eval", "--run", str(tmp_path / "nope"), "--out", str(tmp_path / "ev")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"equimanip eval: error: policy_or_run='{tmp_path / 'nope'}' is neither")
    assert "Traceback" not in err and not (tmp_path / "ev").exists()


def test_console_script_prints_the_error_and_exits_2(tmp_path):
    script = Path(sys.executable).with_name("equimanip")
    assert script.is_file(), f"console script {script} is not installed"
    env = {k: v for k, v in os.environ.items() if k != "EQUIMANIP_DEBUG"}
    out = subprocess.run(
        [str(script), "eval", "--run", str(tmp_path / "nope")],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert out.returncode == 2, out.stderr
    assert out.stderr.splitlines()[0].startswith("equimanip eval: error: policy_or_run=")
    assert "Traceback" not in out.stderr


@pytest.mark.parametrize("keep", [0.5, 0.001, 0.0])
def test_a_damaged_policy_file_is_one_line_naming_it(tmp_path, capsys, monkeypatch, keep):
    """A truncated (or emptied) exported policy/model.safetensors: `serve` (and every loader:
    eval, view, load_policy) says which file, in one line (it was `internal error:
    SafetensorError` with a traceback and no path)."""
    import torch

    from equimanip.policies import config_class, load_policy, make_policy, save_policy

    monkeypatch.delenv("EQUIMANIP_DEBUG", raising=False)
    torch.manual_seed(0)
    policy = make_policy(config_class("dp").tiny(obs_keys=("agent_pos",)))
    saved = save_policy(policy, tmp_path / "policy")
    weights = saved / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: int(len(data) * keep)])
    assert cli.main(["serve", "--run", str(saved), "--port", "0"]) == 2
    err = capsys.readouterr().err
    first = err.splitlines()[0]
    assert first.startswith(f"equimanip serve: error: checkpoint weights '{weights}' are damaged")
    assert "Traceback" not in err
    with pytest.raises(ValueError, match="save or export the policy again"):
        load_policy(saved)
    weights.unlink()
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        load_policy(saved)
