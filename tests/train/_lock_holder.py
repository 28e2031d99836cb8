"""Run by test_run_safety.py: trains into ``argv[1]`` (so it holds the run's lock), writes
``argv[2]`` after step 1 and waits there until ``argv[3]`` exists or it is killed."""

import sys
import time
from pathlib import Path

import torch
from _train_fakes import FakeConfig, FakeDataset, FakePolicy

from equimanip.train import TrainConfig, train

torch.set_num_threads(1)
out, ready, go = (Path(a) for a in sys.argv[1:4])


def wait_at_step_1(step, record):
    if step == 1:
        ready.write_text("at step 1")
        while not go.exists():
            time.sleep(0.02)


torch.manual_seed(0)
cfg = TrainConfig(
    steps=4,
    batch_size=8,
    lr=1e-2,
    warmup=2,
    ckpt_every=2,
    log_every=1,
    device="cpu",
    progress=False,
    seed=3,
)
train(FakePolicy(FakeConfig()), FakeDataset(n=24), cfg, out, callbacks=[wait_at_step_1])
