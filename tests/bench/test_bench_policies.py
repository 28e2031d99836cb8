import json

from equimanip.commands.bench_policies import Args, main
from equimanip.policies import config_class


def test_latency_table_prints_each_selected_row(capsys):
    assert main(Args(only="cpu (DDIM", repeats=1, n_points=64)) == 0
    out = capsys.readouterr().out
    assert "dp3 cpu (DDIM 10)" in out and "equibot cpu (DDIM 8)" in out
    assert "DDPM" not in out and "1.00x" in out


def test_a_policy_gets_the_points_it_samples(capsys):
    """--n-points below what a preset samples (EquAct cpu: its n_points) is raised for that row
    instead of failing it; the row says how many it ran on."""
    need = config_class("equact").cpu().n_points
    assert main(Args(only="equact cpu", repeats=1, n_points=16, json=True)) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["points"] for r in rows] == [need] and rows[0]["ms_per_chunk"] > 0
