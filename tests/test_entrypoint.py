import json
import subprocess
import sys

import pytest

from equimanip.cli import main


def test_usage_and_unknown_command(capsys):
    assert main([]) == 0
    assert "check" in capsys.readouterr().out
    assert main(["frobnicate"]) == 2
    assert "unknown command 'frobnicate'" in capsys.readouterr().err
    assert main(["bench", "nope"]) == 2


def test_check_json_subset(capsys):
    assert main(["check", "--json", "--elements", "3", "--only", "geometry"]) == 0
    rows = json.loads(capsys.readouterr().out)
    keys = {"layer", "group", "err64", "err32", "max64", "max32", "ok"}
    assert rows and all(set(r) == keys for r in rows)
    assert all(r["ok"] and r["err64"] < 1e-10 for r in rows)


def test_check_exit_code_when_nothing_matches(capsys):
    assert main(["check", "--only", "no-such-layer"]) == 2


def test_module_entry_point_runs():
    out = subprocess.run(
        [sys.executable, "-m", "equimanip", "--help"], capture_output=True, text=True, check=True
    )
    assert "usage: equimanip" in out.stdout


@pytest.mark.parametrize(
    "argv",
    [
        ["demo"],
        ["serve"],
        ["view"],
        ["import", "lerobot"],
        ["import", "robomimic"],
        ["import", "zarr"],
        ["export"],
        ["bench", "env"],
        ["bench", "ops"],
        ["bench", "policies"],
    ],
)
def test_help_shows_an_example(argv, capsys):
    """Every command's --help shows a runnable example of itself."""
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert f"Example: equimanip {' '.join(argv)}" in out, out[:600]
