"""The real chain on tiny sizes: synthetic store -> train CLI -> eval CLI on a built-in task."""

import json

import pytest

from equimanip.cli import main as cli_main
from equimanip.commands import eval as eval_cli
from equimanip.commands import train as train_cli
from equimanip.data import make_synthetic_store


def test_train_then_eval_run_dir(tmp_path, capsys):
    store = tmp_path / "s.zarr"
    make_synthetic_store(store, n_episodes=2, episode_len=20, n_points=32)
    run = tmp_path / "run"
    assert (
        train_cli.main(
            train_cli.Args(
                policy="dp3",
                data=store,
                out=run,
                steps=1,
                batch_size=4,
                preset="tiny",
                set=("horizon=8", "n_action_steps=4"),
                device="cpu",
                progress=False,
            )
        )
        == 0
    )
    # the run was trained on the store's task: another one is refused, naming both, before
    # anything is loaded or written
    small = ["--settings", "canonical", "--episodes", "1", "--max-steps", "2", "--no-progress"]
    assert cli_main(["eval", "--run", str(run), "--task", "pick_place", *small]) == 2
    err = capsys.readouterr().err
    assert (
        "equimanip eval: error: evaluate: task='pick_place', but the run was trained on task "
        "'synthetic_pick'" in err
    )
    assert "--allow-other-task" in err and "Traceback" not in err
    assert not (run / "eval").exists()
    args = dict(run=run, task="pick_place", settings="canonical,se3", episodes=1, max_steps=4)
    with pytest.raises(ValueError, match="trained on task 'synthetic_pick'"):
        eval_cli.main(eval_cli.Args(**args, n_points=64, progress=False))
    assert (
        eval_cli.main(eval_cli.Args(**args, n_points=64, allow_other_task=True, progress=False))
        == 0
    )
    res = json.loads((run / "eval" / "pick_place" / "results.json").read_text())
    assert res["policy"] == "dp3"
    assert (res["task"], res["trained_task"], res["other_task"]) == (
        "pick_place",
        "synthetic_pick",
        True,
    )
    assert res["partial"] is False and res["failure"] is None
    for s in ("canonical", "se3"):
        ep = res["settings"][s]["results"]
        assert [(e["seed"], e["steps"]) for e in ep] == [(10_000, 4)]
    out = capsys.readouterr().out
    assert "| canonical |" in out and "(trained on `synthetic_pick`)" in out
    assert (run / "eval" / "pick_place" / "success_rate.png").is_file()
