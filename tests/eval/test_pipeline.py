"""The real chain on tiny sizes: synthetic store -> train CLI -> eval CLI on a built-in task."""

import json

from equimanip.commands import train as train_cli
from equimanip.data import make_synthetic_store
from equimanip.eval import cli as eval_cli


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
    assert (
        eval_cli.main(
            eval_cli.Args(
                run=run,
                task="pick_place",
                settings="canonical,se3",
                episodes=1,
                max_steps=4,
                n_points=64,
                progress=False,
            )
        )
        == 0
    )
    res = json.loads((run / "eval" / "pick_place" / "results.json").read_text())
    assert res["policy"] == "dp3"
    for s in ("canonical", "se3"):
        ep = res["settings"][s]["results"]
        assert [(e["seed"], e["steps"]) for e in ep] == [(10_000, 4)]
    assert "| canonical |" in capsys.readouterr().out
    assert (run / "eval" / "pick_place" / "success_rate.png").is_file()
