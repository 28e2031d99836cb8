"""A canonical scene description and its MJCF, generated directly for a transformed scene.

Every scene is described once, in the canonical frame (metres, table top at z = 0, gravity -z),
as a tree of `Body` / `Geom` / `Joint` / `Camera` values. `to_xml(scene, g)` writes the MJCF of
the scene moved by g = (R, t, s) ∈ SIM(3):

- top-level bodies, cameras and lights: position p -> s R p + t, orientation Q -> R Q;
- nested bodies, geoms, sites, cameras: local positions × s, local orientations unchanged;
- every length × s: geom sizes, slide-joint ranges / spring references, solimp widths (geoms,
  joint limits, equality constraints), margins, torsional / rolling friction, actuator ranges;
  the mocap weld has constant impedance (d0 = dmax) and torquescale 1 (measured: exact);
- gravity -> s R g0 (or kept at g0 with `world_gravity`, the "tilt" setting); masses are always
  given explicitly (so they do not change with s), so the inertia of each body scales by s²;
- a slide actuator's gain and a slide joint's damping / stiffness are unchanged (force ∝ s,
  displacement ∝ s), a joint's dry friction (frictionloss, a force) × s; nothing in the suite
  uses a hinge (whose gains would scale by s²).

Only primitive geoms are allowed: box, capsule, sphere (cylinders break the symmetry at 1e-4 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

__all__ = [
    "Body",
    "Camera",
    "Geom",
    "Joint",
    "Scene",
    "Transform",
    "to_xml",
    "yaw_matrix",
    "look_at_xyaxes",
]

_PRIMITIVES = {"box", "capsule", "sphere"}

# Physics options (documented in docs / README): 10 Hz control, 20 substeps of 5 ms.
TIMESTEP = 0.005
SUBSTEPS = 20
# Default contact impedance width (metres, canonical); scaled by s in every scene.
SOLIMP_WIDTH = 0.001
# Dry joint friction: timeconst 2 timesteps, impedance 0.9999 (no distance enters: no width)
FRICTION_SOLREF = (0.01, 1.0)
FRICTION_SOLIMP = (0.9999, 0.9999, 0.001, 0.5, 2.0)


@dataclass(frozen=True)
class Transform:
    """A similarity g = (R (3, 3), t (3,), s) as float64 numpy; acts as x -> s R x + t."""

    R: np.ndarray
    t: np.ndarray
    s: float

    @staticmethod
    def identity() -> Transform:
        return Transform(np.eye(3), np.zeros(3), 1.0)

    def point(self, x: np.ndarray) -> np.ndarray:
        return self.s * (np.asarray(x) @ self.R.T) + self.t

    def inv_point(self, y: np.ndarray) -> np.ndarray:
        return ((np.asarray(y) - self.t) @ self.R) / self.s

    def rot(self, Q: np.ndarray) -> np.ndarray:
        return self.R @ Q

    def inv_rot(self, Q: np.ndarray) -> np.ndarray:
        return self.R.T @ Q


@dataclass
class Geom:
    type: str
    size: tuple
    pos: tuple = (0.0, 0.0, 0.0)
    rot: np.ndarray | None = None  # (3, 3) local orientation, None = identity
    rgba: tuple = (0.7, 0.7, 0.7, 1.0)
    mass: float = 0.0  # explicit mass (kg); 0 for static geoms
    friction: tuple = (1.0, 0.005, 0.0001)  # sliding, torsional (m), rolling (m)
    condim: int = 3
    name: str | None = None
    contype: int = 1
    conaffinity: int = 1

    def __post_init__(self) -> None:
        if self.type not in _PRIMITIVES:
            raise ValueError(f"geom type must be one of {sorted(_PRIMITIVES)}, got {self.type!r}")


@dataclass
class Joint:
    type: str  # "slide" (hinges are not used: see the module docstring)
    name: str
    axis: tuple = (0.0, 0.0, 1.0)
    range: tuple | None = None  # metres
    damping: float = 0.0
    stiffness: float = 0.0
    springref: float = 0.0  # metres
    armature: float = 0.0
    frictionloss: float = 0.0  # N, dry friction of the joint (× s under SIM(3): a force)

    def __post_init__(self) -> None:
        if self.type != "slide":
            raise ValueError(f"only slide joints are used, got {self.type!r}")


@dataclass
class Camera:
    name: str
    pos: tuple
    xyaxes: tuple  # 6 numbers, camera x and y axes in the parent frame
    fovy: float = 45.0


@dataclass
class Body:
    name: str
    pos: tuple = (0.0, 0.0, 0.0)
    rot: np.ndarray | None = None
    geoms: list = field(default_factory=list)
    joints: list = field(default_factory=list)
    children: list = field(default_factory=list)
    cameras: list = field(default_factory=list)
    free: bool = False
    mocap: bool = False
    gravcomp: float = 0.0


@dataclass
class Scene:
    """A canonical scene: top-level bodies, world cameras, equality welds, actuators."""

    bodies: list = field(default_factory=list)
    cameras: list = field(default_factory=list)
    welds: list = field(default_factory=list)  # (body1, body2)
    actuators: list = field(default_factory=list)  # (name, joint, kp, ctrlrange (m))
    extra_contacts_exclude: list = field(default_factory=list)  # (body1, body2)


def yaw_matrix(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> tuple:
    """MuJoCo camera axes (x right, y up, looking along -z) for a camera at pos facing target."""
    pos, target, up = (np.asarray(v, dtype=float) for v in (pos, target, up))
    fwd = target - pos
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return tuple(x) + tuple(y)


def _f(x) -> str:
    return " ".join(repr(float(v)) for v in np.ravel(x))


def _quat(Q: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(Q, dtype=np.float64).ravel())
    return q


def _geom_xml(gm: Geom, s: float) -> str:
    size = np.asarray(gm.size, dtype=float) * s
    fr = (gm.friction[0], gm.friction[1] * s, gm.friction[2] * s)
    attrs = [
        f'type="{gm.type}"',
        f'size="{_f(size)}"',
        f'pos="{_f(np.asarray(gm.pos) * s)}"',
        f'rgba="{_f(gm.rgba)}"',
        f'friction="{_f(fr)}"',
        f'condim="{gm.condim}"',
        f'contype="{gm.contype}"',
        f'conaffinity="{gm.conaffinity}"',
    ]
    if gm.rot is not None:
        attrs.append(f'quat="{_f(_quat(gm.rot))}"')
    if gm.mass > 0:
        attrs.append(f'mass="{_f(gm.mass)}"')
    else:
        attrs.append('mass="0"')
    if gm.name:
        attrs.append(f'name="{gm.name}"')
    return "<geom " + " ".join(attrs) + "/>"


def _joint_xml(j: Joint, s: float) -> str:
    attrs = [
        f'name="{j.name}"',
        'type="slide"',
        f'axis="{_f(j.axis)}"',
        f'damping="{_f(j.damping)}"',
        f'stiffness="{_f(j.stiffness)}"',
        f'springref="{_f(j.springref * s)}"',
        f'armature="{_f(j.armature)}"',
    ]
    if j.frictionloss:
        # near-hard dry friction: with the default soft one (solref 0.02 s, impedance 0.9) a
        # drawer held by 2 N crept 5 cm in 10 s at a 30° tilt; this holds it to 1e-4 m
        attrs.append(
            f'frictionloss="{_f(j.frictionloss * s)}" '
            f'solreffriction="{_f(FRICTION_SOLREF)}" solimpfriction="{_f(FRICTION_SOLIMP)}"'
        )
    if j.range is not None:
        attrs.append(f'range="{_f(np.asarray(j.range) * s)}" limited="true"')
    return "<joint " + " ".join(attrs) + "/>"


def _camera_xml(c: Camera, pos: np.ndarray, xyaxes: np.ndarray) -> str:
    return f'<camera name="{c.name}" pos="{_f(pos)}" xyaxes="{_f(xyaxes)}" fovy="{_f(c.fovy)}"/>'


def _body_xml(b: Body, g: Transform, top: bool) -> list[str]:
    s = g.s
    Q = np.eye(3) if b.rot is None else np.asarray(b.rot, dtype=float)
    if top:
        pos, Q = g.point(np.asarray(b.pos, dtype=float)), g.R @ Q
    else:
        pos = np.asarray(b.pos, dtype=float) * s
    attrs = f'name="{b.name}" pos="{_f(pos)}" quat="{_f(_quat(Q))}"'
    if b.mocap:
        attrs += ' mocap="true"'
    if b.gravcomp:
        attrs += f' gravcomp="{_f(b.gravcomp)}"'
    out = [f"<body {attrs}>"]
    if b.free:
        out.append(f'<freejoint name="{b.name}_free"/>')
    out += [_joint_xml(j, s) for j in b.joints]
    out += [_geom_xml(gm, s) for gm in b.geoms]
    for c in b.cameras:
        out.append(_camera_xml(c, np.asarray(c.pos) * s, np.asarray(c.xyaxes)))
    for ch in b.children:
        out += _body_xml(ch, g, top=False)
    out.append("</body>")
    return out


def to_xml(
    scene: Scene, g: Transform, *, name: str = "equimanip", world_gravity: bool = False
) -> str:
    """MJCF text of `scene` moved by g (see the module docstring for what is scaled).

    world_gravity: keep gravity at world -z, 9.81 m/s² (the "tilt" setting: the workspace moves,
    the world's gravity does not), instead of moving it with the scene (s R g0)."""
    s = g.s
    g0 = np.array([0.0, 0.0, -9.81])
    grav = g0 if world_gravity else g.R @ g0 * s
    w = SOLIMP_WIDTH * s
    lines = [
        f'<mujoco model="{name}">',
        '<compiler angle="radian" autolimits="true" inertiafromgeom="true"/>',
        f'<option timestep="{TIMESTEP}" gravity="{_f(grav)}" cone="elliptic" impratio="10" '
        'integrator="implicitfast" solver="Newton" tolerance="1e-15" ls_tolerance="1e-15" '
        'iterations="500" ls_iterations="100"/>',
        '<size memory="8M"/>',
        '<visual><global offwidth="256" offheight="256"/></visual>',
        "<default>",
        f'<geom solimp="0.9 0.95 {_f(w)} 0.5 2" margin="0" gap="0" solref="0.02 1"/>',
        f'<joint solimplimit="0.9 0.95 {_f(w)} 0.5 2"/>',
        f'<equality solimp="0.95 0.95 {_f(w)} 0.5 2"/>',
        "</default>",
        "<worldbody>",
    ]
    light_pos = g.point(np.array([0.0, 0.0, 2.0]))
    light_dir = g.R @ np.array([0.0, 0.0, -1.0])
    lines.append(f'<light pos="{_f(light_pos)}" dir="{_f(light_dir)}" directional="true"/>')
    for c in scene.cameras:
        x = g.R @ np.asarray(c.xyaxes[:3])
        y = g.R @ np.asarray(c.xyaxes[3:])
        lines.append(
            _camera_xml(c, g.point(np.asarray(c.pos, dtype=float)), np.concatenate([x, y]))
        )
    for b in scene.bodies:
        lines += _body_xml(b, g, top=True)
    lines.append("</worldbody>")
    if scene.welds:
        lines.append("<equality>")
        for b1, b2 in scene.welds:
            # constant impedance (d0 = dmax): the width, which would mix metres and radians in a
            # weld, has no effect. torquescale stays 1: scaling it by s (as its unit, a length,
            # suggests) was measured to break SIM(3) at 1e-5 m; 1 gives 1e-12 m (s = 0.5).
            lines.append(
                f'<weld body1="{b1}" body2="{b2}" relpose="0 0 0 1 0 0 0" '
                'torquescale="1" solref="0.02 1"/>'
            )
        lines.append("</equality>")
    if scene.extra_contacts_exclude:
        lines.append("<contact>")
        for b1, b2 in scene.extra_contacts_exclude:
            lines.append(f'<exclude body1="{b1}" body2="{b2}"/>')
        lines.append("</contact>")
    if scene.actuators:
        lines.append("<actuator>")
        for nm, joint, kp, cr in scene.actuators:
            lines.append(
                f'<position name="{nm}" joint="{joint}" kp="{_f(kp)}" '
                f'ctrlrange="{_f(np.asarray(cr) * s)}"/>'
            )
        lines.append("</actuator>")
    lines.append("</mujoco>")
    return "\n".join(lines)
