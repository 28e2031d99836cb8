import os
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file

from equimanip.train import load_checkpoint, read_log

HERE = Path(__file__).parent


def test_torchrun_two_process_gloo(tmp_path):
    env = dict(
        os.environ,
        OMP_NUM_THREADS="1",
        PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]),
    )
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--standalone",
        str(HERE / "_ddp_worker.py"),
        str(tmp_path),
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=90)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "done 0 4" in proc.stdout and "done 1 4" in proc.stdout
    w0 = load_file(str(tmp_path / "rank0.safetensors"))
    w1 = load_file(str(tmp_path / "rank1.safetensors"))
    for k in w0:  # gradients were averaged: both replicas stay identical
        torch.testing.assert_close(w0[k], w1[k], rtol=0, atol=0, msg=k)
    for rank in (0, 1):  # the process group was freed, not left to interpreter teardown
        threads = (tmp_path / f"threads{rank}.txt").read_text().split()
        assert not [t for t in threads if "gloo" in t], (rank, threads)
    log = read_log(tmp_path / "run" / "log.jsonl")  # only rank 0 logs
    assert [r["step"] for r in log] == [1, 2, 3, 4]
    ck = load_checkpoint(tmp_path / "run")
    assert ck["step"] == 4 and ck["state"]["world_size"] == 2
    assert set(ck["rng"]) == {"torch/0", "torch/1"}
    for k in w0:
        torch.testing.assert_close(ck["model"][k], w0[k], rtol=0, atol=0)
