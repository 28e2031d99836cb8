"""An evaluator that cannot hang: a worker that dies, hangs or raises stops the evaluation at
once, naming the episode; what finished is kept, written as a partial report."""

import functools
import json
import subprocess
import sys
from pathlib import Path

import pytest
from _eval_fakes import FailingLineEnv, LineEnv, ScriptedPolicy

from equimanip.eval import EvaluationError, evaluate, markdown_table

_SCRIPT = Path(__file__).parent / "_run_failing_eval.py"
_GUARD_S = 120  # far above the ~15 s a correct run takes on 2 loaded cores; the bug: forever


@pytest.fixture(scope="module")
def guarded_runs(tmp_path_factory) -> tuple[Path, dict[str, dict]]:
    """One fresh process (it pays torch's import once) evaluating with a worker SIGKILLed
    mid-episode (workers=2), a worker stuck in an episode (workers=1, 1.5 s limit) and a worker
    whose start-up fails (Pool replaced such a worker forever)."""
    root = tmp_path_factory.mktemp("failing_eval")
    try:
        out = subprocess.run(
            [sys.executable, str(_SCRIPT), str(root), "kill:2", "hang:1:1.5", "startup:1:60"],
            capture_output=True,
            text=True,
            timeout=_GUARD_S,
        )
    except subprocess.TimeoutExpired as err:
        pytest.fail(f"evaluate did not return within {_GUARD_S} s: it hangs\n{err.stdout}")
    assert out.returncode == 0, out.stderr
    docs = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    return root, {d["how"]: d for d in docs}


def _check_partial(doc: dict, out: Path) -> None:
    """The failed episode is named; every finished episode is kept, right, and written."""
    assert doc["episode"]["setting"] == "se3" and doc["episode"]["seed"] == 10_001
    res = doc["results"]
    assert res["partial"] is True and res["failure"] == doc["episode"]
    finished = {(s, e["seed"]) for s, r in res["settings"].items() for e in r["results"]}
    assert ("se3", 10_001) not in finished and len(finished) < 8
    for r in res["settings"].values():
        # LineEnv: even seeds succeed, odd seeds fail
        assert all(e["success"] == (e["seed"] % 2 == 0) for e in r["results"])
        assert r["episodes"] == len(r["results"])
    saved = json.loads((out / "results.partial.json").read_text())
    assert saved["partial"] is True and saved["settings"] == res["settings"]
    table = (out / "results.partial.md").read_text()
    assert "PARTIAL" in table and "seed 10001" in table
    assert not (out / "results.json").exists()  # not mistaken for a finished evaluation


def test_killed_worker_fails_fast_naming_the_episode(guarded_runs):
    """A worker SIGKILLed mid-episode (a segfault, the OOM killer) hung Pool.imap forever."""
    root, docs = guarded_runs
    doc = docs["kill"]
    assert doc["error"] is not None, doc
    assert "task='line', setting='se3', seed=10001" in doc["error"]
    assert "SIGKILL" in doc["error"] and "results.partial.json" in doc["error"]
    _check_partial(doc, root / "kill")


def test_stuck_worker_is_killed_after_episode_timeout(guarded_runs):
    """episode_timeout with workers=1 runs the episodes in a worker process it can kill."""
    root, docs = guarded_runs
    doc = docs["hang"]
    assert doc["error"] is not None, doc
    assert "more than 1.5 s on one job" in doc["error"] and "seed=10001" in doc["error"]
    _check_partial(doc, root / "hang")
    # one worker runs the jobs in order: everything before the stuck episode finished
    assert doc["results"]["settings"]["canonical"]["episodes"] == 4
    assert [e["seed"] for e in doc["results"]["settings"]["se3"]["results"]] == [10_000]


def test_worker_start_up_failure_fails_fast(guarded_runs):
    root, docs = guarded_runs
    doc = docs["startup"]
    assert doc["error"] is not None, doc
    assert "while a worker was starting up (task='line')" in doc["error"]
    assert "0 of 8 episodes finished" in doc["error"]
    res = json.loads((root / "startup" / "results.partial.json").read_text())
    assert res["partial"] and res["failure"]["seed"] is None
    assert all(r["episodes"] == 0 and r["success_rate"] is None for r in res["settings"].values())
    assert "stopped at start-up" in (root / "startup" / "results.partial.md").read_text()


