"""``equimanip export lerobot STORE --out DIR``: a zarr store -> a LeRobot v3.0 dataset.

The arguments and the work are in :mod:`equimanip.commands.dataset`.
"""

from __future__ import annotations

from .dataset import ExportArgs as Args
from .dataset import run_export as main

__all__ = ["Args", "main"]

if __name__ == "__main__":
    import tyro

    raise SystemExit(main(tyro.cli(Args)))
