"""The server benchmark runs end to end and its rows measure what they say."""

import pytest

from equimanip.serve.bench import Args, bench, markdown


def test_bench_rows(tiny_run):
    res = bench(tiny_run, clients=3, seconds=0.3, threads=1, in_process=True)
    rows = res["rows"]
    assert [(r["mode"], r["clients"]) for r in rows] == [
        ("local (in process)", 1), ("remote (loopback)", 1), ("remote (loopback)", 3)
    ]  # fmt: skip
    for r in rows:
        assert r["requests"] >= 1 and 0 < r["p50_ms"] <= r["p99_ms"]
        assert r["throughput_per_s"] > 0
    assert res["policy"] == "dp" and res["torch_threads"] == 1 and res["n_points"] is None
    table = markdown(res)
    assert table.count("| remote (loopback) |") == 2 and "cores, load average" in table


@pytest.mark.parametrize(
    "kw, msg",
    [(dict(clients=0), "clients=0"), (dict(seconds=0.0), "seconds=0.0"),
     (dict(preset="huge"), "preset='huge'"), (dict(threads=0), "threads=0")],
)  # fmt: skip
def test_bench_arguments_are_checked(kw, msg):
    with pytest.raises(ValueError, match=msg):
        Args(**kw)
