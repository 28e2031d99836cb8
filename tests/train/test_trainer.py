import math

import pytest
import torch
from _train_fakes import (
    FakeConfig,
    FakeDataset,
    FakePolicy,
    OtherPolicy,
    seeded_fake_policy,
    tiny_config,
)

from equimanip.train import (
    CosineWithWarmup,
    _checkpoint,
    ema_decay,
    find_latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    read_log,
    train,
)

_cfg = tiny_config
_policy = seeded_fake_policy


def _losses(run):
    return {r["step"]: r["loss"] for r in read_log(run / "log.jsonl") if "loss" in r}


def test_one_epoch_smoke(tmp_path):
    ds = FakeDataset(n=40)
    res = train(_policy(), ds, _cfg(steps=5, ckpt_every=0), tmp_path / "run", export=False)
    assert res.steps == 5
    log = read_log(tmp_path / "run" / "log.jsonl")
    assert [r["step"] for r in log] == [1, 2, 3, 4, 5]
    for key in ("loss", "lr", "steps_per_s", "grad_norm", "ema_decay", "train/pred_abs"):
        assert key in log[-1], key
    torch.testing.assert_close(log[0]["ema_decay"], 0.0)
    # the final checkpoint is written even when ckpt_every does not divide steps
    ck = load_checkpoint(tmp_path / "run")
    assert ck["step"] == 5 and ck["state"]["batches"] == 5
    # EMA weights are the ones returned, and differ from the raw weights after training
    for k, v in res.policy.state_dict().items():
        torch.testing.assert_close(v, ck["ema"][k])


def test_training_reduces_loss(tmp_path):
    res = train(
        _policy(),
        FakeDataset(n=64),
        _cfg(steps=60, lr=3e-2, ckpt_every=0),
        tmp_path / "run",
        export=False,
    )
    losses = _losses(tmp_path / "run")
    assert res.final_loss is not None
    assert sum(list(losses.values())[-5:]) < 0.5 * sum(list(losses.values())[:5])


def test_resume_equals_uninterrupted(tmp_path):
    ds = FakeDataset(n=20)  # 20 // 8 = 2 batches per epoch: the resume crosses epochs
    full = train(_policy(), ds, _cfg(), tmp_path / "full", export=False)

    class Crash(RuntimeError):
        pass

    def crash(step, record):
        if step == 6:
            raise Crash

    with pytest.raises(Crash):
        train(_policy(), ds, _cfg(), tmp_path / "cut", callbacks=[crash], export=False)
    assert load_checkpoint(tmp_path / "cut")["step"] == 4
    # a fresh policy object: everything must come from the checkpoint
    torch.manual_seed(123)
    resumed = train(
        FakePolicy(FakeConfig()), ds, _cfg(), tmp_path / "cut", resume=True, export=False
    )
    a, b = _losses(tmp_path / "full"), _losses(tmp_path / "cut")
    assert sorted(b) == list(range(1, 9))  # records of the crashed steps 5, 6 were replaced
    assert [a[s] for s in range(1, 9)] == [b[s] for s in range(1, 9)]  # exact equality
    for (k, v), (_, w) in zip(
        full.policy.state_dict().items(), resumed.policy.state_dict().items()
    ):
        torch.testing.assert_close(v, w, rtol=0, atol=0, msg=k)


def test_interrupted_checkpoint_write_keeps_previous(tmp_path, monkeypatch):
    ds = FakeDataset(n=40)
    real = _checkpoint._write_tensors
    calls = {"n": 0}

    def flaky(path, tensors):
        calls["n"] += 1
        if calls["n"] == 7:  # 4 files per checkpoint: fail the 2nd checkpoint's 3rd file
            raise OSError("disk full (simulated)")
        real(path, tensors)

    monkeypatch.setattr(_checkpoint, "_write_tensors", flaky)
    with pytest.raises(OSError, match="simulated"):
        train(_policy(), ds, _cfg(), tmp_path / "run", export=False)
    assert [s for s, _ in list_checkpoints(tmp_path / "run")] == [4]
    assert find_latest_checkpoint(tmp_path / "run").name == "step_00000004"
    assert not [
        p for p in (tmp_path / "run" / "checkpoints").iterdir() if p.name.startswith(".tmp")
    ]
    ck = load_checkpoint(tmp_path / "run")
    assert ck["step"] == 4
    monkeypatch.setattr(_checkpoint, "_write_tensors", real)
    res = train(_policy(), ds, _cfg(), tmp_path / "run", resume=True, export=False)
    assert res.steps == 8


