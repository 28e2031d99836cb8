import json

import pytest
import torch
from _eval_fakes import LineEnv, ScriptedPolicy

from equimanip.eval import EVAL_SEED_OFFSET, evaluate, markdown_table, wilson_interval


@pytest.mark.parametrize(
    "k, n, low, high",
    [
        (0, 10, 0.0, 0.2775),
        (5, 10, 0.2366, 0.7634),
        (8, 10, 0.4902, 0.9433),
        (10, 10, 0.7225, 1.0),
        (1, 1, 0.2065, 1.0),
        (50, 100, 0.4038, 0.5962),
    ],
)
def test_wilson_known_values(k, n, low, high):
    torch.testing.assert_close(wilson_interval(k, n), (low, high), rtol=0, atol=5e-4)


def test_wilson_bad_input():
    with pytest.raises(ValueError, match="n=0"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="successes=11"):
        wilson_interval(11, 10)


def test_evaluate_writes_results_table_chart(tmp_path):
    res = evaluate(
        ScriptedPolicy(),
        "line",
        settings=("canonical", "se3"),
        episodes=10,
        make_env=LineEnv,
        out_dir=tmp_path,
        gifs=1,
        progress=False,
    )
    assert res["seed_offset"] == EVAL_SEED_OFFSET
    for s in ("canonical", "se3"):
        r = res["settings"][s]
        assert [e["seed"] for e in r["results"]] == list(range(10_000, 10_010))
        # even seeds: goal +3 reached at step 5 (chunks of 2 actions from x = 0, 1, 2); odd: never
        assert r["successes"] == 5
        assert [e["steps"] for e in r["results"]][:2] == [5, 6]
        torch.testing.assert_close((r["ci_low"], r["ci_high"]), (0.2366, 0.7634), rtol=0, atol=5e-4)
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["settings"]["se3"]["successes"] == 5
    table = (tmp_path / "results.md").read_text()
    assert "| canonical | 50% (5/10) | 24–76% | 10 | 5.5 |" in table
    assert table == markdown_table(res)
    assert "Same outcome as `canonical`, seed by seed: se3 10/10." in table
    flipped = json.loads(json.dumps(res))  # one se3 seed with the other outcome
    first = flipped["settings"]["se3"]["results"][0]
    first["success"] = not first["success"]
    assert "seed by seed: se3 9/10." in markdown_table(flipped)
    png = (tmp_path / "success_rate.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 1000
    gif = (tmp_path / "gifs" / "canonical_10000.gif").read_bytes()
    assert gif[:6] == b"GIF89a"
    assert not (tmp_path / "gifs" / "canonical_10001.gif").exists()


def test_evaluate_two_workers_matches_one(tmp_path):
    one = evaluate(
        ScriptedPolicy(),
        "line",
        settings=("canonical",),
        episodes=6,
        make_env=LineEnv,
        progress=False,
        seed_offset=20_001,
    )
    two = evaluate(
        ScriptedPolicy(),
        "line",
        settings=("canonical",),
        episodes=6,
        make_env=LineEnv,
        progress=False,
        seed_offset=20_001,
        workers=2,
    )

    def strip(r):
        return [
            (e["seed"], e["success"], e["steps"]) for e in r["settings"]["canonical"]["results"]
        ]

    assert strip(one) == strip(two)
    assert one["settings"]["canonical"]["successes"] == 3


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(episodes=0), "episodes=0"),
        (dict(workers=0), "workers=0"),
        (dict(settings=()), "settings is empty"),
        (dict(seed_offset=-1), "seed_offset=-1"),
        (dict(max_steps=-3), "max_steps=-3"),  # wrote a 0% table
        (dict(max_steps=0), "max_steps=0"),
        (dict(gifs=-1), "gifs=-1"),
        (dict(n_points=0), "n_points=0"),
        (dict(episode_timeout=0.0), "episode_timeout=0.0"),
    ],
)
def test_evaluate_bad_input(kw, msg):
    base = dict(settings=("canonical",), episodes=2, make_env=LineEnv, progress=False)
    base.update(kw)
    with pytest.raises(ValueError, match=msg):
        evaluate(ScriptedPolicy(), "line", **base)


def test_evaluate_rejects_unknown_path(tmp_path):
    with pytest.raises(ValueError, match="neither a run directory"):
        evaluate(tmp_path, "line", make_env=LineEnv, progress=False)


