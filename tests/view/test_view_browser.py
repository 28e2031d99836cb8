"""In a real browser: headless Chromium (Debian's ``chromium``) opens the viewer's page and the
HTML export; the screenshots must show the (magenta) cloud, not only the page's panel.

Chromium draws WebGL in software (SwiftShader); the screenshot is taken after the page's
virtual time budget, once viser's client has connected and received the scene.
"""

import shutil
import subprocess

import numpy as np
import pytest
from _view_fakes import episodes
from PIL import Image

from equimanip.data import ReplayStore
from equimanip.view import episode_scene, export_html
from equimanip.view.server import EpisodeViewer

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)"
)
_GL = ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def _screenshot(url: str, out, tmp_path, budget_ms: int) -> np.ndarray:
    cmd = [
        CHROMIUM,
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        *_GL,
        f"--user-data-dir={tmp_path / 'profile'}",
        "--no-first-run",
        "--window-size=900,700",
        f"--virtual-time-budget={budget_ms}",
        f"--screenshot={out}",
        url,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=90)
    assert proc.returncode == 0 and out.exists(), proc.stderr[-2000:]
    with Image.open(out) as im:
        return np.asarray(im.convert("RGB"))


def _magenta_pixels(img: np.ndarray) -> int:
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return int(((r > 180) & (b > 180) & (g < 130) & (abs(r - b) < 60)).sum())


@pytest.fixture(scope="module")
def magenta_scene():
    eps, meta = episodes(1, length=6, n_points=256, rgb="magenta")
    return episode_scene(ReplayStore.from_episodes(eps, meta), 0)


def test_chromium_shows_the_viewers_cloud(tmp_path, magenta_scene):
    viewer = EpisodeViewer(magenta_scene, port=0, step=2, point_size=0.04)
    try:
        # the scene arrives over a websocket in real time while the page's virtual clock runs
        # ahead: on a loaded machine give the client more tries (a new browser each)
        for i, budget in enumerate((15000, 30000, 30000, 60000)):
            img = _screenshot(viewer.url, tmp_path / f"viewer{i}.png", tmp_path, budget)
            if _magenta_pixels(img) > 2000:
                break
    finally:
        viewer.close()
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50, "a blank page"
    n = _magenta_pixels(img)
    assert n > 2000, f"only {n} magenta pixels: the cloud is not drawn (see {tmp_path})"


def test_chromium_draws_the_html_export(tmp_path, magenta_scene):
    page = export_html(magenta_scene, tmp_path / "ep.html", steps=[0, 3])
    img = _screenshot(page.resolve().as_uri(), tmp_path / "html.png", tmp_path, 3000)
    n = _magenta_pixels(img)
    assert n > 2000, f"only {n} magenta pixels: the page's script did not draw the cloud"