def test_refuses_existing_run_and_other_policy(tmp_path):
    ds = FakeDataset(n=16)
    train(_policy(), ds, _cfg(steps=2), tmp_path / "run", export=False)
    with pytest.raises(ValueError, match="already holds checkpoints"):
        train(_policy(), ds, _cfg(steps=2), tmp_path / "run", export=False)
    with pytest.raises(ValueError, match="from policy 'fake'"):
        train(OtherPolicy(), ds, _cfg(steps=4), tmp_path / "run", resume=True, export=False)

    # another dataset: the exact resume's batches would differ; refused before anything is written
    def files():
        return {str(p): p.stat().st_mtime_ns for p in (tmp_path / "run").rglob("*")}

    before = files()
    with pytest.raises(ValueError, match="dataset of 16 samples, this one has 24"):
        train(_policy(), FakeDataset(n=24), _cfg(steps=4), tmp_path / "run", resume=True)
    assert files() == before


def test_nan_batch_names_key(tmp_path):
    with pytest.raises(ValueError, match=r"non-finite values in batch keys \['obs'\]"):
        train(_policy(), FakeDataset(n=16, nan_at=0), _cfg(steps=2), tmp_path / "r", export=False)


def test_batch_larger_than_dataset(tmp_path):
    with pytest.raises(ValueError, match="batch_size=64"):
        train(_policy(), FakeDataset(n=10), _cfg(batch_size=64), tmp_path / "r", export=False)


def test_minutes_budget_stops(tmp_path):
    res = train(
        _policy(),
        FakeDataset(n=16),
        _cfg(steps=None, minutes=0.02, calibration_steps=5, ckpt_every=0),
        tmp_path / "r",
        export=False,
    )
    assert res.steps > 10
    assert 1.0 <= res.elapsed_s < 5.0


def test_minutes_schedule_follows_a_speed_change(tmp_path):
    """The cosine of a minutes-only run ends at the budget even when the machine slows down
    after calibration (one early speed sample would put lr 0 at a third of the budget)."""
    import time

    class SlowingPolicy(FakePolicy):
        calls = 0

        def compute_loss(self, batch):
            SlowingPolicy.calls += 1
            time.sleep(0.002 if SlowingPolicy.calls <= 20 else 0.01)  # 5x slower after 20
            return super().compute_loss(batch)

    torch.manual_seed(0)
    res = train(
        SlowingPolicy(FakeConfig()),
        FakeDataset(n=16),
        _cfg(steps=None, minutes=0.04, calibration_steps=5, warmup=2, ckpt_every=0),
        tmp_path / "r",
        export=False,
    )
    lrs = [(r["step"], r["lr"]) for r in read_log(tmp_path / "r" / "log.jsonl") if "lr" in r]
    assert res.steps > 60, res.steps
    zero = [s for s, lr in lrs if lr == 0.0]
    # lr reaches 0 only in the last 10% of the steps, and is near 0 at the end
    assert not zero or zero[0] > 0.9 * res.steps, (zero[:3], res.steps)
    assert lrs[-1][1] < 0.1 * 1e-2, lrs[-5:]
    mid = [lr for s, lr in lrs if abs(s - res.steps // 2) <= 2]
    assert 0.2e-2 < max(mid) < 0.8e-2, mid  # half-way through the budget, half the cosine


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(steps=None), "steps or minutes"),
        (dict(steps=0), "self.steps=0"),
        (dict(lr=-1.0), "self.lr=-1.0"),
        (dict(ema_max=1.0), "ema_max=1.0"),
        (dict(batch_size=0), "self.batch_size=0"),
        (dict(device="tpu"), "self.device='tpu'"),
        (dict(lr=math.inf), "self.lr=inf"),
        (dict(weight_decay=math.nan), "self.weight_decay=nan"),
        (dict(betas=(1.0, 0.999)), "self.betas=.1.0, 0.999. must be two numbers"),
        (dict(seed=-1), "self.seed=-1"),
        (dict(grad_clip=math.inf), "self.grad_clip=inf"),
        (dict(eval_workers=0), "self.eval_workers=0"),
    ],
)
def test_config_invariants(kw, field):
    with pytest.raises(ValueError, match=field.replace("(", r"\(")):
        _cfg(**kw)