def test_exception_in_worker_names_episode_and_keeps_remote_traceback(tmp_path):
    make_env = functools.partial(FailingLineEnv, fail_at=("se3", 10_001), how="raise")
    msg = "setting='se3', seed=10001: worker process [0-9]+ raised RuntimeError: simulated failure"
    with pytest.raises(EvaluationError, match=msg) as info:
        evaluate(
            ScriptedPolicy(), "line", settings=("canonical", "se3"), episodes=4, workers=2,
            make_env=make_env, out_dir=tmp_path, progress=False,
        )  # fmt: skip
    assert "simulated failure in se3 seed 10001" in str(info.value.__cause__)  # worker's traceback
    _check_partial({"episode": info.value.episode, "results": info.value.results}, tmp_path)


def test_exception_in_process_keeps_finished_episodes_and_earlier_results(tmp_path):
    """workers=1: an episode that raises stops the run the same way; a complete results.json
    from an earlier evaluation into the same directory is not replaced by a partial one."""
    kw = dict(settings=("canonical", "se3"), episodes=4, out_dir=tmp_path, progress=False)
    evaluate(ScriptedPolicy(), "line", make_env=LineEnv, **kw)
    before = (tmp_path / "results.json").read_text()
    make_env = functools.partial(FailingLineEnv, fail_at=("se3", 10_001), how="raise")
    with pytest.raises(EvaluationError, match="seed=10001: RuntimeError: simulated") as info:
        evaluate(ScriptedPolicy(), "line", make_env=make_env, **kw)
    assert isinstance(info.value.__cause__, RuntimeError)
    res = info.value.results
    # in order: all of canonical, then se3's first episode, then the failure
    assert [e["seed"] for e in res["settings"]["canonical"]["results"]] == list(
        range(10_000, 10_004)
    )
    assert [e["seed"] for e in res["settings"]["se3"]["results"]] == [10_000]
    assert res["settings"]["se3"]["successes"] == 1
    assert (tmp_path / "results.json").read_text() == before
    assert json.loads((tmp_path / "results.partial.json").read_text())["partial"] is True
    assert (tmp_path / "success_rate.partial.png").read_bytes()[:4] == b"\x89PNG"
    # a later complete run supersedes the partial files
    evaluate(ScriptedPolicy(), "line", make_env=LineEnv, **kw)
    assert not (tmp_path / "results.partial.json").exists()


def test_partial_table_with_an_empty_setting():
    res = {
        "policy": "p", "task": "line", "seed_offset": 10_000, "partial": True,
        "failure": {"task": "line", "setting": "se3", "seed": 10_000, "reason": "killed"},
        "settings": {
            "canonical": {"episodes": 1, "successes": 1, "success_rate": 1.0, "ci_low": 0.2065,
                          "ci_high": 1.0, "mean_steps": 5.0, "results": []},
            "se3": {"episodes": 0, "successes": 0, "success_rate": None, "ci_low": None,
                    "ci_high": None, "mean_steps": None, "results": []},
        },
    }  # fmt: skip
    table = markdown_table(res)
    assert "| se3 | – (0/0) | – | 0 | – |" in table
    assert "| canonical | 100% (1/1) | 21–100% | 1 | 5.0 |" in table
    assert "**PARTIAL**: the evaluation stopped at setting 'se3', seed 10000: killed" in table


def test_eval_command_prints_partial_table_and_exits_2(tmp_path, monkeypatch, capsys):
    """Through `equimanip eval`: the partial table on stdout, one error line naming the episode
    on stderr, exit code 2 (the run is faked: a scripted policy on FailingLineEnv)."""
    from equimanip.cli import main
    from equimanip.commands import eval as eval_cli

    def fake_evaluate(run, task, **kw):
        kw.update(make_env=functools.partial(FailingLineEnv, fail_at=("se3", 10_001), how="raise"))
        return evaluate(ScriptedPolicy(), task, **kw)

    monkeypatch.setattr(eval_cli, "evaluate", fake_evaluate)
    monkeypatch.setattr(eval_cli, "read_run_info", lambda run: {})
    monkeypatch.delenv("EQUIMANIP_DEBUG", raising=False)
    argv = ["eval", "--run", str(tmp_path), "--task", "line", "--settings", "canonical,se3"]
    assert main([*argv, "--episodes", "2", "--out", str(tmp_path / "ev"), "--no-progress"]) == 2
    captured = capsys.readouterr()
    assert "| canonical | 50% (1/2) |" in captured.out and "**PARTIAL**" in captured.out
    assert captured.err.startswith(
        "equimanip eval: error: evaluation stopped at episode task='line', setting='se3', "
        "seed=10001: RuntimeError: simulated failure in se3 seed 10001. 3 of 4 episodes finished"
    )
    assert (tmp_path / "ev" / "results.partial.json").is_file()
