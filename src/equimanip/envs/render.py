"""GIFs of rollouts (``equimanip render``, whose arguments are ``equimanip.commands.render``).

The frames come from one of the scene's cameras (default ``front``; the scene cameras move with
the scene, so in ``se3`` / ``sim3`` the view is that of the canonical scene, while gravity and
the table are where g put them), rendered through ``mujoco.Renderer`` (needs GL: MUJOCO_GL=egl).
One frame per control step (10 Hz), played back at ``fps``; the instruction, step and success
flag are written in the top-left corner.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = ["record_rollout", "rollout_frames", "save_gif"]


def _caption(frame: np.ndarray, lines: list[str]) -> np.ndarray:
    from PIL import Image, ImageDraw

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img)
    y = 2
    for line in lines:
        draw.text((4, y), line, fill=(0, 0, 0))
        draw.text((3, y - 1), line, fill=(255, 255, 255))
        y += 11
    return np.asarray(img)


def rollout_frames(
    env,
    seed: int,
    *,
    camera: str = "front",
    width: int = 256,
    height: int = 256,
    max_steps: int | None = None,
    noise: float = 0.0,
    caption: bool = True,
) -> tuple[list[np.ndarray], bool]:
    """Roll out the expert from ``env.reset(seed=seed)``; frames (h, w, 3) uint8 and success.

    The first frame shows the state after reset, then one frame after each control step.
    """
    u = env.unwrapped
    if camera not in u.camera_names:
        raise ValueError(f"camera must be one of {u.camera_names}, got {camera!r}")
    obs, _ = env.reset(seed=seed)
    expert = u.expert(noise=noise, seed=seed)
    limit = max_steps or u.max_steps

    def frame(t: int) -> np.ndarray:
        f = u.render(camera=camera, width=width, height=height)
        if caption:
            ok = "  success" if u.is_success() else ""
            f = _caption(f, [u.instruction, f"{u.task.name} / {u.setting}  step {t}{ok}"])
        return f

    frames = [frame(0)]
    for t in range(1, limit + 1):
        obs, _, terminated, truncated, _ = env.step(expert.act(obs))
        frames.append(frame(t))
        if terminated or truncated or expert.done:
            break
    return frames, u.is_success()


def record_rollout(
    env,
    seed: int,
    act: Callable[[dict], np.ndarray],
    *,
    camera: str = "front",
    width: int = 256,
    height: int = 256,
    max_steps: int | None = None,
    caption: bool = True,
    label: str | None = None,
) -> tuple[list[np.ndarray], bool]:
    """Roll out any action source from ``env.reset(seed=seed)``; frames (h, w, 3) uint8 and
    the task's success at the end.

    act(obs) -> action (10,), world frame: a policy's rollout controller (``ctrl.act``, reset
    by the caller), a stub. The episode ends when the env terminates (success) or truncates
    (its time limit), or after ``max_steps`` control steps. The first frame shows the state
    after reset, then one frame after each step; ``label`` is written above the caption.
    """
    u = env.unwrapped
    if camera not in u.camera_names:
        raise ValueError(f"camera must be one of {u.camera_names}, got {camera!r}")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps=}")
    obs, _ = env.reset(seed=seed)
    head = [label] if label else []

    def frame(t: int) -> np.ndarray:
        f = u.render(camera=camera, width=width, height=height)
        if caption:
            ok = "  success" if u.is_success() else ""
            lines = [*head, u.instruction, f"{u.task.name} / {u.setting}  step {t}{ok}"]
            f = _caption(f, lines)
        return f

    frames = [frame(0)]
    t = 0
    while max_steps is None or t < max_steps:
        obs, _, terminated, truncated, _ = env.step(act(obs))
        t += 1
        frames.append(frame(t))
        if terminated or truncated:
            break
    return frames, bool(u.is_success())


def save_gif(frames: list[np.ndarray], out: Path, fps: float = 10.0) -> Path:
    """Write frames (h, w, 3) uint8 as a looping GIF (temporary file, then rename)."""
    from PIL import Image

    if not frames:
        raise ValueError("frames is empty")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # a name of this process's own: two renders of one GIF never write into one temp file
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    imgs = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    try:
        imgs[0].save(
            tmp,
            format="GIF",
            save_all=True,
            append_images=imgs[1:],
            duration=int(round(1000.0 / fps)),
            loop=0,
            optimize=False,
        )
        tmp.replace(out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return out
