"""``equimanip demo``: argument checks, the training commands, step skipping, the table, the GIF.

The pipeline's own logic runs for real; its four slow steps (collect, the training children,
the evaluator, the GIF's rollout) are replaced by stand-ins that write what the real ones write
(the real ones have their own tests; the GIF is also recorded once from a real tiny policy).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import tyro

from equimanip.cli import main as cli_main
from equimanip.commands import demo
from equimanip.commands import train as train_cli

SMALL = dict(episodes=2, workers=1, progress=False)


# --------------------------------------------------------------------------- argument checks
@pytest.mark.parametrize(
    "kwargs, shown",
    [
        (dict(policies="dp3,foo"), "policies='dp3,foo': ['foo'] not among"),
        (dict(policies="equact"), "policies='equact': ['equact'] not among"),  # no recipe yet
        (dict(policies=" , "), "policies=' , ' names none of"),
        (dict(policies="dp3,equibot,dp3"), "names one twice"),
        (dict(dp3_steps=0), "dp3_steps=0 must be >= 1"),
        (dict(equibot_steps=-5), "equibot_steps=-5 must be >= 1"),
        (dict(jobs=0), "jobs=0 must be >= 1"),
        (dict(episodes=0), "episodes=0 must be >= 1"),
        (dict(workers=0), "workers=0 must be >= 1"),
        (dict(demos=0), "demos=0 must be >= 1"),
        (dict(seed=-1), "seed=-1 must be >= 0"),
        (dict(max_steps=0), "max_steps=0 must be >= 1"),
        (dict(settings="canonical,bogus"), "settings='canonical,bogus': ['bogus'] not among"),
        (dict(gif_setting="up"), "gif_setting='up' must be one of"),
        (dict(gif_seed=-1), "gif_seed=-1 must be >= 0"),
        (dict(task="nope"), "task='nope' must be one of"),
        (dict(preset="huge"), "preset='huge' must be one of"),
        (dict(minutes=7.0), "minutes=7.0: the demo trains a fixed number of steps"),
    ],
)
def test_bad_arguments_name_the_field_and_value(tmp_path, kwargs, shown):
    with pytest.raises(ValueError) as err:
        demo.Args(out=tmp_path / "demo", **kwargs)
    assert shown in str(err.value)


def test_out_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "f").write_text("mine")
    with pytest.raises(ValueError, match="out='.*f' is a file"):
        demo.Args(out=tmp_path / "f")
    assert (tmp_path / "f").read_text() == "mine"


def test_cli_refuses_before_writing(tmp_path, capsys):
    out = tmp_path / "demo"
    try:
        code = cli_main(["demo", "--out", str(out), "--equibot-steps", "0"])
    except SystemExit as exc:  # tyro's argument errors
        code = int(exc.code)
    assert code == 2
    assert "equibot_steps=0" in capsys.readouterr().err
    assert not out.exists()


def test_every_recipe_has_a_steps_argument():
    args = demo.Args()
    for name in demo.RECIPES:
        assert args.steps_of(name) >= 1
    assert args.policy_names == ("dp3", "equibot")


# ----------------------------------------------------------------------- training commands
@pytest.mark.parametrize("policy", sorted(demo.RECIPES))
def test_train_command_is_the_recipe_in_steps(tmp_path, policy):
    args = demo.Args(out=tmp_path / "d", policies=policy)
    paths = demo._Paths(args.out)
    cmd = demo.train_command(args, paths, policy, resume=False)
    assert cmd[1:4] == ["-m", "equimanip", "train"]
    # the argv is one the train command accepts (flags and --set values included)
    parsed = tyro.cli(train_cli.Args, args=cmd[4:])
    assert parsed.policy == policy and parsed.steps == args.steps_of(policy)
    assert parsed.minutes is None and parsed.compile is False and parsed.resume is False
    assert (parsed.preset, parsed.batch_size, parsed.warmup) == ("cpu", 16, 200)
    assert parsed.lr == demo.RECIPES[policy].lr
    assert parsed.data == paths.demos and parsed.out == paths.run(policy)
    train_cli.build_policy_config(policy, parsed.preset, parsed.set)  # the overrides exist
    resumed = tyro.cli(train_cli.Args, args=demo.train_command(args, paths, policy, True)[4:])
    assert resumed.resume is True


def test_recipe_learning_rates_are_the_makefiles():
    assert demo.RECIPES["dp3"].lr == 3e-4 and demo.RECIPES["equibot"].lr == 1e-3


def test_store_keys_follow_what_the_policies_observe(tmp_path):
    keys = demo._store_keys(demo.Args(out=tmp_path, policies="dp3,equibot"))
    assert keys == {"wrist_rgb": False, "point_rgb": False}
    keys = demo._store_keys(demo.Args(out=tmp_path, policies="dp3,e3flow"))
    assert keys == {"wrist_rgb": True, "point_rgb": False}


# ---------------------------------------------------------------------- up-to-date checks
def _fake_train(run: Path, step: int, export: bool = True) -> None:
    """What the trainer leaves: a checkpoint at ``step``, then (unless killed) the export."""
    ckpt = run / "checkpoints" / f"step_{step:08d}"
    ckpt.mkdir(parents=True, exist_ok=True)
    (ckpt / "state.json").write_text("{}")
    if export:
        (run / "policy").mkdir(parents=True, exist_ok=True)
        (run / "policy" / "config.json").write_text("{}")
        (run / "policy" / "model.safetensors").write_bytes(b"w" * step)


def test_training_done_needs_the_steps_and_an_export_after_the_checkpoint(tmp_path):
    run = tmp_path / "run"
    assert not demo.training_done(run, 10) and demo.trained_steps(run) == 0
    _fake_train(run, 6)
    assert not demo.training_done(run, 10) and demo.trained_steps(run) == 6
    _fake_train(run, 10, export=False)  # killed between the last checkpoint and the export
    assert not demo.training_done(run, 10) and demo.trained_steps(run) == 10
    _fake_train(run, 10)
    assert demo.training_done(run, 10)
    assert demo.training_done(run, 8)  # more steps than asked
    assert not demo.training_done(run, 12)  # more asked: resume


def test_a_stamp_matches_only_the_same_request(tmp_path):
    stamp = tmp_path / ".stamps" / "eval_x.json"
    request = {"episodes": 20, "policy": "5:123"}
    assert not demo.stamp_matches(stamp, request)
    demo.write_stamp(stamp, request)
    assert demo.stamp_matches(stamp, request)
    assert not demo.stamp_matches(stamp, {**request, "policy": "5:124"})
    stamp.write_text('{"episodes": 2')  # damaged
    assert not demo.stamp_matches(stamp, request)


def test_force_removes_only_the_demos_own_outputs(tmp_path):
    paths = demo._Paths(tmp_path)
    for p in (paths.demos, paths.run("dp3"), paths.eval("dp3"), paths.run("equibot")):
        p.mkdir(parents=True)
    for f in (paths.gif("dp3", "se3"), paths.stamp("eval", "dp3"), paths.table):
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text("x")
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "other_run").mkdir()
    demo.remove_outputs(paths, ("dp3",), "se3")
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        ".stamps",
        "equibot",  # not selected: kept
        "eval",
        "notes.txt",
        "other_run",
    ]
    assert list(paths.stamp("eval", "dp3").parent.iterdir()) == []


# ---------------------------------------------------------------------------------- table
def _results(rates: dict[str, tuple[int, int]], partial: bool = False) -> dict:
    return {
        "partial": partial,
        "settings": {s: {"successes": k, "episodes": n} for s, (k, n) in rates.items()},
    }


def test_side_by_side_table():
    rows = [
        ("dp3", 3000, _results({"canonical": (13, 20), "se3": (0, 20)})),
        ("equibot", 1500, _results({"canonical": (10, 20), "se3": (11, 20)})),
    ]
    assert demo.side_by_side_table(rows, ("canonical", "se3")) == (
        "| policy | steps | canonical | se3 |\n"
        "|---|---:|---:|---:|\n"
        "| dp3 | 3,000 | 13/20 (65%) | 0/20 (0%) |\n"
        "| equibot | 1,500 | 10/20 (50%) | 11/20 (55%) |\n"
    )


def test_table_marks_missing_and_partial_results():
    rows = [
        ("dp3", 0, None),  # not evaluated
        ("equibot", 40, _results({"canonical": (1, 3), "se3": (0, 0)}, partial=True)),
    ]
    assert demo.side_by_side_table(rows, ("canonical", "se3", "sim3")).splitlines()[2:] == [
        "| dp3 | 0 | – | – | – |",
        "| equibot (partial) | 40 | 1/3 (33%) | – | – |",
    ]


# -------------------------------------------------------------- the pipeline, step skipping
class _Stand:
    """Stand-ins for the slow steps, recording what each was asked to do."""

    def __init__(self, monkeypatch):
        self.trained: list[tuple[str, bool, int]] = []  # (policy, --resume, start step)
        self.evaluated: list[tuple[str, int]] = []
        self.gifs: list[str] = []
        self.gif_seeds: list[int] = []
        self.collects = 0
        monkeypatch.setattr(demo, "_collect", self.collect)
        monkeypatch.setattr(demo, "run_jobs", self.run_jobs)
        monkeypatch.setattr("equimanip.eval.evaluate", self.evaluate)
        monkeypatch.setattr(demo, "record_gif", self.record_gif)

    def collect(self, args, paths):
        self.collects += 1
        paths.demos.mkdir(parents=True, exist_ok=True)

    def run_jobs(self, jobs, *, slots, say, tail_s):
        assert tail_s > 0
        for job in jobs:
            assert job.env["OMP_NUM_THREADS"] == "1"
            self.trained.append((job.name, "--resume" in job.cmd, job.start_step))
            _fake_train(job.run, job.steps)

    def evaluate(self, run, task, *, settings, episodes, workers, out_dir, max_steps, progress):
        name = Path(run).name
        self.evaluated.append((name, episodes))
        res = {"partial": False, "seconds": 1.0, "settings": {}}
        for s in settings:
            # dp3 solves every canonical seed and no moved one; EquiBot every seed but the first
            wins = [s == "canonical" if name == "dp3" else i > 0 for i in range(episodes)]
            eps = [{"seed": 10_000 + i, "success": w} for i, w in enumerate(wins)]
            res["settings"][s] = {"successes": sum(wins), "episodes": episodes, "results": eps}
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "results.json").write_text(json.dumps(res))
        return res

    def record_gif(self, run, task, setting, seed, out, *, max_steps, label):
        self.gifs.append(Path(run).name)
        self.gif_seeds.append(seed)
        out.write_bytes(b"GIF89a")
        return True


def test_pipeline_skips_what_is_up_to_date_and_redoes_what_changed(tmp_path, monkeypatch, capsys):
    stand = _Stand(monkeypatch)
    out = tmp_path / "demo"
    base = dict(out=out, dp3_steps=30, equibot_steps=20, **SMALL)

    assert demo.main(demo.Args(**base)) == 0
    assert stand.trained == [("dp3", False, 0), ("equibot", False, 0)]
    assert stand.evaluated == [("dp3", 2), ("equibot", 2)]
    assert stand.gifs == ["dp3", "equibot"]
    table = (out / "results.md").read_text()
    assert "| dp3 | 30 | 2/2 (100%) | 0/2 (0%) |" in table
    assert "| equibot | 20 | 1/2 (50%) | 1/2 (50%) |" in table
    assert "[dp3](dp3_se3.gif)" in table and "| equibot |" in capsys.readouterr().out
    # both GIFs show the se3 scene EquiBot solved (dp3 solved none there)
    assert stand.gif_seeds == [10_001, 10_001]
    assert "seed 10001, the first that 1 of the 2 policies solved" in table

    # the same demo again: every step is up to date
    stand.__init__(monkeypatch)
    assert demo.main(demo.Args(**base)) == 0
    assert (stand.trained, stand.evaluated, stand.gifs) == ([], [], [])
    err = capsys.readouterr().err
    assert "plan: nothing left to do" in err
    assert err.count("skipped") == 6  # 2 trainings, 2 evaluations, 2 GIFs

    # more dp3 steps: dp3 resumes from its 30 steps; its evaluation and GIF are redone
    stand.__init__(monkeypatch)
    assert demo.main(demo.Args(**{**base, "dp3_steps": 50})) == 0
    assert stand.trained == [("dp3", True, 30)]
    assert stand.evaluated == [("dp3", 2)] and stand.gifs == ["dp3"]
    assert "| dp3 | 50 |" in (out / "results.md").read_text()

    # more episodes: both evaluations are redone, nothing else
    stand.__init__(monkeypatch)
    assert demo.main(demo.Args(**{**base, "dp3_steps": 50, "episodes": 3})) == 0
    assert stand.trained == [] and stand.gifs == []
    assert stand.evaluated == [("dp3", 3), ("equibot", 3)]

    # a GIF that went missing is recorded again, alone
    (out / "equibot_se3.gif").unlink()
    stand.__init__(monkeypatch)
    assert demo.main(demo.Args(**{**base, "dp3_steps": 50, "episodes": 3})) == 0
    assert (stand.trained, stand.evaluated, stand.gifs) == ([], [], ["equibot"])

    # --force: everything from scratch, fresh runs (no --resume)
    (out / "mine.txt").write_text("kept")
    stand.__init__(monkeypatch)
    assert demo.main(demo.Args(**base, force=True)) == 0
    assert stand.trained == [("dp3", False, 0), ("equibot", False, 0)]
    assert len(stand.evaluated) == 2 and len(stand.gifs) == 2
    assert (out / "mine.txt").read_text() == "kept"


def test_the_plan_is_printed_before_anything_runs(tmp_path, monkeypatch, capsys):
    _Stand(monkeypatch)
    demo.main(demo.Args(out=tmp_path / "d", **SMALL))
    first = capsys.readouterr().err.splitlines()[0]
    assert first.startswith("[demo] plan: collect 10 demonstrations")
    assert "dp3 to 3,000 steps (~11.1 min at ~4.5 steps/s)" in first
    assert "equibot to 1,700 steps (~10.9 min at ~2.6 steps/s)" in first
    assert "2 at a time (~11.1 min)" in first and "in all on an idle 2-core machine" in first


def test_the_speeds_follow_the_batch():
    # the speeds are at batch 16; batch 32 costs 2 ** 0.7 = 1.62x per step
    assert demo.Args().steps_per_s("equibot") == pytest.approx(2.6)
    assert demo.Args(batch_size=32).steps_per_s("equibot") == pytest.approx(2.6 / 2**0.7)


def _episodes(wins):
    return {"se3": {"results": [{"seed": 10 + i, "success": w} for i, w in enumerate(wins)]}}


def test_gif_seed_is_the_first_the_most_policies_solved():
    results = {
        "dp3": {"settings": _episodes([False, True, False, True])},
        "equibot": {"settings": _episodes([False, False, True, True])},
        "e3flow": None,  # not evaluated: counts for nothing
    }
    assert demo.choose_gif_seed(results, "se3", 99) == (13, 2)
    results["dp3"] = {"settings": _episodes([False, False, False, False])}
    assert demo.choose_gif_seed(results, "se3", 99) == (12, 1)
    # none solved, another setting, no per-episode results: the fallback
    results["equibot"] = {"settings": _episodes([False] * 4)}
    assert demo.choose_gif_seed(results, "se3", 99) == (99, 0)
    assert demo.choose_gif_seed(results, "sim3", 99) == (99, 0)
    assert demo.choose_gif_seed({"dp3": {"settings": {"se3": {}}}}, "se3", 7) == (7, 0)


def test_gif_seed_argument(tmp_path, monkeypatch):
    stand = _Stand(monkeypatch)
    args = demo.Args(out=tmp_path / "d", dp3_steps=4, equibot_steps=4, gif_seed=12_345, **SMALL)
    assert demo.main(args) == 0
    assert stand.gif_seeds == [12_345, 12_345]
    assert "seed 12345, chosen by --gif-seed" in (tmp_path / "d" / "results.md").read_text()


def test_a_failed_evaluation_leaves_no_stamp_and_is_redone(tmp_path, monkeypatch):
    stand = _Stand(monkeypatch)
    from equimanip.eval import EvaluationError

    def broken(run, task, **kw):
        raise EvaluationError("worker died", episode={}, results={})

    monkeypatch.setattr("equimanip.eval.evaluate", broken)
    args = demo.Args(out=tmp_path / "d", dp3_steps=4, equibot_steps=4, **SMALL)
    with pytest.raises(EvaluationError):
        demo.main(args)
    assert not (tmp_path / "d" / ".stamps" / "eval_dp3.json").exists()
    monkeypatch.setattr("equimanip.eval.evaluate", stand.evaluate)
    stand.trained.clear()
    assert demo.main(args) == 0
    assert stand.trained == [] and [e[0] for e in stand.evaluated] == ["dp3", "equibot"]


# ------------------------------------------------------------------- the GIF of a real policy
@pytest.fixture
def tiny_run(tmp_path):
    """A run directory holding an untrained tiny dp3 whose normalizer saw a synthetic store."""
    from equimanip.data import make_synthetic_store
    from equimanip.policies import make_policy, save_policy

    store = make_synthetic_store(None, n_episodes=2, episode_len=20, n_points=32)
    policy = make_policy(train_cli.build_policy_config("dp3", "tiny"))
    policy.fit_normalizer(policy.make_dataset(store))
    run = tmp_path / "run"
    save_policy(policy, run / "policy")
    info = {"task": "pick_place", "n_points": 32, "table_points": False}
    (run / "data.json").write_text(json.dumps(info))
    return run


def test_record_gif_of_a_policy_episode(tiny_run, tmp_path):
    from PIL import Image

    out = tmp_path / "g" / "dp3_se3.gif"
    ok = demo.record_gif(tiny_run, "pick_place", "se3", 10_000, out, max_steps=2, label="dp3")
    assert ok is False  # an untrained policy does not put the block in the bin in 2 steps
    assert Image.open(out).n_frames == 3  # reset + 2 control steps
    assert sorted(p.name for p in out.parent.iterdir()) == ["dp3_se3.gif"]  # no temp file


def test_a_failed_gif_keeps_the_previous_one(tmp_path):
    out = tmp_path / "dp3_se3.gif"
    out.write_bytes(b"old")
    with pytest.raises(ValueError, match="neither a run directory"):
        demo.record_gif(tmp_path / "no_run", "pick_place", "se3", 10_000, out, max_steps=2)
    assert out.read_bytes() == b"old"
