"""Smoke test of `equimanip bench ops --quick --json` (tiny sizes; no timing assertions)."""

import json

import pytest
import torch

from equimanip.bench.ops import format_table
from equimanip.commands.bench_ops import Args, main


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
    # the FLOP count assumed, the matmul ceiling measured in the same run, the % of it
    assert "so2_conv fwd+bwd (mmax 2)" in names and "matmul 1024x1024" in names
    ceil = res["ceiling"]
    assert ceil["gflops"] > 0 and ceil["threads"] == 1
    ms = {r["name"]: r["ms"] for r in res["rows"]}
    torch.testing.assert_close(ceil["gflops"], 2 * 1024**3 / (ms["matmul 1024x1024"] * 1e6))
    assert set(res["flops"]) == {
        "so2_conv (mmax 2)",
        "so2_conv (mmax 3)",
        "so2_conv fwd+bwd (mmax 2)",
    }
    for name, f in res["flops"].items():
        assert f["total"] == f["radial"] + f["mix"] + f["rotation"] > 0
        torch.testing.assert_close(f["gflops"], f["total"] / (ms[name] * 1e6))
        torch.testing.assert_close(f["pct_of_ceiling"], 100 * f["gflops"] / ceil["gflops"])
    assert (
        res["flops"]["so2_conv fwd+bwd (mmax 2)"]["total"]
        > res["flops"]["so2_conv (mmax 2)"]["total"]
    )
    assert "GFLOP/s" in table and "% of ceiling" in table and "MFLOP assumed" in table


def test_so2_conv_flops_by_hand():
    """The FLOP count of a small convolution, written out (2 per multiply-add)."""
    from equimanip.bench.ops import so2_conv_flops
    from equimanip.nn import SO2Convolution

    conv = SO2Convolution(2, 1, 4, 3, 5, extra_m0_out=2)  # K rows: m=0 l=0..2, +-1 l=1..2
    radial = 5 * 64 + 64 * 64 + 64 * 4 * (3 + 2)
    mix = (3 * 4) * (3 * 3 + 2) + (2 * 2 * 4) * (2 * 2 * 3)
    d_nonzeros = (1 + 3 + 5) + 2 * (3 + 5)  # kept rows of the block-diagonal D
    rot = d_nonzeros * (4 + 3)
    f = so2_conv_flops(conv, 10)
    assert f == {"radial": 20 * radial, "mix": 20 * mix, "rotation": 20 * rot,
                 "total": 20 * (radial + mix + rot)}  # fmt: skip
    b = so2_conv_flops(conv, 10, backward=True)
    assert b["radial"] == 20 * (radial + 5 * 64 + 2 * (64 * 64 + 64 * 20))
    assert b["mix"] == 3 * f["mix"] and b["rotation"] == 2 * f["rotation"]


def test_bench_args_validated():
    with pytest.raises(ValueError, match="mmax=4"):
        Args(mmax=4)
    with pytest.raises(ValueError, match="repeats=0"):
        Args(repeats=0)
