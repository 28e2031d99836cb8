"""One writer per run, refusals that write nothing, damaged checkpoints and logs."""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _run_files import snapshot
from _train_fakes import FakeDataset, seeded_fake_policy, tiny_config
from torch.optim.optimizer import register_optimizer_step_pre_hook

from equimanip.train import (
    CheckpointError,
    CosineWithWarmup,
    RunLock,
    RunLockedError,
    list_checkpoints,
    load_checkpoint,
    read_log,
    train,
)

HERE = Path(__file__).parent


def _cfg(**kw):
    return tiny_config(**{"steps": 4, "ckpt_every": 2, **kw})


_policy = seeded_fake_policy


def _steps(run):
    return [r["step"] for r in read_log(run / "log.jsonl")]


def _losses(run):
    return {r["step"]: r["loss"] for r in read_log(run / "log.jsonl") if "loss" in r}


# -- one writer per run ---------------------------------------------------------------------


def _start_holder(run, ready, go):
    env = dict(
        os.environ,
        OMP_NUM_THREADS="1",
        PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]),
    )
    cmd = [sys.executable, str(HERE / "_lock_holder.py"), str(run), str(ready), str(go)]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _wait_for(path, proc, timeout=60.0):
    t0 = time.monotonic()
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"holder exited {proc.returncode}: {proc.stdout.read()[-2000:]}")
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"holder did not reach step 1 in {timeout} s")
        time.sleep(0.05)


def test_second_writer_is_refused_naming_the_holder_and_a_killed_holder_frees_the_run(
    tmp_path,
):
    run, ready, go = tmp_path / "run", tmp_path / "ready", tmp_path / "go"
    holder = _start_holder(run, ready, go)
    try:
        _wait_for(ready, holder)
        before = snapshot(run)
        host = re.escape(socket.gethostname())
        with pytest.raises(RunLockedError, match=rf"pid {holder.pid} on {host}"):
            train(_policy(), FakeDataset(n=24), _cfg(), run, export=False)
        with pytest.raises(RunLockedError, match=rf"pid {holder.pid}"):
            train(_policy(), FakeDataset(n=24), _cfg(), run, resume=True, export=False)
        assert snapshot(run) == before  # the refused writer touched nothing
        # kill -9: the kernel drops the flock; the lock file (with the dead pid) stays behind
        holder.send_signal(signal.SIGKILL)
        assert holder.wait(timeout=30) == -signal.SIGKILL
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait()
    assert (run / ".lock").is_file()
    res = train(_policy(), FakeDataset(n=24), _cfg(), run, resume=True, export=False)
    assert res.steps == 4
    assert _steps(run) == [1, 2, 3, 4]  # the killed run's step-1 record was replaced
    holder_info = json.loads((run / ".lock").read_text())
    assert holder_info["pid"] == os.getpid() and holder_info["host"] == socket.gethostname()


def test_lock_is_exclusive_between_open_files_and_released(tmp_path):
    run = tmp_path / "run"
    with RunLock(run):
        with pytest.raises(RunLockedError, match=f"pid {os.getpid()}"):
            RunLock(run).acquire()
    with RunLock(run) as again:  # released on exit
        assert again.held


# -- a changed hyperparameter on resume ------------------------------------------------------


def test_resume_refuses_changed_hyperparameters_naming_old_and_new(tmp_path):
    run, ds = tmp_path / "run", FakeDataset(n=24)
    train(_policy(), ds, _cfg(), run, export=False)
    before = snapshot(run)
    with pytest.raises(ValueError) as err:
        train(_policy(), ds, _cfg(steps=8, lr=5e-3, batch_size=4), run, resume=True)
    msg = str(err.value)
    assert "lr: 0.01 -> 0.005" in msg and "batch_size: 8 -> 4" in msg, msg
    assert "override" in msg, msg
    with pytest.raises(ValueError, match=r"'steps' is not a hyperparameter"):
        train(_policy(), ds, _cfg(steps=8), run, resume=True, override=("steps",))
    assert snapshot(run) == before
    # run settings (length, budget, logging, checkpoints) change freely on resume
    res = train(
        _policy(),
        ds,
        _cfg(steps=8, minutes=30.0, log_every=2, ckpt_every=3, keep_checkpoints=3),
        run,
        resume=True,
        export=False,
    )
    assert res.steps == 8 and _steps(run) == [1, 2, 3, 4, 6, 8]


