"""`equimanip render`: a GIF of a scripted-expert rollout, for people who would rather look.

The frames come from one of the scene's cameras (default ``front``; the scene cameras move with
the scene, so in ``se3`` / ``sim3`` the view is that of the canonical scene, while gravity and
the table are where g put them), rendered through ``mujoco.Renderer`` (needs GL: MUJOCO_GL=egl).
One frame per control step (10 Hz), played back at ``fps``; the instruction, step and success
flag are written in the top-left corner (``equimanip.envs.render``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ._common import note, pick

__all__ = ["Args", "main"]


@dataclass(kw_only=True)
class Args:
    """Render an expert rollout to a GIF."""

    task: str  # task name (see equimanip.envs.TASKS)
    setting: str = "canonical"  # canonical | se3 | sim3
    seed: int = 0  # episode seed
    out: Path = Path("rollout.gif")  # output *.gif
    camera: str = "front"  # a camera of the model: front | left | right | wrist
    width: int = 256  # frame width (pixels)
    height: int = 256  # frame height (pixels)
    fps: float = 10.0  # playback rate (the control rate is 10 Hz)
    max_steps: int | None = None  # stop after this many control steps (default: the task's)
    noise: float = 0.0  # expert waypoint noise (canonical metres)
    caption: bool = True  # write instruction / step / success on the frames
    policy: Path | None = None  # a policy run directory (not supported yet)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.out.suffix.lower() != ".gif":
            raise ValueError(f"out must end in .gif, got {str(self.out)!r}")
        if self.width < 16 or self.height < 16:
            raise ValueError(f"width and height must be >= 16, got {self.width=}, {self.height=}")
        if self.fps <= 0:
            raise ValueError(f"fps must be > 0, got {self.fps=}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed=}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps=}")
        if self.noise < 0:
            raise ValueError(f"noise must be >= 0, got {self.noise=}")
        if self.policy is not None:
            raise ValueError(
                f"policy={str(self.policy)!r}: rendering a policy rollout is not supported yet; "
                "render the expert (no policy)"
            )


def main(args: Args) -> int:
    """Write the GIF; returns 0 (the expert's success is printed)."""
    from equimanip.envs import make
    from equimanip.envs.render import rollout_frames, save_gif

    env = make(args.task, setting=args.setting, seed=args.seed, obs_mode="state")
    try:
        frames, ok = rollout_frames(
            env,
            args.seed,
            **pick(args, "camera", "width", "height", "max_steps", "noise", "caption"),
        )
    finally:
        env.close()
    save_gif(frames, args.out, args.fps)
    note(
        "render",
        f"{len(frames)} frames of {args.task}/{args.setting} seed {args.seed} "
        f"({'success' if ok else 'no success'}) -> {str(args.out)!r}",
    )
    return 0
