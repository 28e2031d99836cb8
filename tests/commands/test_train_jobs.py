"""Trainings side by side in child processes (``equimanip demo``'s step 2), with stand-in
children: tiny Python commands that write a trainer-like ``log.jsonl`` and exit."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import pytest

from equimanip.commands._train_jobs import DemoError, TrainJob, last_records, makespan, run_jobs

# a stand-in trainer: logs `records` records (20 steps apart, 4 steps/s) into <run>/log.jsonl,
# touches <run>/done, exits with `rc`
_CHILD = """
import json, os, sys, time
run, n, rc, sleep = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
os.makedirs(run, exist_ok=True)
open(os.path.join(run, "pid.tmp"), "w").write(str(os.getpid()))
os.replace(os.path.join(run, "pid.tmp"), os.path.join(run, "pid"))  # a reader sees it whole
open(os.path.join(run, "started"), "w").write(repr(time.monotonic()))
records = [{"step": 20 * k, "loss": 1.0, "steps_per_s": 4.0} for k in range(1, n + 1)]
with open(os.path.join(run, "log.tmp"), "w") as log:  # all at once: a reader sees 0 or all
    log.write("".join(json.dumps(r) + "\\n" for r in records))
os.replace(os.path.join(run, "log.tmp"), os.path.join(run, "log.jsonl"))
time.sleep(sleep)
print("threads", os.environ.get("OMP_NUM_THREADS"))
if rc:
    print("error: the stand-in failed on purpose", file=sys.stderr)
open(os.path.join(run, "done"), "w").write(repr(time.monotonic()))
sys.exit(rc)
"""


def _job(tmp: Path, name: str, *, records=3, rc=0, sleep=0.0, steps=60) -> TrainJob:
    run = tmp / name
    cmd = [sys.executable, "-c", _CHILD, str(run), str(records), str(rc), str(sleep)]
    return TrainJob(
        name=name,
        cmd=cmd,
        run=run,
        log=tmp / "logs" / f"{name}.log",
        steps=steps,
        steps_per_s=2.0,
        env={"OMP_NUM_THREADS": "1"},
    )


def test_makespan_fills_free_slots_in_order():
    assert makespan([10.0, 5.0, 5.0], slots=2) == 10.0  # the two short ones share a slot
    assert makespan([3.0, 3.0, 3.0], slots=2) == 6.0
    assert makespan([3.0, 3.0, 3.0], slots=5) == 3.0
    assert makespan([4.0, 1.0], slots=1) == 5.0
    assert makespan([], slots=2) == 0.0
    with pytest.raises(ValueError, match="slots=0"):
        makespan([1.0], slots=0)


def test_last_records_leaves_out_the_line_being_written(tmp_path):
    lines = [
        {"step": 20, "steps_per_s": 3.0},
        {"step": 40, "eval/x": 1},
        {"step": 60, "steps_per_s": 5.0},
    ]
    text = "".join(json.dumps(r) + "\n" for r in lines) + '{"step": 80, "steps_'
    (tmp_path / "log.jsonl").write_text(text)
    assert last_records(tmp_path) == [lines[0], lines[2]]  # eval records and the cut line out
    assert last_records(tmp_path / "missing") == []


def test_jobs_run_side_by_side_with_one_thread_each(tmp_path):
    said: list[str] = []
    jobs = [_job(tmp_path, "a", sleep=0.5), _job(tmp_path, "b", sleep=0.5)]
    run_jobs(jobs, slots=2, say=said.append, poll_s=0.05)
    for j in jobs:
        assert (j.run / "done").is_file()
        assert "threads 1" in j.log.read_text()  # the job's environment reached the child
    starts = [float((j.run / "started").read_text()) for j in jobs]
    ends = [float((j.run / "done").read_text()) for j in jobs]
    assert max(starts) < min(ends)  # overlapping: side by side
    assert any(s.startswith("train a: done at step 60") for s in said), said


def test_one_slot_runs_the_jobs_one_after_the_other(tmp_path):
    jobs = [_job(tmp_path, "a", sleep=0.2), _job(tmp_path, "b")]
    run_jobs(jobs, slots=1, say=lambda s: None, poll_s=0.05)
    assert float((jobs[1].run / "started").read_text()) > float((jobs[0].run / "done").read_text())


def test_a_failed_job_is_named_with_its_log_after_the_others_finish(tmp_path):
    bad, good = _job(tmp_path, "bad", rc=3), _job(tmp_path, "good", sleep=1.0)
    with pytest.raises(DemoError) as err:
        run_jobs([bad, good], slots=2, say=lambda s: None, poll_s=0.05)
    msg = str(err.value)
    assert "train bad exited 3" in msg and str(bad.log) in msg
    assert "the stand-in failed on purpose" in msg  # the log's last lines are quoted
    assert "train good" not in msg
    assert (good.run / "done").is_file()  # the other one was left to finish


def test_measured_speed_and_time_left_are_reported(tmp_path):
    said: list[str] = []
    job = _job(tmp_path, "a", records=3, sleep=1.0, steps=100)
    run_jobs([job], slots=1, say=said.append, tail_s=60.0, report_every_s=0.3, poll_s=0.05)
    measured = [s for s in said if "measured speed" in s]
    assert len(measured) == 1, said
    # records 2 and 3 (the first times start-up) at 4 steps/s: 40 steps left = 10 s; the tail's
    # 60 s at the measured / expected speed ratio 4 / 2 = 30 s
    assert "a 60/100 (4.00 steps/s); ~0.7 min to go (training ~0.2 min)" in measured[0]


def test_an_interrupt_terminates_the_children(tmp_path):
    job = _job(tmp_path, "slow", sleep=60.0)

    def say(msg: str) -> None:
        if msg.startswith("train slow: started"):
            deadline = time.monotonic() + 10
            while not (job.run / "pid").is_file() and time.monotonic() < deadline:
                time.sleep(0.02)
            raise KeyboardInterrupt

    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        run_jobs([job], slots=1, say=say, poll_s=0.05)
    assert time.monotonic() - t0 < 15  # not the child's 60 s
    pid = int((job.run / "pid").read_text())
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # terminated and reaped
    assert not (job.run / "done").exists()


def test_duplicate_job_names_are_refused(tmp_path):
    with pytest.raises(ValueError, match="not unique"):
        run_jobs([_job(tmp_path, "a"), _job(tmp_path, "a")], slots=2, say=print)
