"""Cached bases built under torch.inference_mode() must not break later autograd use."""

import subprocess
import sys

# a fresh interpreter: the caches are per process, so the first call must be the one under
# inference mode (as in `equimanip eval` before a training in the same process)
_SCRIPT = """
import torch
from equimanip.geometry import SO3
from equimanip.reps import healpix_so3_grid, spherical_harmonics, wigner_D
from equimanip.nn import SphericalConv
with torch.inference_mode():
    R = SO3.random(2).rotation.double()
    wigner_D(3, R); wigner_D(3, R.float()); spherical_harmonics(3, torch.randn(5, 3))
    healpix_so3_grid(1, torch.float64)
R = SO3.random(2).rotation.double().requires_grad_()
wigner_D(3, R).sum().backward()
x = torch.randn(5, 3, requires_grad=True)
spherical_harmonics(3, x).sum().backward()
assert R.grad is not None and x.grad is not None
print("ok")
"""


def test_bases_first_built_in_inference_mode_still_train():
    out = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
