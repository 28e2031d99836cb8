"""equimanip.envs: a MuJoCo task suite whose scene symmetry (SE(3), SIM(3)) is exact.

`make(task, setting="canonical", seed=0, transform=None, **kw)` builds an `EquiManipEnv`
(gymnasium). See `base.py` for frames, actions and observations, `_mjcf.py` for what is
transformed and scaled, `tasks.py` for the tasks, `verify.py` for the symmetry and success checks.
"""

from __future__ import annotations

from ..geometry import Sim3
from ._scene import COLORS
from .base import (
    OBS_MODES,
    SETTINGS,
    TILT_MAX_DEG,
    EquiManipEnv,
    Setting,
    check_setting,
    invalid_settings,
    parse_setting,
    sample_transform,
)
from .expert import Waypoint, WaypointExpert
from .tasks import TASKS, Task

__all__ = [
    "COLORS",
    "EquiManipEnv",
    "OBS_MODES",
    "SETTINGS",
    "Setting",
    "TASKS",
    "TILT_MAX_DEG",
    "Task",
    "Waypoint",
    "WaypointExpert",
    "check_setting",
    "invalid_settings",
    "make",
    "parse_setting",
    "sample_transform",
]


def make(
    task: str, setting: str = "canonical", seed: int = 0, transform: Sim3 | None = None, **kw
) -> EquiManipEnv:
    """Build a task environment.

    task: a name in TASKS; setting: "canonical" | "se3" | "sim3" | "tilt" | "tilt:DEG" (the scene
    transform drawn per seed: identity; uniform rotation + translation in [-1, 1]^3 m, gravity
    turned with the scene; plus log-uniform scale in [0.5, 2]; a rotation tilting the table by up
    to TILT_MAX_DEG (or exactly DEG) degrees, any yaw, translation as se3, gravity kept world -z:
    see `parse_setting`); transform: an explicit Sim3 element that replaces the drawn one for
    every reset.
    kw: obs_mode ("state" | "pc" | "rgb" | "full"), n_points, max_steps, table_points (False:
    crop the cloud above the table top, leaving objects, fixtures and gripper), gripper_points
    (False: drop the gripper's own points from the cloud), point_rgb (True: also observe
    ``point_rgb``, each cloud point's colour in [0, 1]), gravity_obs ("world": the ``gravity``
    observation is the physical gravity's direction; "workspace": the workspace's own down axis
    g·(-z), as a robot mounted on the workspace knows it from its base frame; the two differ only
    in "tilt").
    The environment is ready after construction; `reset(seed=k)` rebuilds it for seed k.
    """
    if task not in TASKS:
        raise ValueError(f"task must be one of {sorted(TASKS)}, got {task!r}")
    check_setting(setting)
    return EquiManipEnv(TASKS[task](), setting=setting, seed=seed, transform=transform, **kw)
