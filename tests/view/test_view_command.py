"""`equimanip view` as a user runs it: --help with an example, bad input refused with the value
named (exit 2), exports, and a served page that stops cleanly on SIGTERM."""

import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import urllib.request

import pytest
from _view_fakes import episodes, write
from PIL import Image

from equimanip import cli


def _run(capsys, *argv) -> tuple[int, str]:
    code = cli.main(["view", *map(str, argv)])
    return code, capsys.readouterr().err


def test_help_has_an_example(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["view", "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert "Example: equimanip view demos.zarr" in out
    for flag in ("--run", "--episode", "--step", "--host", "--port", "--export"):
        assert flag in out


def test_view_is_listed_in_the_usage(capsys):
    assert cli.main(["--help"]) == 0
    assert re.search(r"^\s+view\s+3-D viewer", capsys.readouterr().out, re.M)


def test_bad_input_is_refused_naming_the_value(capsys, tmp_path, store_path):
    code, err = _run(capsys, tmp_path / "missing.zarr")
    assert code == 2 and "missing.zarr" in err and "does not exist" in err, err
    code, err = _run(capsys, store_path, "--episode", 5)
    assert code == 2 and "episode=5 is out of range" in err, err
    code, err = _run(capsys, store_path, "--step", 40)
    assert code == 2 and "step=40 is out of range" in err, err
    eps, meta = episodes(1)
    for ep in eps:
        del ep["point_cloud"], ep["point_rgb"]
    code, err = _run(capsys, write(tmp_path / "state.zarr", eps, meta))
    assert code == 2 and "state.zarr" in err and "no data/point_cloud" in err, err
    code, err = _run(
        capsys, store_path, "--run", tmp_path / "no_run", "--export", tmp_path / "x.png"
    )
    assert code == 2 and "no_run" in err, err
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--export", "out.jpg"], "export='out.jpg' must end in one of"),
        (["--episode", "-1"], "episode=-1 must be >= 0"),
        (["--port", "70000"], "port=70000 must be in"),
        (["--steps", "1", "2"], "is for --export"),
        (["--point-size", "0"], "point_size=0.0 must be > 0"),
    ],
)
def test_bad_arguments_are_refused_before_opening(capsys, store_path, argv, message):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["view", str(store_path), *argv])
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_export_png_and_html_with_a_run(capsys, tmp_path, store_path, tiny_run):
    code, err = _run(capsys, store_path, "--episode", 1, "--export", tmp_path / "ep.png")
    assert code == 0 and "wrote" in err, err
    with Image.open(tmp_path / "ep.png") as im:
        assert im.format == "PNG" and im.size[0] > 1000
    out = tmp_path / "ep.html"
    code, err = _run(capsys, store_path, "--run", tiny_run, "--export", out, "--steps", 0, 6)
    assert code == 0, err
    blob = re.search(r'type="application/json">(.*?)</script>', out.read_text(), re.S)
    data = json.loads(blob.group(1))
    assert data["steps"] == [0, 6] and len(data["pred"]) == 2 and len(data["pred"][0]) >= 2


def _lines(stream) -> queue.Queue:
    q: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [q.put(x) for x in stream], daemon=True).start()
    return q


def test_the_served_page_answers_and_sigterm_stops_it(store_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "equimanip", "view", str(store_path), "--port", "0"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    try:
        first = _lines(proc.stderr).get(timeout=120)
        url = re.search(r"on (http://127\.0\.0\.1:\d+/)", first)
        assert url and "episode 0" in first and "12 steps" in first, first
        page = urllib.request.urlopen(url.group(1), timeout=30).read().decode()
        assert "<title>Viser</title>" in page
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
        assert "viser" not in proc.stdout.read()  # its banner is replaced by our one line
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
