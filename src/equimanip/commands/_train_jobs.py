"""Training runs in child processes, side by side, with progress and a time estimate.

Used by ``equimanip demo``: each job is one ``equimanip train`` command with its own run folder;
at most ``slots`` run at a time (one per core, each with one torch thread), in the order given.
Progress comes from each run's ``log.jsonl`` (the trainer's own records), so the estimate of the
time left follows the machine's real speed: a busy machine trains the same steps, more slowly.
"""

from __future__ import annotations

import heapq
import json
import os
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["DemoError", "TrainJob", "last_records", "makespan", "run_jobs"]

# lines of a failed job's log quoted in its error
_TAIL_LINES = 12
# seconds a child gets to exit after SIGTERM before it is killed
_TERM_GRACE_S = 20.0


class DemoError(Exception):
    """A step of the demo failed (a training that exited non-zero, ...); the message names the
    step and where its log is."""


@dataclass(kw_only=True)
class TrainJob:
    """One training: ``cmd`` (argv) writes the run folder ``run``; its output goes to ``log``.

    steps: the run's target step; start_step: steps already trained (a resumed run);
    steps_per_s: its expected speed, used until the run has logged its own.
    """

    name: str
    cmd: list[str]
    run: Path
    log: Path
    steps: int
    steps_per_s: float
    start_step: int = 0
    env: dict[str, str] = field(default_factory=dict)  # added to the parent's environment


def makespan(durations: Sequence[float], slots: int) -> float:
    """Wall seconds to run jobs of these ``durations`` in order on ``slots`` parallel slots,
    each job starting when a slot frees up (the first ``slots`` start at once)."""
    if slots < 1:
        raise ValueError(f"makespan: slots={slots} must be >= 1")
    free_at = [0.0] * min(slots, len(durations))
    heapq.heapify(free_at)
    end = 0.0
    for d in durations:
        start = heapq.heappop(free_at)
        end = max(end, start + d)
        heapq.heappush(free_at, start + d)
    return end


def last_records(run: Path, n: int = 3) -> list[dict]:
    """The last ``n`` complete training records (those with ``steps_per_s``) of
    ``<run>/log.jsonl``; [] when there is none yet. A line the trainer is still writing (no
    newline yet, or not JSON) is left out."""
    path = Path(run) / "log.jsonl"
    try:
        text = path.read_text(errors="replace")
    except FileNotFoundError:
        return []
    records = []
    for line in text.split("\n")[:-1]:  # the part after the last newline is not complete
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and "steps_per_s" in rec and "step" in rec:
            records.append(rec)
    return records[-n:]


@dataclass
class _Progress:
    step: int
    rate: float | None  # measured steps/s; None until the run logged two records this session


def _progress(job: TrainJob) -> _Progress:
    # the first record of a session also times the first steps (allocations, caches): skip it
    recs = [r for r in last_records(job.run, 4) if int(r["step"]) > job.start_step]
    step = int(recs[-1]["step"]) if recs else job.start_step
    rates = [float(r["steps_per_s"]) for r in recs[1:]]
    return _Progress(step, sum(rates) / len(rates) if rates else None)


def _checkpoint_step(run: Path) -> int:
    from equimanip.train import list_checkpoints

    found = list_checkpoints(run)
    return found[-1][0] if found else 0


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f} min"


def _tail(path: Path, n: int = _TAIL_LINES) -> str:
    try:
        lines = path.read_text(errors="replace").rstrip("\n").split("\n")
    except FileNotFoundError:
        return "(no log)"
    return "\n".join("    " + line for line in lines[-n:])


