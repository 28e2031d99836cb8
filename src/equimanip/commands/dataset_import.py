"""``equimanip import {lerobot,robomimic,zarr} SRC --out STORE``: a dataset -> a zarr store.

The arguments and the work are in :mod:`equimanip.commands.dataset` (``import`` is a Python
keyword, so the command's module has this name).
"""

from __future__ import annotations

from .dataset import ImportArgs as Args
from .dataset import run_import as main

__all__ = ["Args", "main"]

if __name__ == "__main__":
    import tyro

    raise SystemExit(main(tyro.cli(Args)))
