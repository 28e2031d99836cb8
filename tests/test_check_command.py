"""`equimanip check`: both error metrics per row, far-from-origin rows, one row per policy."""

import json

import torch

from equimanip.cli import main
from equimanip.commands.check import Args, policy_rows


def test_far_from_origin_rows_pass(capsys):
    assert main(["check", "--json", "--elements", "2", "--only", "SHMaxPool"]) == 0
    rows = {r["layer"]: r for r in json.loads(capsys.readouterr().out)}
    assert set(rows) == {"nn.SHMaxPool", "nn.SHMaxPool @1e3 m"}
    assert all(r["ok"] and r["max32"] < 1e-5 for r in rows.values())


def test_policy_row_end_to_end_far_from_origin():
    rows = policy_rows(Args(elements=2, only="equibot"))
    assert [r["layer"] for r in rows] == ["policy equibot (tiny, g·obs -> g·action)"]
    (row,) = rows
    assert row["ok"], row
    assert row["err64"] < 1e-9 and row["max32"] < 1e-5 and "mm" in row["note"]


def test_policy_row_fails_for_a_policy_that_ignores_the_motion(monkeypatch):
    from equimanip.policies.equibot import model

    real = model.EquiBotPolicy.predict_action

    def frozen(self, obs, generator=None):  # world-frame output that ignores g: not equivariant
        return torch.zeros_like(real(self, obs, generator)) + 0.5

    monkeypatch.setattr(model.EquiBotPolicy, "predict_action", frozen)
    (row,) = policy_rows(Args(elements=2, only="equibot"))
    assert not row["ok"]