def test_env_kwargs_follow_the_training_store():
    """The evaluator observes what the run was trained on: cloud size, table and gripper points
    as recorded in data.json (defaults for a run without them)."""
    from equimanip.eval._evaluate import env_kwargs_for

    pol = ScriptedPolicy()
    info = {"n_points": 256, "table_points": False, "gripper_points": False}
    kw = env_kwargs_for(pol, info)
    assert (kw["n_points"], kw["table_points"], kw["gripper_points"]) == (256, False, False)
    kw = env_kwargs_for(pol, {})
    assert (kw["n_points"], kw["table_points"], kw["gripper_points"]) == (1024, True, True)
    assert env_kwargs_for(pol, info, n_points=512)["n_points"] == 512
    assert kw["point_rgb"] is False  # the scripted policy observes no colours
    pol.config.obs_keys = ("point_cloud", "point_rgb", "agent_pos")
    assert env_kwargs_for(pol, info)["point_rgb"] is True


def test_policy_object_is_evaluated_on_its_stores_clouds(monkeypatch):
    """The trainer's in-run evaluation passes a policy object and the run's data.json: the
    default env factory gets that cloud layout (not the 1024-point, table-and-gripper default)."""
    import equimanip.envs

    seen = []

    def recording_make(task, setting="canonical", seed=0, **kw):
        seen.append(kw)
        return LineEnv(task, setting, seed)

    monkeypatch.setattr(equimanip.envs, "make", recording_make)
    monkeypatch.setattr(equimanip.envs, "TASKS", {"line": None})
    info = {"task": "line", "n_points": 64, "table_points": False, "gripper_points": False}
    res = evaluate(ScriptedPolicy(), episodes=2, run_info=info, progress=False)
    assert res["task"] == "line" and res["settings"]["canonical"]["successes"] == 1
    assert seen and all(
        (k["n_points"], k["table_points"], k["gripper_points"]) == (64, False, False) for k in seen
    ), seen


def _run_dir(tmp_path, task):
    """A run directory naming its task; its policy is not loadable (the check comes first)."""
    run = tmp_path / "run"
    (run / "policy").mkdir(parents=True)
    (run / "policy" / "config.json").write_text("{}")
    (run / "data.json").write_text(json.dumps({"task": task}))
    return run


def test_run_is_refused_on_a_task_it_was_not_trained_on(tmp_path):
    run = _run_dir(tmp_path, "pick_place")
    with pytest.raises(ValueError, match="task='line', but the run was trained on task 'pick_pl"):
        evaluate(run, "line", make_env=LineEnv, out_dir=tmp_path / "ev", progress=False)
    assert not (tmp_path / "ev").exists()


def test_corrupt_data_json_is_named(tmp_path):
    run = _run_dir(tmp_path, "pick_place")
    (run / "data.json").write_text('{"task": "pick_pl')  # cut short
    with pytest.raises(ValueError, match="data.json' is not valid JSON"):
        evaluate(run, "pick_place", make_env=LineEnv, progress=False)
    (run / "data.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="data.json' holds a list, not a JSON object"):
        evaluate(run, "pick_place", make_env=LineEnv, progress=False)


def test_task_check_accepts_own_task_multi_and_explicit_other():
    from equimanip.eval._evaluate import _check_task

    _check_task("pick_place", {"task": "pick_place"}, allow_other_task=False)
    _check_task("pick_place", {"task": "multi"}, allow_other_task=False)  # any of its tasks
    _check_task("pick_place", {}, allow_other_task=False)  # a saved policy names no task
    _check_task("lift", {"task": "pick_place"}, allow_other_task=True)
    with pytest.raises(ValueError, match="allow_other_task"):
        _check_task("lift", {"task": "pick_place"}, allow_other_task=False)


def test_other_task_is_recorded(tmp_path):
    """run_info (the trainer's statement) is recorded, not enforced: its eval task is chosen."""
    res = evaluate(
        ScriptedPolicy(), "line", episodes=2, make_env=LineEnv, run_info={"task": "reach"},
        out_dir=tmp_path, progress=False,
    )  # fmt: skip
    assert (res["trained_task"], res["other_task"], res["partial"]) == ("reach", True, False)
    assert "**scripted** on `line` (trained on `reach`)" in (tmp_path / "results.md").read_text()
    same = evaluate(ScriptedPolicy(), "line", episodes=2, make_env=LineEnv, progress=False,
                    run_info={"task": "line"})  # fmt: skip
    assert (same["trained_task"], same["other_task"]) == ("line", False)
