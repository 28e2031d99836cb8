"""Run by test_ddp.py under ``python -m torch.distributed.run --nproc_per_node 2``."""

import glob
import os
import sys
from pathlib import Path

import torch
from _train_fakes import FakeConfig, FakeDataset, FakePolicy
from safetensors.torch import save_file

from equimanip.train import TrainConfig, train

torch.set_num_threads(1)
out = Path(sys.argv[1])
torch.manual_seed(0)
policy = FakePolicy(FakeConfig())
if os.environ["RANK"] == "1":  # DDP must broadcast rank 0's initial weights
    torch.nn.init.zeros_(policy.net[0].weight)
cfg = TrainConfig(
    steps=4,
    batch_size=8,
    lr=1e-2,
    warmup=1,
    ckpt_every=2,
    log_every=1,
    device="cpu",
    progress=False,
    seed=1,
)
res = train(policy, FakeDataset(n=24), cfg, out / "run", export=False)
save_file(
    {k: v.contiguous() for k, v in policy.state_dict().items()},
    str(out / f"rank{os.environ['RANK']}.safetensors"),
)
# gloo's threads must be gone once train() returns: a process group kept alive past
# destroy_process_group dies in interpreter teardown, now and then with SIGABRT
threads = sorted(open(p).read().strip() for p in glob.glob("/proc/self/task/*/comm"))
(out / f"threads{os.environ['RANK']}.txt").write_text("\n".join(threads))
# one write per line: print's separate writes of the two ranks interleaved on the shared pipe
# ("donedone 0 4\n 1 4"); a short write to a pipe is atomic
sys.stdout.write(f"done {os.environ['RANK']} {res.steps}\n")
sys.stdout.flush()