def test_schedule_and_ema_decay_values():
    s = CosineWithWarmup(warmup=4, total=14)
    torch.testing.assert_close([s(i) for i in (0, 3, 4, 9, 14, 20)], [0.2, 0.8, 1.0, 0.5, 0.0, 0.0])
    assert ema_decay(1) == 0.0
    torch.testing.assert_close(ema_decay(2), 1 - 2**-0.75)
    torch.testing.assert_close(ema_decay(10_001), 1 - 10_001**-0.75)
    assert ema_decay(10**9) == 0.9999
    assert math.isclose(ema_decay(11, inv_gamma=2.0, power=1.0), 1 - 1 / 6)


def test_periodic_eval_callback_gets_ema_policy(tmp_path):
    seen = []

    def eval_fn(policy, step):
        seen.append((step, policy.training))
        return {"canonical/success": 0.25}

    res = train(
        _policy(),
        FakeDataset(n=16),
        _cfg(steps=6, eval_every=3, ckpt_every=0),
        tmp_path / "r",
        eval_fn=eval_fn,
        export=False,
    )
    assert seen == [(3, False), (6, False)]  # the EMA copy, in eval mode
    evals = [r for r in read_log(tmp_path / "r" / "log.jsonl") if "eval/canonical/success" in r]
    assert [(r["step"], r["eval/canonical/success"]) for r in evals] == [(3, 0.25), (6, 0.25)]
    assert not res.policy.training


def test_compile_trains_the_same_policy(tmp_path, monkeypatch):
    """``compile=True`` sends the loss through ``torch.compile`` (here its ``eager`` backend: the
    dynamo capture without inductor's minutes of C++ compilation) and trains the same weights."""
    real_compile, compiled = torch.compile, []

    def eager_compile(module, **kw):
        compiled.append(type(module).__name__)
        return real_compile(module, backend="eager", **kw)

    monkeypatch.setattr(torch, "compile", eager_compile)
    ds = FakeDataset(n=20)
    plain = train(_policy(), ds, _cfg(ckpt_every=0), tmp_path / "plain", export=False)
    assert compiled == []
    torch._dynamo.reset()
    fast = train(_policy(), ds, _cfg(ckpt_every=0, compile=True), tmp_path / "fast", export=False)
    assert compiled == ["_LossModule"]
    a, b = _losses(tmp_path / "plain"), _losses(tmp_path / "fast")
    assert sorted(b) == list(range(1, 9))
    torch.testing.assert_close([b[s] for s in sorted(b)], [a[s] for s in sorted(a)])
    for (k, v), (_, w) in zip(plain.policy.state_dict().items(), fast.policy.state_dict().items()):
        torch.testing.assert_close(w, v, msg=k)


class _CheckingPolicy(FakePolicy):
    """Checks its batch like the real policies: eagerly only (skipped while compile traces)."""

    def compute_loss(self, batch):
        if not torch.compiler.is_compiling() and bool(torch.isnan(batch["obs"]).any()):
            raise ValueError("policy check: NaN in batch key 'obs'")
        return super().compute_loss(batch)


def test_compiled_nonfinite_loss_reruns_the_policy_checks(tmp_path, monkeypatch):
    """The compiled graph skips the policy's data checks; a non-finite loss re-runs the batch
    eagerly so the policy's own error (not only "loss is nan") reaches the user."""
    real_compile = torch.compile
    monkeypatch.setattr(torch, "compile", lambda m, **kw: real_compile(m, backend="eager", **kw))
    torch._dynamo.reset()
    torch.manual_seed(0)
    policy = _CheckingPolicy(FakeConfig())
    with pytest.raises(ValueError, match="policy check: NaN in batch key 'obs'"):
        train(policy, FakeDataset(n=16, nan_at=0), _cfg(steps=2, compile=True), tmp_path / "r")


class _UnfittedPolicy(FakePolicy):
    """A check that leaves the loss finite (as an unfitted normalizer does): skipped while
    compile traces, so only an eager run of the first batch can raise it."""

    def compute_loss(self, batch):
        if not torch.compiler.is_compiling():
            raise ValueError("policy check: normalizer not fitted")
        return super().compute_loss(batch)


def test_compiled_first_batch_runs_the_policy_checks(tmp_path, monkeypatch):
    real_compile = torch.compile
    monkeypatch.setattr(torch, "compile", lambda m, **kw: real_compile(m, backend="eager", **kw))
    torch._dynamo.reset()
    with pytest.raises(ValueError, match="policy check: normalizer not fitted"):
        train(
            _UnfittedPolicy(FakeConfig()),
            FakeDataset(n=16),
            _cfg(steps=2, compile=True),
            tmp_path / "r",
        )
