from equimanip.bench.policies import Args, main


def test_latency_table_prints_each_selected_row(capsys):
    assert main(Args(only="cpu (DDIM", repeats=1, n_points=64)) == 0
    out = capsys.readouterr().out
    assert "dp3 cpu (DDIM 10)" in out and "equibot cpu (DDIM 8)" in out
    assert "DDPM" not in out and "1.00x" in out