def test_resume_override_uses_and_records_the_new_lr(tmp_path):
    run, ds = tmp_path / "run", FakeDataset(n=24)
    train(_policy(), ds, _cfg(), run, export=False)
    used = []

    def record_lr(optimizer, args, kwargs):
        used.append(optimizer.param_groups[0]["lr"])

    handle = register_optimizer_step_pre_hook(record_lr)
    try:
        with pytest.warns(UserWarning, match=r"override lr: 0.01 -> 0.005 from step 4"):
            train(
                _policy(),
                ds,
                _cfg(steps=8, lr=5e-3),
                run,
                resume=True,
                override=("lr",),
                export=False,
            )
    finally:
        handle.remove()
    schedule = CosineWithWarmup(2, 8)
    # optimizer step s runs with base lr * schedule(s - 1): steps 5..8 with the new base
    torch.testing.assert_close(used, [5e-3 * schedule(k) for k in range(4, 8)])
    assert json.loads((run / "overrides.json").read_text()) == [
        {"step": 4, "field": "lr", "old": 0.01, "new": 0.005}
    ]
    ck = load_checkpoint(run)
    assert ck["step"] == 8 and ck["state"]["train_config"]["lr"] == 5e-3
    assert ck["state"]["scheduler"]["base_lrs"] == [5e-3]
    assert json.loads((run / "train_config.json").read_text())["lr"] == 5e-3
    # the override is now the run's value: resuming with it needs no --override
    res = train(_policy(), ds, _cfg(steps=10, lr=5e-3), run, resume=True, export=False)
    assert res.steps == 10


class _CountingDataset(FakeDataset):
    fetched = 0

    def __getitem__(self, i):
        _CountingDataset.fetched += 1
        return super().__getitem__(i)


def test_resume_override_of_batch_size_and_ema_is_applied(tmp_path):
    run, ds = tmp_path / "run", _CountingDataset(n=24)
    train(_policy(), ds, _cfg(), run, export=False)
    _CountingDataset.fetched = 0
    res = train(
        _policy(),
        ds,
        _cfg(steps=8, batch_size=4, ema=False),
        run,
        resume=True,
        override=("batch_size,ema",),
        export=False,
    )
    assert res.steps == 8 and _CountingDataset.fetched == 4 * 4  # 4 steps of 4 samples
    ck = load_checkpoint(run)
    assert ck["ema"] is None and ck["state"]["train_config"]["batch_size"] == 4
    fields = [
        (o["field"], o["old"], o["new"]) for o in json.loads((run / "overrides.json").read_text())
    ]
    assert fields == [("batch_size", 8, 4), ("ema", True, False)]
    # EMA back on: a fresh average starts from the resumed weights
    res = train(_policy(), ds, _cfg(steps=10, batch_size=4), run, resume=True, override=("ema",))
    ck = load_checkpoint(run)
    assert ck["ema"] is not None and ck["state"]["ema"]["updates"] == 2


def test_bad_override_and_run_files_are_refused_before_anything(tmp_path):
    run = tmp_path / "run"
    with pytest.raises(ValueError, match=r"override=\('lr',\) needs resume=True"):
        train(_policy(), FakeDataset(n=24), _cfg(), run, override=("lr",))
    for name in ("policy.json", "../x.json", ".lock"):
        with pytest.raises(ValueError, match=re.escape(f"run_files: {name!r}")):
            train(_policy(), FakeDataset(n=24), _cfg(), run, run_files={name: {}})
    with pytest.raises(ValueError, match="batch_size=32 .* larger than the dataset"):
        train(_policy(), FakeDataset(n=24), _cfg(batch_size=32), run)
    assert not run.exists()


# -- damaged checkpoints ---------------------------------------------------------------------


def _truncate(path: Path, keep: int = 40) -> None:
    path.write_bytes(path.read_bytes()[:keep])


