"""Suite-wide settings: one torch thread per test process.

The suite runs as two pytest-xdist workers on two cores; more threads per worker oversubscribe
the cores, and small oneDNN ops then ran 10-28x slower on this kind of machine.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

torch.set_num_threads(1)
