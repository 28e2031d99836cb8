import itertools

import pytest
import torch

from equimanip.train import ResumableSampler, load_checkpoint, save_checkpoint
from equimanip.train._checkpoint import optimizer_from_flat, optimizer_to_flat


def _take(sampler, k):
    return list(itertools.islice(iter(sampler), k))


def test_sampler_resumes_at_any_batch_and_splits_ranks():
    full = _take(ResumableSampler(10, batch_size=3, seed=5), 3 * 7)  # 3 batches/epoch, 7 batches
    for start in range(7):
        resumed = _take(ResumableSampler(10, batch_size=3, seed=5, start_batch=start), 3)
        assert resumed == full[3 * start : 3 * start + 3]
    epoch0 = full[:9]
    assert len(set(epoch0)) == 9  # a permutation, truncated to whole batches
    assert full[9:18] != epoch0  # the next epoch is reshuffled
    r0 = _take(ResumableSampler(12, batch_size=3, seed=1, rank=0, world_size=2), 6)
    r1 = _take(ResumableSampler(12, batch_size=3, seed=1, rank=1, world_size=2), 6)
    assert sorted(r0 + r1) == list(range(12))  # the ranks split each epoch


def test_sampler_batch_too_large():
    with pytest.raises(ValueError, match="batch_size=8"):
        ResumableSampler(5, batch_size=4, seed=0, world_size=2)


def test_optimizer_state_round_trip_is_exact():
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.9, 0.95))
    for _ in range(3):
        model(torch.randn(4, 3)).pow(2).sum().backward()
        opt.step()
    sd = opt.state_dict()
    tensors, meta = optimizer_to_flat(sd)
    back = optimizer_from_flat(tensors, meta)
    assert back["param_groups"] == sd["param_groups"]
    for i, st in sd["state"].items():
        for k, v in st.items():
            torch.testing.assert_close(back["state"][i][k], v, rtol=0, atol=0)


def test_save_load_checkpoint_keeps_newest(tmp_path):
    w = {"a": torch.arange(4.0), "b": torch.ones(2, 2).t()}  # non-contiguous view is fine
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.1).state_dict()
    for step in (1, 2, 3):
        save_checkpoint(
            tmp_path,
            step,
            model=w,
            ema=None,
            optimizer=opt,
            rng={"torch/0": torch.get_rng_state()},
            state={"x": step},
            keep=2,
        )
    ck = load_checkpoint(tmp_path)
    assert ck["step"] == 3 and ck["state"]["x"] == 3 and ck["ema"] is None
    torch.testing.assert_close(ck["model"]["b"], w["b"])
    names = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert names == ["latest", "step_00000002", "step_00000003"]
    with pytest.raises(FileNotFoundError, match="no complete checkpoint"):
        load_checkpoint(tmp_path / "nothing")
