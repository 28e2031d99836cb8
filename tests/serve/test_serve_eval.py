"""`eval --remote`: the evaluator's episodes through the server give what local evaluation gives,
seed for seed: the same successes, steps and actions (the network path, end to end)."""

import functools
import json

import numpy as np
import pytest
from _serve_fakes import RecordingEnv, RecordingLineEnv, make_tiny_cloud_run

from equimanip.commands import eval as eval_cli
from equimanip.eval import evaluate
from equimanip.serve import PolicyServer, RemotePolicy, serve_in_thread


def _episodes(res: dict) -> dict:
    return {
        s: [(e["seed"], e["success"], e["steps"]) for e in r["results"]]
        for s, r in res["settings"].items()
    }


def _run_logged(log: list, fn):
    log.clear()
    res = fn()
    return res, [(s, seed, a) for s, seed, a in log]


def _same_actions(a: list, b: list) -> None:
    assert [(s, seed) for s, seed, _ in a] == [(s, seed) for s, seed, _ in b]
    np.testing.assert_array_equal(np.stack([x for *_, x in a]), np.stack([x for *_, x in b]))


def test_remote_evaluation_matches_local_seed_for_seed(served, tiny_run):
    server, url = served
    kw = dict(settings=("canonical", "se3"), episodes=6, make_env=RecordingLineEnv,
              progress=False)  # fmt: skip
    log = RecordingLineEnv.LOG
    local, local_actions = _run_logged(log, lambda: evaluate(tiny_run, "line", **kw))
    with RemotePolicy(url) as remote:
        assert remote.config.name == "dp" and remote.info == {"task": "line"}
        res, remote_actions = _run_logged(log, lambda: evaluate(remote, **kw))  # its run's task
    assert _episodes(res) == _episodes(local)
    _same_actions(remote_actions, local_actions)
    outcomes = {e[1] for eps in _episodes(local).values() for e in eps}
    assert outcomes == {True, False}, "the comparison needs both successes and failures"
    assert (res["policy"], res["run"], res["task"], res["trained_task"]) == ("dp", url, "line",
                                                                           "line")  # fmt: skip
    # two spawned workers, each on its own connection: the same episodes again
    before = server.connections_total
    two = evaluate(RemotePolicy(url), workers=2, **{**kw, "make_env": RecordingLineEnv})
    assert _episodes(two) == _episodes(local)
    # this process, plus one connection per worker that ran an episode: a worker still starting
    # (spawn imports torch, ~4 s) may find every fast LineEnv episode taken by the other
    assert server.connections_total - before >= 2


def test_remote_evaluation_on_the_benchmark_matches_local(tmp_path):
    """A point-cloud policy on the real pick_place task, canonical and se3: the same actions
    through the server as in process."""
    run = make_tiny_cloud_run(tmp_path / "run", n_points=32)
    env = functools.partial(RecordingEnv, obs_mode="pc", n_points=32)
    kw = dict(settings=("canonical", "se3"), episodes=1, max_steps=4, make_env=env,
              progress=False)  # fmt: skip
    log = RecordingEnv.LOG
    local, local_actions = _run_logged(log, lambda: evaluate(run, "pick_place", **kw))
    with serve_in_thread(PolicyServer.from_run(run)) as url, RemotePolicy(url) as remote:
        res, remote_actions = _run_logged(log, lambda: evaluate(remote, **kw))
    assert _episodes(res) == _episodes(local)
    assert len(local_actions) == 8
    _same_actions(remote_actions, local_actions)


def test_eval_command_remote(tmp_path, capsys):
    """`equimanip eval --remote` on the benchmark writes the report the local run writes."""
    run = make_tiny_cloud_run(tmp_path / "run", n_points=32)
    small = dict(settings="canonical", episodes=2, max_steps=3, n_points=32, progress=False)
    assert eval_cli.main(eval_cli.Args(run=run, out=tmp_path / "local", **small)) == 0
    with serve_in_thread(PolicyServer.from_run(run)) as url:
        assert eval_cli.main(eval_cli.Args(remote=url, out=tmp_path / "remote", **small)) == 0
    local = json.loads((tmp_path / "local" / "results.json").read_text())
    remote = json.loads((tmp_path / "remote" / "results.json").read_text())
    assert _episodes(remote) == _episodes(local)
    assert (remote["run"], remote["task"], remote["policy"]) == (url, "pick_place", "dp3")
    assert "| canonical |" in capsys.readouterr().out


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(), "give exactly one of --run DIR"),
        (dict(run="r", remote="ws://127.0.0.1:1"), "give exactly one of --run DIR"),
        (dict(remote="http://127.0.0.1:1", out="o"), "must be a URL ws://HOST:PORT"),
        (dict(remote="ws://127.0.0.1:1"), "--remote needs --out DIR"),
    ],
)
def test_eval_command_remote_arguments(kw, msg):
    with pytest.raises(ValueError, match=msg):
        eval_cli.Args(**kw)


def test_eval_command_remote_without_server(tmp_path):
    args = eval_cli.Args(remote="ws://127.0.0.1:9", out=tmp_path / "o", progress=False)
    with pytest.raises(ConnectionError, match="cannot connect to the policy server at ws://127"):
        eval_cli.main(args)
    assert not (tmp_path / "o").exists()
