"""The server benchmark runs end to end and its rows measure what they say."""

import pytest

from equimanip.commands.serve_bench import Args
from equimanip.serve.bench import bench, markdown


def test_bench_rows(tiny_run):
    res = bench(tiny_run, clients=3, seconds=0.3, threads=1, in_process=True)
    rows = res["rows"]
    assert [(r["mode"], r["clients"]) for r in rows] == [
        ("local (in process)", 1), ("remote (loopback)", 1), ("remote (loopback)", 3),
        ("remote, batched", 3),
    ]  # fmt: skip
    for r in rows:
        assert r["requests"] >= 1 and 0 < r["p50_ms"] <= r["p99_ms"]
        assert r["throughput_per_s"] > 0
    assert [r["mean_batch"] for r in rows[:3]] == [1.0, 1.0, 1.0]  # one inference at a time
    assert 1.0 <= rows[3]["mean_batch"] <= 3.0
    assert res["batched_speedup"] == rows[3]["throughput_per_s"] / rows[2]["throughput_per_s"]
    assert res["policy"] == "dp" and res["torch_threads"] == 1 and res["n_points"] is None
    table = markdown(res)
    assert table.count("| remote (loopback) |") == 2 and "cores, load average" in table
    assert "| remote, batched | 3 |" in table and "batched / unbatched throughput" in table
    alone = bench(tiny_run, clients=2, seconds=0.1, threads=1, max_batch=1, in_process=True)
    assert alone["rows"][-1]["mode"] == "remote (loopback)" and alone["batched_speedup"] is None


@pytest.mark.parametrize(
    "kw, msg",
    [(dict(clients=0), "clients=0"), (dict(seconds=0.0), "seconds=0.0"),
     (dict(preset="huge"), "preset='huge'"), (dict(threads=0), "threads=0"),
     (dict(max_batch=0), "max_batch=0"), (dict(batch_window_ms=-1.0), "batch_window_ms=-1.0")],
)  # fmt: skip
def test_bench_arguments_are_checked(kw, msg):
    with pytest.raises(ValueError, match=msg):
        Args(**kw)
