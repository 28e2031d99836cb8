"""Smoke test of `equimanip bench ops --quick --json` (tiny sizes; no timing assertions)."""

import json

import pytest
import torch

from equimanip.bench.ops import Args, format_table, main


def test_bench_ops_quick_json(capsys):
    threads = torch.get_num_threads()
    assert main(Args(quick=True, json=True, repeats=1, threads=1)) == 0
    assert torch.get_num_threads() == threads  # restored
    res = json.loads(capsys.readouterr().out)
    names = [r["name"] for r in res["rows"]]
    for want in (
        "so2_conv (mmax 2)",
        "e3nn_tp_unshared (+radial MLP)",
        "e3nn_tp_shared",
        "sh (equimanip)",
        "wigner_D (equimanip)",
        "knn",
        "fps",
    ):
        assert want in names
    assert all(r["ms"] > 0 for r in res["rows"])
    assert set(res["ratios"]) == {"e3nn_tp_unshared / so2_conv", "e3nn_tp_shared / so2_conv"}
    assert "CPU" in res["machine"]
    table = format_table(res)
    assert "median ms" in table and "ratio e3nn_tp_unshared / so2_conv" in table


def test_bench_args_validated():
    with pytest.raises(ValueError, match="mmax=4"):
        Args(mmax=4)
    with pytest.raises(ValueError, match="repeats=0"):
        Args(repeats=0)
