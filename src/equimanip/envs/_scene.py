"""Shared scene parts in the canonical frame: table, floating gripper, fixed cameras.

Gripper (canonical, its own frame): origin at the tool centre point (TCP) between the finger
tips, local +z = approach direction (palm -> finger tips), fingers slide along local ±y.
It is a free body with gravity compensation, welded to a mocap body that the action moves
(`mocap weld`): the weld uses constant impedance (solimp d0 = dmax, so its width — which
would mix metres and radians — has no effect) and torquescale = 1 at every scale (scaling it by s
was measured to break SIM(3) at 1e-5 m); tested under SIM(3) in tests/envs/test_symmetry.py.
Each finger is a slide joint with a position actuator (kp = 100 N/m, unchanged under scaling;
opening range 0..0.04 m per finger, × s).
"""

from __future__ import annotations

import math

import numpy as np

from ._mjcf import Body, Camera, Geom, Joint, Scene, look_at_xyaxes

__all__ = [
    "FINGER_MAX",
    "GRIPPER_START_POS",
    "GRIPPER_START_ROT",
    "TOP_DOWN",
    "base_scene",
    "WORKSPACE_LO",
    "WORKSPACE_HI",
    "COLORS",
]

FINGER_MAX = 0.04  # m, per finger (canonical)
FINGER_KP = 100.0
TOP_DOWN = np.diag([1.0, -1.0, -1.0])  # gripper rotation pointing down (canonical)
GRIPPER_START_POS = np.array([0.0, 0.0, 0.3])
GRIPPER_START_ROT = TOP_DOWN
# Canonical crop box. It keeps the table top (z = 0): the table moves with the scene, so its
# points make the scene's pose (the "up" direction) observable under SE(3) / SIM(3).
WORKSPACE_LO = np.array([-0.45, -0.45, -0.01])
WORKSPACE_HI = np.array([0.45, 0.45, 0.6])
# With table_points=False the crop starts just above the table top (z = 0): the cloud holds the
# objects, fixtures and gripper only, like the segmented clouds of EquiBot and DP3. The scene's
# pose stays observable through the gripper's pose, which moves with the scene.
ABOVE_TABLE_Z = 0.002
CAMERA_NAMES = ("front", "left", "right")

COLORS = {
    "red": (0.85, 0.15, 0.15, 1.0),
    "green": (0.15, 0.7, 0.2, 1.0),
    "blue": (0.15, 0.3, 0.85, 1.0),
    "yellow": (0.9, 0.8, 0.1, 1.0),
}

_FINGER_RGBA = (0.3, 0.3, 0.3, 1.0)


def _gripper() -> list[Body]:
    fingers = []
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        fingers.append(
            Body(
                name=f"finger_{side}",
                pos=(0.0, sgn * 0.006, -0.02),
                gravcomp=1.0,
                joints=[
                    Joint(
                        "slide",
                        f"finger_{side}",
                        axis=(0.0, sgn, 0.0),
                        range=(-0.005, FINGER_MAX + 0.005),  # targets never at a limit
                        damping=2.0,
                    )
                ],
                geoms=[
                    Geom(
                        "box",
                        (0.008, 0.006, 0.025),
                        rgba=_FINGER_RGBA,
                        mass=0.05,
                        friction=(1.5, 0.005, 0.0001),
                        condim=4,
                        name=f"finger_{side}",
                    )
                ],
            )
        )
    wrist = Camera(
        "wrist",
        pos=(0.05, 0.0, -0.07),
        xyaxes=look_at_xyaxes((0.05, 0.0, -0.07), (0.0, 0.0, 0.04), up=(1.0, 0.0, 0.0)),
    )
    gripper = Body(
        name="gripper",
        pos=tuple(GRIPPER_START_POS),
        rot=GRIPPER_START_ROT,
        free=True,
        gravcomp=1.0,
        geoms=[
            Geom(
                "box",
                (0.015, 0.05, 0.01),
                pos=(0.0, 0.0, -0.055),
                rgba=(0.2, 0.2, 0.25, 1),
                mass=0.3,
                name="palm",
            ),
            Geom(
                "capsule",
                (0.012, 0.02),
                pos=(0.0, 0.0, -0.085),
                rgba=(0.2, 0.2, 0.25, 1),
                mass=0.1,
                name="wrist_link",
            ),
        ],
        children=fingers,
        cameras=[wrist],
    )
    mocap = Body(name="mocap", pos=tuple(GRIPPER_START_POS), rot=GRIPPER_START_ROT, mocap=True)
    return [mocap, gripper]


def _cameras() -> list[Camera]:
    """Three depth cameras at 120° around the table, 0.65 m out, 0.6 m up, facing its centre."""
    cams = []
    for name, az in zip(CAMERA_NAMES, (0.0, 2 * math.pi / 3, -2 * math.pi / 3)):
        pos = (0.65 * math.cos(az), 0.65 * math.sin(az), 0.6)
        cams.append(Camera(name, pos, look_at_xyaxes(pos, (0.0, 0.0, 0.0)), fovy=55.0))
    return cams


def base_scene() -> Scene:
    """Table (top at z = 0), gripper, mocap target and 3 fixed depth cameras (canonical)."""
    table = Body(
        name="table",
        geoms=[
            Geom(
                "box",
                (0.45, 0.45, 0.025),
                pos=(0.0, 0.0, -0.025),
                rgba=(0.55, 0.45, 0.35, 1.0),
                name="table",
            )
        ],
    )
    sc = Scene(bodies=[table, *_gripper()], cameras=_cameras(), welds=[("mocap", "gripper")])
    sc.actuators = [
        ("finger_left", "finger_left", FINGER_KP, (0.0, FINGER_MAX)),
        ("finger_right", "finger_right", FINGER_KP, (0.0, FINGER_MAX)),
    ]
    # The fingers never touch each other (closed on nothing they would rest face to face at
    # distance 0, a degenerate contact whose existence rounding decides).
    sc.extra_contacts_exclude = [
        ("gripper", "finger_left"),
        ("gripper", "finger_right"),
        ("finger_left", "finger_right"),
    ]
    return sc
