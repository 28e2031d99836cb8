"""equimanip.envs: a MuJoCo task suite whose scene symmetry (SE(3), SIM(3)) is exact.

`make(task, setting="canonical", seed=0, transform=None, **kw)` builds an `EquiManipEnv`
(gymnasium). See `base.py` for frames, actions and observations, `_mjcf.py` for what is
transformed and scaled, `tasks.py` for the tasks, `verify.py` for the symmetry and success checks.
"""

from __future__ import annotations

from ..geometry import Sim3
from ._scene import COLORS
from .base import OBS_MODES, SETTINGS, EquiManipEnv, sample_transform
from .expert import Waypoint, WaypointExpert
from .tasks import TASKS, Task

__all__ = [
    "COLORS",
    "EquiManipEnv",
    "OBS_MODES",
    "SETTINGS",
    "TASKS",
    "Task",
    "Waypoint",
    "WaypointExpert",
    "make",
    "sample_transform",
]


def make(
    task: str, setting: str = "canonical", seed: int = 0, transform: Sim3 | None = None, **kw
) -> EquiManipEnv:
    """Build a task environment.

    task: a name in TASKS; setting: "canonical" | "se3" | "sim3" (the scene transform drawn per
    seed: identity; uniform rotation + translation in [-1, 1]^3 m; plus log-uniform scale in
    [0.5, 2]); transform: an explicit Sim3 element that replaces the drawn one for every reset.
    kw: obs_mode ("state" | "pc" | "rgb" | "full"), n_points, max_steps, table_points (False:
    crop the cloud above the table top, leaving objects, fixtures and gripper), gripper_points
    (False: drop the gripper's own points from the cloud), point_rgb (True: also observe
    ``point_rgb``, each cloud point's colour in [0, 1]).
    The environment is ready after construction; `reset(seed=k)` rebuilds it for seed k.
    """
    if task not in TASKS:
        raise ValueError(f"task must be one of {sorted(TASKS)}, got {task!r}")
    if setting not in SETTINGS:
        raise ValueError(f"setting must be one of {SETTINGS}, got {setting!r}")
    return EquiManipEnv(TASKS[task](), setting=setting, seed=seed, transform=transform, **kw)
