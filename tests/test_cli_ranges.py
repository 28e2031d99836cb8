"""Every numeric argument of eval / render / demo / bench is range-checked before anything runs
or is written: tyro's error box names the field and the value, exit code 2."""

import json

import pytest

from equimanip.cli import main


def _exit_code(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # tyro's argument errors
        return int(exc.code)


@pytest.fixture
def fake_run(tmp_path):
    """A run directory that names its task but holds no loadable policy: a check that comes
    after loading (or running) fails on the weights, not on the number."""
    (tmp_path / "run" / "policy").mkdir(parents=True)
    (tmp_path / "run" / "policy" / "config.json").write_text("{}")
    (tmp_path / "run" / "data.json").write_text(json.dumps({"task": "pick_place"}))
    return tmp_path / "run"


@pytest.mark.parametrize(
    "flag, value, shown",
    [
        ("--max-steps", "-3", "max_steps=-3"),
        ("--max-steps", "0", "max_steps=0"),
        ("--episodes", "0", "episodes=0"),
        ("--workers", "0", "workers=0"),
        ("--seed-offset", "-1", "seed_offset=-1"),
        ("--gifs", "-1", "gifs=-1"),
        ("--n-points", "0", "n_points=0"),
        ("--episode-timeout", "0", "episode_timeout=0.0"),
    ],
)
def test_eval_numbers(fake_run, capsys, flag, value, shown):
    out = fake_run / "ev"
    assert _exit_code(["eval", "--run", str(fake_run), "--out", str(out), flag, value]) == 2
    assert shown in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize(
    "argv, shown",
    [
        (["render", "--task", "pick_place", "--seed", "-1"], "seed=-1"),
        (["render", "--task", "pick_place", "--max-steps", "0"], "max_steps=0"),
        (["render", "--task", "pick_place", "--width", "4"], "width=4"),
        (["render", "--task", "pick_place", "--fps", "0"], "fps=0"),
        (["demo", "--demos", "0"], "demos=0"),
        (["demo", "--episodes", "0"], "episodes=0"),
        (["demo", "--minutes", "-1"], "minutes=-1"),
        (["demo", "--n-points", "0"], "n_points=0"),
        (["demo", "--batch-size", "0"], "batch_size=0"),
        (["demo", "--workers", "0"], "workers=0"),
        (["demo", "--seed", "-2"], "seed=-2"),
        (["bench", "env", "--steps", "0"], "steps=0"),
        (["bench", "env", "--seed", "-1"], "seed=-1"),
        (["bench", "env", "--n-points", "0"], "n_points=0"),
        (["bench", "ops", "--repeats", "0"], "repeats=0"),
        (["bench", "ops", "--seed", "-1"], "seed=-1"),
        (["bench", "ops", "--lmax", "-1"], "lmax=-1"),
        (["bench", "policies", "--n-points", "0"], "n_points=0"),
        (["bench", "policies", "--threads", "0"], "threads=0"),
        (["bench", "policies", "--repeats", "0"], "repeats=0"),
    ],
)
def test_render_demo_bench_numbers(tmp_path, monkeypatch, capsys, argv, shown):
    monkeypatch.chdir(tmp_path)  # demo's and render's default outputs would land here
    out = ["--out", str(tmp_path / ("x.gif" if argv[0] == "render" else "demo"))]
    assert _exit_code(argv + (out if argv[0] in ("render", "demo") else [])) == 2
    assert shown in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
