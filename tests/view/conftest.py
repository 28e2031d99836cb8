import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from _view_fakes import episodes, make_tiny_dp3_run, write  # noqa: E402

from equimanip.data import ReplayStore  # noqa: E402


@pytest.fixture(scope="module")
def store_path(tmp_path_factory) -> Path:
    """A store on disk: 2 episodes of 12 steps, 64 points, point_rgb, instructions."""
    return write(tmp_path_factory.mktemp("view") / "demos.zarr", *episodes())


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, store_path) -> Path:
    return make_tiny_dp3_run(
        tmp_path_factory.mktemp("view_run") / "run", ReplayStore.open(store_path)
    )
