"""The device check (make gpu-check) runs its whole path on the CPU at the tiny presets."""

from __future__ import annotations

import math

import pytest
import torch

from equimanip.bench.device import device_rows


def test_rows_for_a_keyframe_and_a_chunk_family_on_the_cpu():
    torch.set_num_threads(1)
    rows = device_rows("cpu", "tiny", steps=2, batch_size=2, repeats=1, only="d")
    assert [r["policy"] for r in rows] == ["dp", "dp3", "sdp", "dda3d"]
    for r in rows:
        assert r["peak_mem_GB"] is None and r["params_M"] > 0
        assert r["steps_per_s"] > 0 and r["ms_per_predict"] > 0 and math.isfinite(r["final_loss"])


@pytest.mark.skipif(torch.cuda.is_available(), reason="the machine has a GPU")
def test_asking_for_a_missing_gpu_is_named():
    with pytest.raises(ValueError, match="device='cuda'.*no CUDA"):
        device_rows("cuda", "tiny", steps=2)
    with pytest.raises(ValueError, match="steps=1"):
        device_rows("cpu", "tiny", steps=1)
