"""Static exports: a valid PNG showing the cloud, a self-contained HTML page with the data, and
no partial or lost file when a write fails."""

import base64
import json
import re

import numpy as np
import pytest
from _view_fakes import episodes
from PIL import Image

from equimanip.data import ReplayStore
from equimanip.view import episode_scene, export_html, export_png, export_scene
from equimanip.view import export as export_mod


@pytest.fixture(scope="module")
def magenta_scene():
    eps, meta = episodes(1, length=8, n_points=96, rgb="magenta")
    return episode_scene(ReplayStore.from_episodes(eps, meta), 0)


class _Chunks:
    """A predictions callable: the demo's next actions shifted up 5 cm; records its calls."""

    kind, horizon, action_start = "chunk", 4, 1

    def __init__(self, scene):
        self.scene, self.calls = scene, []

    def __call__(self, step):
        self.calls.append(step)
        idx = np.clip(np.arange(step - 1, step + 3), 0, self.scene.n_steps - 1)
        out = np.zeros((4, 10))
        out[:, :3] = self.scene.action_pos[idx] + [0, 0, 0.05]
        out[:, 3:9] = [1, 0, 0, 0, 1, 0]
        return out


def _magenta_pixels(img: np.ndarray) -> int:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return int(((r > 180) & (b > 180) & (g < 120)).sum())


def test_png_is_valid_and_shows_the_cloud(tmp_path, magenta_scene):
    preds = _Chunks(magenta_scene)
    out = export_png(magenta_scene, tmp_path / "ep.png", steps=[0, 4, 7], predictions=preds)
    with Image.open(out) as im:
        assert im.format == "PNG"
        img = np.asarray(im.convert("RGB"))
    assert img.shape[1] > 2 * img.shape[0]  # three panels side by side
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50  # not a blank page
    assert _magenta_pixels(img) > 300, "the magenta cloud is not drawn"
    assert preds.calls == [0, 4, 7]  # one prediction per panel, nothing more
    assert [p.name for p in tmp_path.iterdir()] == ["ep.png"]  # no temporary file left


def test_html_is_self_contained_and_embeds_the_steps(tmp_path, magenta_scene):
    preds = _Chunks(magenta_scene)
    out = export_html(magenta_scene, tmp_path / "ep.html", steps=[1, 5], predictions=preds)
    page = out.read_text()
    assert page.startswith("<!doctype html>") and "<canvas" in page
    assert not re.search(r"https?:|src=|<link", page), "the page must open offline"
    blob = re.search(r'<script id="data" type="application/json">(.*?)</script>', page, re.S)
    data = json.loads(blob.group(1))
    assert data["steps"] == [1, 5] and data["n_points"] == 96
    pts = np.frombuffer(base64.b64decode(data["points"]), "<f4").reshape(2, 96, 3)
    np.testing.assert_array_equal(pts, magenta_scene.points[[1, 5]])
    cols = np.frombuffer(base64.b64decode(data["colors"]), np.uint8).reshape(2, 96, 3)
    np.testing.assert_array_equal(cols, magenta_scene.colors[[1, 5]])
    # the chunk from its action_start on (the action at the step itself), orange
    np.testing.assert_allclose(data["pred"][1], preds(5)[1:, :3])
    np.testing.assert_allclose(data["gripper"][0][0], magenta_scene.gripper_pos[1])


def test_html_of_every_step_by_default_and_an_instruction_is_escaped(tmp_path):
    eps, meta = episodes(1, length=6, n_points=16)
    meta["instructions"] = ["lift </script><b>it</b>"]
    scene = episode_scene(ReplayStore.from_episodes(eps, meta), 0)
    page = export_scene(scene, tmp_path / "ep.htm").read_text()
    assert page.count("</script>") == 2  # the data and the code: the instruction cannot close one
    blob = re.search(r'<script id="data" type="application/json">(.*?)</script>', page, re.S)
    data = json.loads(blob.group(1))
    assert data["steps"] == list(range(6)) and data["instruction"] == meta["instructions"][0]


@pytest.mark.parametrize("name", ["ep.png", "ep.html"])
def test_a_failed_write_keeps_the_old_file_and_no_partial_one(
    tmp_path, magenta_scene, monkeypatch, name
):
    path = tmp_path / name
    path.write_bytes(b"the previous export")

    def disk_full(src, dst):
        raise OSError(28, "No space left on device", str(dst))

    monkeypatch.setattr(export_mod.os, "replace", disk_full)
    with pytest.raises(OSError, match="No space left"):
        export_scene(magenta_scene, path, steps=[0])
    assert path.read_bytes() == b"the previous export"
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]


def test_a_failed_prediction_writes_nothing(tmp_path, magenta_scene):
    def broken(step):
        raise ValueError("policy needs key 'wrist_rgb'")

    for name in ("ep.png", "ep.html"):
        with pytest.raises(ValueError, match="wrist_rgb"):
            export_scene(magenta_scene, tmp_path / name, predictions=broken)
    assert list(tmp_path.iterdir()) == []


def test_bad_export_paths_and_steps_are_named(tmp_path, magenta_scene):
    with pytest.raises(ValueError, match=r"path='.*ep\.jpg' must end in one of"):
        export_scene(magenta_scene, tmp_path / "ep.jpg")
    with pytest.raises(ValueError, match=r"directory '.*no_dir' does not exist"):
        export_scene(magenta_scene, tmp_path / "no_dir" / "ep.png")
    (tmp_path / "d.html").mkdir()
    with pytest.raises(ValueError, match=r"d\.html' is a directory"):
        export_scene(magenta_scene, tmp_path / "d.html")
    with pytest.raises(ValueError, match=r"step=8 is out of range"):
        export_scene(magenta_scene, tmp_path / "ep.png", steps=[0, 8])
    with pytest.raises(ValueError, match=r"steps=\(\) is empty"):
        export_scene(magenta_scene, tmp_path / "ep.html", steps=())