def test_damaged_checkpoint_file_is_named(tmp_path):
    run = tmp_path / "run"
    train(_policy(), FakeDataset(n=24), _cfg(), run, export=False)
    ckpts = run / "checkpoints"
    model = ckpts / "step_00000004" / "model.safetensors"
    _truncate(model)
    with pytest.raises(CheckpointError, match=re.escape(str(model))):
        load_checkpoint(ckpts / "step_00000004")
    with pytest.raises(CheckpointError, match=re.escape(str(model))):
        load_checkpoint(run)  # the run's newest checkpoint, read as it is


def test_changed_checkpoint_bytes_are_caught_by_the_recorded_sha256(tmp_path):
    run = tmp_path / "run"
    train(_policy(), FakeDataset(n=24), _cfg(), run, export=False)
    # same size, one byte of tensor data changed: safetensors alone loads it without a word
    ema = run / "checkpoints" / "step_00000002" / "ema.safetensors"
    data = bytearray(ema.read_bytes())
    data[-1] ^= 0xFF
    ema.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=re.escape(str(ema)) + ".*sha256"):
        load_checkpoint(ema.parent)


def test_resume_falls_back_to_the_newest_intact_checkpoint(tmp_path):
    ds = FakeDataset(n=24)
    full = tmp_path / "full"
    train(_policy(), ds, _cfg(steps=8), full, export=False)
    run = tmp_path / "run"

    def crash(step, record):
        if step == 7:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(_policy(), ds, _cfg(steps=8), run, callbacks=[crash], export=False)
    assert [s for s, _ in list_checkpoints(run)] == [4, 6]
    bad = run / "checkpoints" / "step_00000006"
    _truncate(bad / "model.safetensors")
    with pytest.warns(UserWarning) as caught:
        res = train(_policy(), ds, _cfg(steps=8), run, resume=True, export=False)
    text = " ".join(str(w.message) for w in caught)
    assert str(bad / "model.safetensors") in text and "step_00000004" in text, text
    assert res.steps == 8
    # resumed exactly from step 4: the same losses as the uninterrupted run
    assert _losses(run) == _losses(full)
    # the damaged checkpoint is kept aside for inspection, not counted as a checkpoint
    assert [s for s, _ in list_checkpoints(run)] == [6, 8]
    assert [p.name for p in (run / "checkpoints").glob(".damaged-*")] == [".damaged-step_00000006"]


def test_resume_with_no_intact_checkpoint_is_a_clear_error(tmp_path):
    run = tmp_path / "run"
    train(_policy(), FakeDataset(n=24), _cfg(), run, export=False)
    for _, ckpt in list_checkpoints(run):
        _truncate(ckpt / "optimizer.safetensors")
    before = snapshot(run)
    with pytest.raises(CheckpointError, match="no intact checkpoint") as err:
        train(_policy(), FakeDataset(n=24), _cfg(steps=8), run, resume=True)
    assert "step_00000002" in str(err.value) and "step_00000004" in str(err.value)
    assert snapshot(run) == before


# -- a log cut mid-write ---------------------------------------------------------------------


def test_cut_last_log_line_is_dropped_by_readers_and_repaired_on_resume(tmp_path):
    ds = FakeDataset(n=24)
    full = tmp_path / "full"
    train(_policy(), ds, _cfg(steps=6), full, export=False)
    run = tmp_path / "run"

    def crash(step, record):
        if step == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(_policy(), ds, _cfg(steps=6), run, callbacks=[crash], export=False)
    log = run / "log.jsonl"
    with open(log, "a") as f:  # then killed while writing step 6's record
        f.write('{"step": 6, "loss": 0.12')
    with pytest.warns(UserWarning, match=r"log.jsonl.*line 6.*incomplete"):
        assert _steps(run) == [1, 2, 3, 4, 5]
    train(_policy(), ds, _cfg(steps=6), run, resume=True, export=False)
    assert log.read_text().endswith("}\n")
    assert _losses(run) == _losses(full)


def test_corrupt_middle_log_line_names_path_and_line(tmp_path):
    log = tmp_path / "log.jsonl"
    log.write_text('{"step": 1}\n{"step": 2, "lo\n{"step": 3}\n')
    with pytest.raises(ValueError, match=r"log.jsonl:2"):
        read_log(log)
