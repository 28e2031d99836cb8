"""`equimanip serve` as a user runs it: a process that prints its URL, serves, refuses a wrong
token, and stops cleanly on SIGTERM; bad arguments are refused before loading."""

import os
import queue
import re
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest
import tyro

from equimanip.commands import serve as serve_cli
from equimanip.serve import TOKEN_ENV, PolicyClient, PolicyServer, Unauthorized, serve_in_thread

_GUARD_S = 120  # far above the ~10 s a start on 2 loaded cores takes


def _lines(stream) -> queue.Queue:
    q: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [q.put(x) for x in stream], daemon=True).start()
    return q


def test_serve_process_serves_checks_its_token_and_stops_cleanly(tiny_run):
    """SIGTERM (a service manager's stop; Ctrl-C's SIGINT takes the same path) ends it with
    exit 0 after closing its connections."""
    env = {**os.environ, TOKEN_ENV: "s3cret", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "equimanip.commands.serve", "--run", str(tiny_run), "--port", "0"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=env)
    try:
        lines = _lines(proc.stderr)
        first = lines.get(timeout=_GUARD_S)
        url = re.search(r"on (ws://127\.0\.0\.1:\d+)", first)
        assert url and "dp from" in first and "token required" in first, first
        with pytest.raises(Unauthorized):
            PolicyClient(url.group(1), token="wrong")
        with PolicyClient(url.group(1), token="s3cret") as client:
            client.reset(seed=0)
            assert client.act({"agent_pos": np.zeros(13, np.float32)}).shape == (10,)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=_GUARD_S) == 0
        rest = "".join(iter(lambda: lines.get(timeout=5), "equimanip serve: stopped\n"))
        assert "Traceback" not in rest, rest
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(port=70000), "port=70000 must be in"),
        (dict(port=-1), "port=-1 must be in"),
        (dict(threads=0), "threads=0 must be >= 1"),
        (dict(token=""), "token='' is empty"),
        (dict(max_message_mb=0.0), "max_message_mb=0.0 must be"),
    ],
)
def test_serve_arguments_are_checked(kw, msg):
    with pytest.raises(ValueError, match=msg):
        serve_cli.Args(run="r", **kw)


def test_serve_refuses_a_directory_that_is_no_run(tmp_path):
    with pytest.raises(ValueError, match="neither a run directory"):
        serve_cli.main(serve_cli.Args(run=tmp_path, port=0))


def test_port_in_use_is_named(tiny_run):
    server = PolicyServer.from_run(tiny_run)
    with serve_in_thread(server) as url:
        port = int(url.rsplit(":", 1)[1])
        with pytest.raises(OSError, match=f"cannot listen on 127.0.0.1:{port}"):
            with serve_in_thread(PolicyServer.from_run(tiny_run), port=port):
                pass
        with PolicyClient(url) as client:  # the first one is untouched
            assert client.reset(seed=4) == 4


def test_help_has_an_example(capsys):
    with pytest.raises(SystemExit):
        tyro.cli(serve_cli.Args, args=["--help"], prog="equimanip serve")
    out = capsys.readouterr().out
    assert "Example: equimanip serve --run runs/dp3" in out and "--token" in out


def test_ready_file_stdout_line_and_one_line_per_refused_handshake(tiny_run, tmp_path):
    """With --port 0 a supervisor learns the port from one JSON line on stdout, or from
    --ready-file (written atomically once listening, removed on a clean stop); a connection
    that is no websocket is one line on stderr (each printed a traceback)."""
    import json
    import socket
    import urllib.error
    import urllib.request

    from _doc_client import DocClient

    ready = tmp_path / "ready.json"
    ready.write_text("stale")  # an old server's file: removed before the new one loads
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop(TOKEN_ENV, None)
    cmd = [sys.executable, "-m", "equimanip.commands.serve", "--run", str(tiny_run), "--port", "0",
           "--ready-file", str(ready)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)  # fmt: skip
    try:
        out, err = _lines(proc.stdout), _lines(proc.stderr)
        line = json.loads(out.get(timeout=_GUARD_S))
        where = json.loads(ready.read_text())
        assert line == {"event": "listening", **where}
        assert where["host"] == "127.0.0.1" and where["pid"] == proc.pid
        assert where["url"] == f"ws://127.0.0.1:{where['port']}" and where["port"] > 0
        assert "on ws://127.0.0.1" in err.get(timeout=10)
        with pytest.raises(urllib.error.HTTPError, match="426"):  # plain HTTP: refused
            urllib.request.urlopen(f"http://127.0.0.1:{where['port']}/", timeout=10)
        socket.create_connection(("127.0.0.1", where["port"]), timeout=10).close()  # a scanner
        refused = [err.get(timeout=10) for _ in range(2)]
        for text in refused:
            assert "refused 127.0.0.1:" in text and "not a websocket handshake" in text, text
        assert "InvalidUpgrade" in refused[0] and "did not receive a valid HTTP" in refused[1]
        with DocClient(where["url"]) as c:  # and it serves
            assert c.reset(0)["seed"] == 0
            assert c.act({"agent_pos": np.zeros(13, np.float32)})["action"].shape == (10,)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=_GUARD_S) == 0
        rest = "".join(iter(lambda: err.get(timeout=5), "equimanip serve: stopped\n"))
        assert "Traceback" not in rest and rest.count("\n") == 0, rest
        assert out.empty() and not ready.exists()  # one stdout line; no stale address
    finally:
        proc.kill()
        proc.wait()


def test_ready_file_in_a_missing_folder_is_refused_before_loading(tmp_path):
    with pytest.raises(FileNotFoundError, match="ready_file: no such directory"):
        serve_cli.main(serve_cli.Args(run=tmp_path, port=0, ready_file=tmp_path / "no" / "r"))


def test_an_unusable_device_is_one_line_before_loading(tiny_run, capsys, monkeypatch):
    """`serve --device cuda` on a CPU-only torch: one line naming the device, exit 2 (it was
    an internal error: AssertionError, with a traceback)."""
    import torch

    from equimanip import cli

    monkeypatch.delenv("EQUIMANIP_DEBUG", raising=False)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert cli.main(["serve", "--run", str(tiny_run), "--port", "0", "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("equimanip serve: error: device='cuda': torch "), err
    assert "Traceback" not in err
