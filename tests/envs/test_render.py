"""`equimanip render`: a GIF of an expert rollout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from equimanip.commands.render import Args, main
from equimanip.envs.render import save_gif


def test_render_writes_gif(tmp_path: Path) -> None:
    out = tmp_path / "sub" / "x.gif"
    assert (
        main(
            Args(
                task="press_button",
                setting="se3",
                seed=2,
                out=out,
                width=64,
                height=48,
                max_steps=6,
            )
        )
        == 0
    )
    im = Image.open(out)
    assert im.size == (64, 48)
    assert im.n_frames == 7  # the reset frame + one per control step
    frames = []
    for i in range(im.n_frames):
        im.seek(i)
        frames.append(np.asarray(im.convert("RGB"), dtype=np.float64))
    assert frames[0].std() > 5.0  # a rendered scene, not a blank frame
    assert np.abs(frames[-1] - frames[0]).mean() > 0.1  # the gripper moved
    assert sorted(p.name for p in out.parent.iterdir()) == ["x.gif"]  # no temp file left


def test_save_gif_roundtrip(tmp_path: Path) -> None:
    frames = [np.full((20, 30, 3), v, np.uint8) for v in (0, 128, 255)]
    out = save_gif(frames, tmp_path / "g.gif", fps=5)
    im = Image.open(out)
    assert im.n_frames == 3 and im.size == (30, 20)
    assert im.info["duration"] == 200
    with pytest.raises(ValueError, match="frames is empty"):
        save_gif([], tmp_path / "e.gif")


def test_a_failed_gif_write_keeps_the_old_gif_and_leaves_no_temp_file(tmp_path, monkeypatch):
    out = save_gif([np.zeros((8, 8, 3), np.uint8)], tmp_path / "g.gif")
    before = out.read_bytes()

    def broken_save(self, fp, *args, **kwargs):
        Path(fp).write_bytes(b"GIF89a half a file")
        raise OSError("disk full")

    monkeypatch.setattr(Image.Image, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_gif([np.full((8, 8, 3), 200, np.uint8)] * 2, out)
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.gif"]


def test_bad_args(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="out must end in .gif"):
        Args(task="pick_place", out=tmp_path / "x.mp4")
    with pytest.raises(ValueError, match="policy"):
        Args(task="pick_place", out=tmp_path / "x.gif", policy=tmp_path)
    with pytest.raises(ValueError, match="task must be one of"):
        main(Args(task="nope", out=tmp_path / "x.gif"))
    with pytest.raises(ValueError, match="camera must be one of"):
        main(Args(task="pick_place", out=tmp_path / "x.gif", camera="nope", max_steps=1))
