"""Evaluating in the tilt settings (the CLI, the gravity observation, the results) and the
success-against-tilt curve of `equimanip plot`."""

import json

import pytest

from equimanip.cli import main as cli_main
from equimanip.commands import eval as eval_cli
from equimanip.commands import train as train_cli
from equimanip.data import make_synthetic_store
from equimanip.eval import curve


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tilt_run")
    store = tmp / "s.zarr"
    make_synthetic_store(store, n_episodes=2, episode_len=20, n_points=32)
    run = tmp / "run"
    args = train_cli.Args(
        policy="equibot",
        data=store,
        out=run,
        steps=1,
        batch_size=4,
        preset="tiny",
        set=("horizon=8", "n_action_steps=4"),
        device="cpu",
        progress=False,
    )
    assert train_cli.main(args) == 0
    return run


def test_eval_in_the_tilt_settings_records_them_and_the_gravity_observation(run, tmp_path):
    settings = "canonical,se3,tilt,tilt:30"
    args = eval_cli.Args(run=run, task="pick_place", settings=settings, episodes=1, max_steps=2,
                         n_points=64, allow_other_task=True, progress=False, out=tmp_path / "e",
                         gravity_obs="workspace")  # fmt: skip
    assert eval_cli.main(args) == 0
    res = json.loads((tmp_path / "e" / "results.json").read_text())
    assert list(res["settings"]) == settings.split(",")
    assert res["gravity_obs"] == "workspace"
    for row in res["settings"].values():
        assert [(e["seed"], e["steps"]) for e in row["results"]] == [(10_000, 2)]


@pytest.mark.parametrize(
    "argv,match",
    [
        (["--settings", "canonical,tilt:abc"], "tilt:abc"),
        (["--settings", "tilt", "--gravity-obs", "imu"], "gravity_obs='imu'"),
    ],
)
def test_bad_tilt_arguments_are_named(run, capsys, argv, match):
    base = ["eval", "--run", str(run), "--task", "pick_place", "--episodes", "1",
            "--allow-other-task", "--no-progress"]  # fmt: skip
    assert _exit_code([*base, *argv]) == 2
    assert match in capsys.readouterr().err


def _exit_code(argv) -> int:
    """The CLI's exit code (tyro exits 2 itself for an argument refused while parsing)."""
    try:
        return cli_main(argv)
    except SystemExit as e:
        return int(e.code)


def _results(tmp_path, name, rates, policy="p"):
    settings = {
        f"tilt:{d}": {"successes": s, "episodes": 4, "success_rate": s / 4} for d, s in rates
    }
    res = {"policy": policy, "task": "pick_place", "seed_offset": 10_000,
           "episodes_per_setting": 4, "settings": settings}  # fmt: skip
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(res))
    return path


def test_plot_draws_one_line_per_result_and_the_experts_ceiling(tmp_path, capsys):
    a = _results(tmp_path, "a", [(30, 1), (0, 4), (15, 3)])
    b = _results(tmp_path, "b", [(0, 4), (15, 0), (30, 0)])
    assert curve.curve_points(json.loads(a.read_text())) == [(0.0, 4, 4), (15.0, 3, 4),
                                                             (30.0, 1, 4)]  # fmt: skip
    out = tmp_path / "docs" / "curve.png"
    argv = ["plot", "--results", f"eq={a}", f"dp3={b}", "--expert", "--out", str(out)]
    assert cli_main(argv) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = capsys.readouterr().out
    assert "eq: 0° 4/4, 15° 3/4, 30° 1/4" in text and "dp3: 0° 4/4" in text
    assert "expert: 0° 4/4, 15° 4/4, 30° 4/4" in text  # pick_place's expert up to 30°


def test_plot_refuses_results_without_tilt_settings_and_keeps_the_old_picture(tmp_path, capsys):
    res = tmp_path / "r.json"
    res.write_text(json.dumps({"policy": "p", "task": "t", "settings": {"se3": {}}}))
    out = tmp_path / "c.png"
    out.write_bytes(b"old")
    assert cli_main(["plot", "--results", f"x={res}", "--out", str(out)]) == 2
    assert "no tilt:DEG setting" in capsys.readouterr().err
    assert out.read_bytes() == b"old"
    assert _exit_code(["plot", "--results", "nolabel", "--out", str(out)]) == 2
    assert "LABEL=PATH" in capsys.readouterr().err
    assert cli_main(["plot", "--results", f"x={tmp_path / 'missing.json'}", "--out", str(out)]) == 2
    assert "missing.json" in capsys.readouterr().err
