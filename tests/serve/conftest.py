import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from _serve_fakes import make_tiny_run  # noqa: E402

from equimanip.serve import PolicyServer, serve_in_thread  # noqa: E402


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    return make_tiny_run(tmp_path_factory.mktemp("serve") / "run")


@pytest.fixture
def served(tiny_run):
    """(server, url): the tiny run served on a free loopback port for one test."""
    server = PolicyServer.from_run(tiny_run)
    with serve_in_thread(server) as url:
        yield server, url