class _Runner:
    """Starts, watches and reports the jobs; terminates the ones still running on exit."""

    def __init__(self, jobs, slots, say, tail_s, report_every_s):
        self.jobs, self.slots, self.say = list(jobs), slots, say
        self.tail_s, self.report_every_s = tail_s, report_every_s
        self.queued = list(self.jobs)
        self.running: dict[str, subprocess.Popen] = {}
        self.codes: dict[str, int] = {}
        self.measured_said = False

    def start_next(self) -> None:
        while self.queued and len(self.running) < self.slots:
            job = self.queued.pop(0)
            job.log.parent.mkdir(parents=True, exist_ok=True)
            with open(job.log, "a") as log:
                log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(job.cmd)}\n")
                log.flush()
                self.running[job.name] = subprocess.Popen(
                    job.cmd,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    env={**os.environ, **job.env},
                )
            left = job.steps - job.start_step
            self.say(
                f"train {job.name}: started ({left:,} steps to step {job.steps:,}; log {job.log})"
            )

    def reap(self) -> None:
        by_name = {j.name: j for j in self.jobs}
        for name, proc in list(self.running.items()):
            rc = proc.poll()
            if rc is None:
                continue
            del self.running[name]
            self.codes[name] = rc
            done = max(_progress(by_name[name]).step, _checkpoint_step(by_name[name].run))
            self.say(
                f"train {name}: {'done' if rc == 0 else f'FAILED (exit {rc})'} at step {done:,}"
            )

    def estimate(self) -> tuple[str, float, bool]:
        """(per-job progress, seconds left in all, whether every running job is measured)."""
        by_name = {j.name: j for j in self.jobs}
        progress = {n: _progress(by_name[n]) for n in self.running}
        ratios = [
            p.rate / by_name[n].steps_per_s for n, p in progress.items() if p.rate is not None
        ]
        load = sum(ratios) / len(ratios) if ratios else 1.0  # measured / expected speed
        left, parts = [], []
        for n, p in progress.items():
            job = by_name[n]
            rate = p.rate if p.rate is not None else job.steps_per_s * load
            left.append(max(0, job.steps - p.step) / rate)
            shown = "?" if p.rate is None else f"{p.rate:.2f}"
            parts.append(f"{n} {p.step:,}/{job.steps:,} ({shown} steps/s)")
        left += [(j.steps - j.start_step) / (j.steps_per_s * load) for j in self.queued]
        train_s = makespan(left, self.slots)
        total = train_s + self.tail_s / load
        measured = all(p.rate is not None for p in progress.values())
        text = f"{', '.join(parts)}; ~{_minutes(total)} to go (training ~{_minutes(train_s)})"
        return text, total, measured

    def report(self, force: bool = False) -> None:
        text, _, measured = self.estimate()
        if measured and self.running and not self.measured_said:
            self.say(f"train: measured speed after the first steps: {text}")
            self.measured_said = True
        elif force:
            self.say(f"train: {text}")

    def stop_all(self) -> None:
        for proc in self.running.values():
            if proc.poll() is None:
                proc.terminate()  # the trainer's checkpoints make the run resumable
        deadline = time.monotonic() + _TERM_GRACE_S
        for proc in self.running.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self.running.clear()


def run_jobs(
    jobs: Sequence[TrainJob],
    *,
    slots: int,
    say: Callable[[str], None],
    tail_s: float = 0.0,
    report_every_s: float = 60.0,
    poll_s: float = 0.5,
) -> None:
    """Run ``jobs`` (at most ``slots`` at a time, in order) until all have exited.

    Prints, through ``say``, each start and exit, one line with the measured speeds as soon as
    every running job has logged them, then the progress every ``report_every_s`` seconds with
    the time left: training (from the measured speeds; a job not measured yet is assumed as
    fast, relative to its ``steps_per_s``, as the measured ones) plus ``tail_s`` seconds of
    work after it, scaled by the same measured/expected speed ratio.

    A job that exits non-zero does not stop the others (they are left to finish: their work is
    what a rerun resumes from); when all have exited, ``DemoError`` names every failed job, its
    exit code, its log and the log's last lines. Any exception here (Ctrl-C included)
    terminates the running children before it propagates.
    """
    names = [j.name for j in jobs]
    if len(set(names)) != len(names):
        raise ValueError(f"run_jobs: job names {names} are not unique")
    runner = _Runner(jobs, slots, say, tail_s, report_every_s)
    try:
        runner.start_next()
        next_report = time.monotonic() + report_every_s
        while runner.running:
            time.sleep(poll_s)
            runner.reap()
            runner.start_next()
            if not runner.running:
                break
            due = time.monotonic() >= next_report
            runner.report(force=due)
            if due:
                next_report = time.monotonic() + report_every_s
    finally:
        runner.stop_all()
    failed = [j for j in jobs if runner.codes.get(j.name, 0) != 0]
    if failed:
        details = "\n".join(
            f"  train {j.name} exited {runner.codes[j.name]}; {j.log} ends:\n{_tail(j.log)}"
            for j in failed
        )
        raise DemoError(
            f"{len(failed)} of {len(jobs)} trainings failed (the others finished; a rerun "
            f"resumes from the checkpoints):\n{details}"
        )
