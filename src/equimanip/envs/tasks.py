"""The six tasks: scene parts (canonical frame), instruction, success detector, expert plan.

Every quantity here is canonical (table top at z = 0, metres); the environment moves the whole
scene by g and maps the expert's plan by g. Variation per seed: object x, y, yaw, colours,
targets, slope angle. Each task's instruction names its target (a colour, or the fixture).
"""

from __future__ import annotations

import math

import numpy as np

from ._mjcf import Body, Geom, Joint, Scene, rot_y, yaw_matrix
from ._scene import COLORS, TOP_DOWN
from .expert import Waypoint

__all__ = [
    "TASKS",
    "Task",
    "PickPlace",
    "StackBlocks",
    "PegInsert",
    "PressButton",
    "OpenDrawer",
    "SlopeStore",
]

BLOCK = 0.02  # block half size (m)
BLOCK_MASS = 0.05
# Free objects start DROP above their support: a box face exactly on another (distance 0) is a
# degenerate contact whose existence rounding decides, which was measured to break the
# symmetry at 1e-4 m on the slope; 1 mm above gives 1e-10 m.
DROP = 0.001


def down(yaw: float) -> np.ndarray:
    """Top-down gripper rotation with the given yaw (canonical)."""
    return yaw_matrix(yaw) @ TOP_DOWN


def _yaw_of(R: np.ndarray) -> float:
    return math.atan2(R[1, 0], R[0, 0])


def _square_yaw(yaw: float, near: float = 0.0) -> float:
    """yaw + k·π/2 closest to `near` (a square's symmetry)."""
    k = round((near - yaw) / (math.pi / 2))
    return yaw + k * math.pi / 2


def _block(name: str, xy, yaw: float, color: str, half=(BLOCK, BLOCK, BLOCK)) -> Body:
    return Body(
        name=name,
        pos=(xy[0], xy[1], half[2] + DROP),
        rot=yaw_matrix(yaw),
        free=True,
        geoms=[
            Geom(
                "box",
                half,
                rgba=COLORS[color],
                mass=BLOCK_MASS,
                friction=(1.0, 0.005, 0.0001),
                name=name,
            )
        ],
    )


def _place(rng, n: int, min_dist: list, lo=-0.25, hi=0.25, tries=10_000) -> list[np.ndarray]:
    """n xy positions in [lo, hi]², pairwise distance >= min_dist[i][j] (rejection)."""
    for _ in range(tries):
        pts = [rng.uniform(lo, hi, 2) for _ in range(n)]
        if all(
            np.linalg.norm(pts[i] - pts[j]) >= min_dist[i][j] for i in range(n) for j in range(i)
        ):
            return pts
    raise RuntimeError("placement failed")  # pragma: no cover


def _local(env, body: str, p) -> np.ndarray:
    """Canonical position of a point given in a body's frame (canonical units)."""
    pos, R = env.body_pose(body)
    return pos + R @ np.asarray(p, dtype=float)


class Task:
    """Base: subclasses define build / instruction / success / plan in the canonical frame."""

    name = "task"
    max_steps = 150

    def build(self, scene: Scene, rng: np.random.Generator) -> dict:
        raise NotImplementedError

    def instruction(self, spec: dict) -> str:
        raise NotImplementedError

    def object_names(self, spec: dict) -> list[str]:
        return list(spec["objects"])

    def reset(self, env) -> None:
        pass

    def update(self, env) -> None:
        pass

    def success(self, env) -> bool:
        raise NotImplementedError

    def plan(self, env) -> list[Waypoint]:
        raise NotImplementedError


def _pick(p: np.ndarray, R: np.ndarray, z_above: float = 0.15) -> list[Waypoint]:
    """Approach from above, descend, close: TCP at p with rotation R."""
    return [
        Waypoint(np.array([p[0], p[1], z_above]), R, -1.0),
        Waypoint(p + np.array([0, 0, 0.05]), R, -1.0, name="pre_grasp"),
        Waypoint(p.copy(), R, -1.0, name="grasp", step=0.015),
        Waypoint(p.copy(), R, 1.0, name="close", hold=5),
    ]


# ---------------------------------------------------------------------------------- pick_place
def _bin(name: str, xy, yaw: float, half: float = 0.075, wall_h: float = 0.03) -> Body:
    t = 0.005
    c = (0.35, 0.35, 0.4, 1.0)
    geoms = [Geom("box", (half, half, t), pos=(0, 0, t), rgba=c, name=f"{name}_base")]
    for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        size = (t, half, wall_h) if sx else (half, t, wall_h)
        geoms.append(
            Geom("box", size, pos=(sx * (half - t), sy * (half - t), 2 * t + wall_h), rgba=c)
        )
    return Body(name=name, pos=(xy[0], xy[1], 0.0), rot=yaw_matrix(yaw), geoms=geoms)


class PickPlace(Task):
    """Put the block into the bin: one block, one bin, each in its own 20 × 10 cm region.

    Single-object and geometric on purpose: a policy that sees only xyz points and proprio
    (DP3, EquiBot) can tell what to pick; the ranges follow Meta-World's pick-place (object and
    goal in separate 20 × 10 cm boxes), which is what ten demonstrations can cover. The pose
    variation ten demos cannot cover is the se3 / sim3 settings' job.
    """

    name = "pick_place"
    max_steps = 120

    def build(self, scene, rng):
        col = str(rng.choice(list(COLORS)))
        b = np.array([rng.uniform(-0.10, 0.10), rng.uniform(-0.16, -0.06)])
        bin_xy = np.array([rng.uniform(-0.10, 0.10), rng.uniform(0.08, 0.18)])
        scene.bodies += [
            _block("target", b, rng.uniform(-math.pi / 6, math.pi / 6), col),
            _bin("bin", bin_xy, rng.uniform(-math.pi / 4, math.pi / 4)),
        ]
        return {"color": col, "objects": ["target"]}

    def instruction(self, spec):
        return f"put the {spec['color']} block in the bin"

    def success(self, env):
        p, _ = env.body_pose("target")
        c, R = env.body_pose("bin")
        q = R.T @ (p - c)
        return bool(abs(q[0]) < 0.065 and abs(q[1]) < 0.065 and q[2] < 0.05)

    def plan(self, env):
        p, R = env.body_pose("target")
        Rg = down(_square_yaw(_yaw_of(R)))
        c, _ = env.body_pose("bin")
        return _pick(p, Rg) + [
            Waypoint(np.array([p[0], p[1], 0.18]), Rg, 1.0, name="lift"),
            Waypoint(np.array([c[0], c[1], 0.18]), Rg, 1.0, name="pre_place"),
            Waypoint(np.array([c[0], c[1], 0.10]), Rg, 1.0, name="place", step=0.02),
            Waypoint(np.array([c[0], c[1], 0.10]), Rg, -1.0, name="release", hold=4),
            Waypoint(np.array([c[0], c[1], 0.20]), Rg, -1.0),
        ]


# ---------------------------------------------------------------------------------- stack_blocks
class StackBlocks(Task):
    """Stack the named block on another named block (three blocks)."""

    name = "stack_blocks"
    max_steps = 120

    def build(self, scene, rng):
        cols = list(rng.choice(list(COLORS), 3, replace=False))
        pts = _place(rng, 3, [[0], [0.12], [0.12, 0.12]])
        for c, xy in zip(cols, pts):
            scene.bodies.append(_block(f"block_{c}", xy, rng.uniform(-math.pi / 4, math.pi / 4), c))
        return {"top": cols[0], "bottom": cols[1], "objects": [f"block_{c}" for c in cols]}

    def instruction(self, spec):
        return f"stack the {spec['top']} block on the {spec['bottom']} block"

    def success(self, env):
        a, _ = env.body_pose(f"block_{env.variation['top']}")
        b, Rb = env.body_pose(f"block_{env.variation['bottom']}")
        q = Rb.T @ (a - b)  # in the bottom block's frame
        return bool(
            np.hypot(q[0], q[1]) < 0.015 and 0.035 < q[2] < 0.045 and env.finger_opening() > 0.6
        )

    def plan(self, env):
        a, Ra = env.body_pose(f"block_{env.variation['top']}")
        b, Rb = env.body_pose(f"block_{env.variation['bottom']}")
        ya = _square_yaw(_yaw_of(Ra))
        yb = _square_yaw(_yaw_of(Rb), near=ya)
        Rg, Rp = down(ya), down(yb)
        top = b + np.array([0, 0, 2 * BLOCK + 0.003])
        return _pick(a, Rg) + [
            Waypoint(np.array([a[0], a[1], 0.16]), Rg, 1.0, name="lift"),
            Waypoint(np.array([b[0], b[1], 0.16]), Rp, 1.0, name="pre_place"),
            Waypoint(top, Rp, 1.0, name="place", step=0.01),
            Waypoint(top, Rp, -1.0, name="release", hold=4),
            Waypoint(top + np.array([0, 0, 0.1]), Rp, -1.0),
        ]


# ---------------------------------------------------------------------------------- peg_insert
PEG = (0.015, 0.015, 0.04)
CLEARANCE = 0.0015  # per side (m): hole half-width = 0.0165


class PegInsert(Task):
    """Insert a square peg into the fitted square hole of a fixture (1.5 mm clearance a side)."""

    name = "peg_insert"
    max_steps = 150

    def build(self, scene, rng):
        p, h = _place(rng, 2, [[0], [0.2]], lo=-0.2, hi=0.2)
        scene.bodies.append(
            Body(
                name="peg",
                pos=(p[0], p[1], PEG[2] + DROP),
                rot=yaw_matrix(rng.uniform(-math.pi / 4, math.pi / 4)),
                free=True,
                geoms=[Geom("box", PEG, rgba=COLORS["yellow"], mass=0.05, name="peg")],
            )
        )
        a, outer, hz = PEG[0] + CLEARANCE, 0.06, 0.02
        w = (outer - a) / 2
        col = (0.3, 0.45, 0.6, 1.0)
        geoms = [
            Geom("box", (w, outer, hz), pos=(a + w, 0, hz), rgba=col),
            Geom("box", (w, outer, hz), pos=(-a - w, 0, hz), rgba=col),
            Geom("box", (a, w, hz), pos=(0, a + w, hz), rgba=col),
            Geom("box", (a, w, hz), pos=(0, -a - w, hz), rgba=col),
        ]
        scene.bodies.append(
            Body(
                name="fixture",
                pos=(h[0], h[1], 0.0),
                rot=yaw_matrix(rng.uniform(-math.pi, math.pi)),
                geoms=geoms,
            )
        )
        return {"objects": ["peg"]}

    def instruction(self, spec):
        return "insert the peg into the square hole"

    def success(self, env):
        p, _ = env.body_pose("peg")
        c, R = env.body_pose("fixture")
        q = R.T @ (p - c)
        return bool(abs(q[0]) < 0.004 and abs(q[1]) < 0.004 and q[2] < PEG[2] + 0.015)

    def plan(self, env):
        p, Rp = env.body_pose("peg")
        c, Rf = env.body_pose("fixture")
        yp = _square_yaw(_yaw_of(Rp))
        yh = _square_yaw(_yaw_of(Rf), near=yp)
        Rg, Rh = down(yp), down(yh)
        grasp = p + np.array([0, 0, 0.02])  # TCP 2 cm below the peg's top
        off = grasp[2] - (p[2] - PEG[2])  # TCP height above the peg's bottom
        return _pick(grasp, Rg, z_above=0.2) + [
            Waypoint(np.array([grasp[0], grasp[1], 0.22]), Rg, 1.0, name="lift"),
            Waypoint(np.array([c[0], c[1], 0.22]), Rh, 1.0),
            Waypoint(np.array([c[0], c[1], 0.045 + off]), Rh, 1.0, name="pre_insert", hold=2),
            Waypoint(np.array([c[0], c[1], 0.008 + off]), Rh, 1.0, name="insert", step=0.004),
            Waypoint(np.array([c[0], c[1], 0.008 + off]), Rh, -1.0, name="release", hold=3),
            Waypoint(np.array([c[0], c[1], 0.2]), Rh, -1.0),
        ]


# ---------------------------------------------------------------------------------- press_button
def _facing(rng, radius: float, spread: float = 0.4) -> tuple[np.ndarray, float]:
    """Fixture position on a circle, its local +x facing the centre (± spread)."""
    ang = rng.uniform(-math.pi, math.pi)
    xy = radius * np.array([math.cos(ang), math.sin(ang)])
    return xy, ang + math.pi + rng.uniform(-spread, spread)


def _horizontal(n: np.ndarray, fingers_vertical: bool) -> np.ndarray:
    """Gripper rotation approaching along -n (horizontal); fingers open vertically or not."""
    z = -n / np.linalg.norm(n)
    up = np.array([0.0, 0.0, 1.0])
    if fingers_vertical:
        y = up
        x = np.cross(y, z)
    else:
        x = up
        y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


class PressButton(Task):
    """Press the named one of three buttons on a vertical panel (approach horizontally)."""

    name = "press_button"
    max_steps = 100
    YS = (-0.1, 0.0, 0.1)

    def build(self, scene, rng):
        cols = list(rng.choice(list(COLORS), 3, replace=False))
        xy, yaw = _facing(rng, rng.uniform(0.2, 0.28))
        buttons = []
        for c, y in zip(cols, self.YS):
            buttons.append(
                Body(
                    name=f"button_{c}",
                    pos=(0.03, y, 0.09),
                    joints=[
                        Joint(
                            "slide",
                            f"button_{c}",
                            axis=(1, 0, 0),
                            range=(-0.015, 0.002),  # rest (q = 0) is not at a limit
                            stiffness=30.0,
                            damping=0.5,
                        )
                    ],
                    geoms=[
                        Geom(
                            "box",
                            (0.01, 0.025, 0.025),
                            pos=(0.01, 0, 0),
                            rgba=COLORS[c],
                            mass=0.02,
                            name=f"button_{c}",
                        )
                    ],
                )
            )
        panel = Body(
            name="panel",
            pos=(xy[0], xy[1], 0.0),
            rot=yaw_matrix(yaw),
            geoms=[
                Geom(
                    "box",
                    (0.03, 0.16, 0.08),
                    pos=(0, 0, 0.08),
                    rgba=(0.8, 0.8, 0.8, 1.0),
                    name="panel",
                )
            ],
            children=buttons,
        )
        scene.bodies.append(panel)
        scene.extra_contacts_exclude += [("panel", f"button_{c}") for c in cols]
        return {
            "color": cols[int(rng.integers(3))],
            "colors": cols,
            "objects": [f"button_{c}" for c in cols],
        }

    def instruction(self, spec):
        return f"press the {spec['color']} button"

    def success(self, env):
        ok = env.joint_pos(f"button_{env.variation['color']}") < -0.008
        others = all(
            env.joint_pos(f"button_{c}") > -0.004
            for c in env.variation["colors"]
            if c != env.variation["color"]
        )
        return bool(ok and others)

    def plan(self, env):
        c = env.variation["color"]
        y = self.YS[env.variation["colors"].index(c)]
        _, Rp = env.body_pose("panel")
        n = Rp[:, 0]
        face = _local(env, "panel", (0.03 + 0.02, y, 0.09))
        R = _horizontal(n, fingers_vertical=False)
        pre = face + 0.1 * n
        return [
            Waypoint(pre + np.array([0, 0, 0.1]), R, 1.0),
            Waypoint(pre, R, 1.0, name="pre_press"),
            Waypoint(face - 0.007 * n, R, 1.0, name="press", step=0.01, hold=3),
            Waypoint(pre, R, 1.0, name="retract"),
        ]


# ---------------------------------------------------------------------------------- open_drawer
class OpenDrawer(Task):
    """Open the drawer of a cabinet by pulling its handle (grasp horizontally)."""

    name = "open_drawer"
    max_steps = 100
    HANDLE = (0.131, 0.0, 0.09)  # the handle's centre in the drawer frame
    # The expert's TCP stops this far past the handle's centre (canonical m). A grasp opens the
    # drawer from the centre to ~3 cm past it and never 2.5 mm short of it (expert rollouts with
    # the grasp shifted), so a grasp at the centre sat on the window's edge and a policy that
    # imitated it to within a few mm failed whenever it stopped short; 1.5 cm is the middle.
    GRASP_DEPTH = 0.015
    # The drawer's dry friction (N): with none, a tilt of 10° under world gravity slid the
    # 0.39 kg drawer open by itself in 5 of 8 seeds (a "success" with no action); 2 N holds it
    # up to asin(2 / (0.39 · 9.81)) = 31°.
    DRAWER_FRICTION = 2.0

    def build(self, scene, rng):
        xy, yaw = _facing(rng, rng.uniform(0.22, 0.3), spread=0.5)
        col, dcol = (0.55, 0.4, 0.3, 1.0), (0.75, 0.6, 0.45, 1.0)
        cab = [
            Geom("box", (0.1, 0.12, 0.01), pos=(0, 0, 0.15), rgba=col),
            Geom("box", (0.1, 0.12, 0.01), pos=(0, 0, 0.01), rgba=col),
            Geom("box", (0.1, 0.01, 0.06), pos=(0, 0.11, 0.08), rgba=col),
            Geom("box", (0.1, 0.01, 0.06), pos=(0, -0.11, 0.08), rgba=col),
            Geom("box", (0.01, 0.12, 0.06), pos=(-0.09, 0, 0.08), rgba=col),
        ]
        drawer = Body(
            name="drawer",
            joints=[  # closed (q = 0) is not at a limit: a limit at distance 0 is degenerate
                Joint(
                    "slide",
                    "drawer",
                    axis=(1, 0, 0),
                    range=(-0.002, 0.16),
                    damping=1.0,
                    frictionloss=self.DRAWER_FRICTION,
                )
            ],
            geoms=[
                Geom("box", (0.01, 0.1, 0.055), pos=(0.095, 0, 0.08), rgba=dcol, mass=0.1),
                Geom("box", (0.085, 0.095, 0.005), pos=(0.005, 0, 0.025), rgba=dcol, mass=0.1),
                Geom("box", (0.085, 0.005, 0.03), pos=(0.005, 0.095, 0.05), rgba=dcol, mass=0.05),
                Geom("box", (0.085, 0.005, 0.03), pos=(0.005, -0.095, 0.05), rgba=dcol, mass=0.05),
                Geom("box", (0.005, 0.095, 0.03), pos=(-0.08, 0, 0.05), rgba=dcol, mass=0.05),
                Geom(
                    "box",
                    (0.006, 0.045, 0.015),
                    pos=self.HANDLE,
                    rgba=(0.2, 0.2, 0.2, 1),
                    mass=0.02,
                    name="handle",
                ),
                Geom(
                    "box",
                    (0.0125, 0.005, 0.005),
                    pos=(0.1175, 0.037, 0.09),
                    rgba=(0.2, 0.2, 0.2, 1),
                    mass=0.01,
                ),
                Geom(
                    "box",
                    (0.0125, 0.005, 0.005),
                    pos=(0.1175, -0.037, 0.09),
                    rgba=(0.2, 0.2, 0.2, 1),
                    mass=0.01,
                ),
            ],
        )
        scene.bodies.append(
            Body(
                name="cabinet",
                pos=(xy[0], xy[1], 0.0),
                rot=yaw_matrix(yaw),
                geoms=cab,
                children=[drawer],
            )
        )
        scene.extra_contacts_exclude.append(("cabinet", "drawer"))
        return {"objects": ["drawer"]}

    def instruction(self, spec):
        return "open the drawer"

    def success(self, env):
        return env.joint_pos("drawer") > 0.10

    def plan(self, env):
        _, Rc = env.body_pose("cabinet")
        n = Rc[:, 0]
        h = _local(env, "drawer", self.HANDLE) - self.GRASP_DEPTH * n
        R = _horizontal(n, fingers_vertical=True)
        pre = h + 0.1 * n
        pulled = h + 0.14 * n
        return [
            Waypoint(pre + np.array([0, 0, 0.08]), R, -1.0),
            Waypoint(pre, R, -1.0, name="pre_grasp"),
            Waypoint(h, R, -1.0, name="grasp", step=0.015),
            Waypoint(h, R, 1.0, name="close", hold=5),
            Waypoint(pulled, R, 1.0, name="pull", step=0.012),
            Waypoint(pulled, R, -1.0, name="release", hold=3),
            Waypoint(pulled + 0.06 * n, R, -1.0),
        ]


# ---------------------------------------------------------------------------------- slope_store
class SlopeStore(Task):
    """Pick the block lying on a slope (15°–60°) and put it in the bowl."""

    name = "slope_store"
    max_steps = 130
    HX, HY, HZ = 0.08, 0.06, 0.01
    LIP_GAP, NORMAL_GAP = 0.0005, DROP  # never exactly touching: see DROP

    def build(self, scene, rng):
        th = math.radians(rng.uniform(15.0, 60.0))
        s_xy, b_xy = _place(rng, 2, [[0], [0.25]], lo=-0.22, hi=0.22)
        yaw = rng.uniform(-math.pi, math.pi)
        hx, hy, hz = self.HX, self.HY, self.HZ
        Rpl = rot_y(-th)  # plank frame in the slope body's frame: face rises toward +x
        c = np.array([0.0, 0.0, 0.02 + hx * math.sin(th) + hz * math.cos(th)])
        to_body = lambda p: c + Rpl @ np.asarray(p, dtype=float)  # noqa: E731
        col = (0.5, 0.55, 0.5, 1.0)
        geoms = [
            Geom(
                "box",
                (hx, hy, hz),
                pos=tuple(c),
                rot=Rpl,
                rgba=col,
                friction=(2.0, 0.005, 0.0001),
                name="slope",
            ),
            Geom(
                "box",
                (0.005, hy, 0.01),
                pos=tuple(to_body((-hx + 0.005, 0, hz + 0.01))),
                rot=Rpl,
                rgba=col,
            ),
        ]
        scene.bodies.append(
            Body(name="slope", pos=(s_xy[0], s_xy[1], 0.0), rot=yaw_matrix(yaw), geoms=geoms)
        )
        Rs = yaw_matrix(yaw)
        blk = to_body((-hx + 0.01 + BLOCK + self.LIP_GAP, 0, hz + BLOCK + self.NORMAL_GAP))
        bp = np.array([s_xy[0], s_xy[1], 0.0]) + Rs @ blk
        color = str(rng.choice(list(COLORS)))
        scene.bodies.append(
            Body(
                name="block",
                pos=tuple(bp),
                rot=Rs @ Rpl,
                free=True,
                geoms=[
                    Geom(
                        "box",
                        (BLOCK,) * 3,
                        rgba=COLORS[color],
                        mass=BLOCK_MASS,
                        friction=(2.0, 0.005, 0.0001),
                        name="block",
                    )
                ],
            )
        )
        bowl = [Geom("box", (0.06, 0.06, 0.005), pos=(0, 0, 0.005), rgba=(0.9, 0.9, 0.95, 1))]
        for k in range(8):
            a = k * math.pi / 4
            bowl.append(
                Geom(
                    "box",
                    (0.005, 0.03, 0.025),
                    pos=(0.068 * math.cos(a), 0.068 * math.sin(a), 0.03),
                    rot=yaw_matrix(a),
                    rgba=(0.9, 0.9, 0.95, 1),
                )
            )
        scene.bodies.append(Body(name="bowl", pos=(b_xy[0], b_xy[1], 0.0), geoms=bowl))
        return {"angle_deg": math.degrees(th), "color": color, "objects": ["block"]}

    def instruction(self, spec):
        return f"put the {spec['color']} block from the slope into the bowl"

    def success(self, env):
        p, _ = env.body_pose("block")
        c, _ = env.body_pose("bowl")
        return bool(np.hypot(*(p - c)[:2]) < 0.055 and p[2] < 0.06)

    def plan(self, env):
        p, Rb = env.body_pose("block")
        n = Rb[:, 2]  # the block lies flat on the slope: its local z is the slope normal
        Rg = Rb @ TOP_DOWN
        c, _ = env.body_pose("bowl")
        Rd = down(_yaw_of(Rb))
        return [
            Waypoint(p + 0.12 * n + np.array([0, 0, 0.05]), Rg, -1.0),
            Waypoint(p + 0.08 * n, Rg, -1.0, name="pre_grasp"),
            Waypoint(p.copy(), Rg, -1.0, name="grasp", step=0.015),
            Waypoint(p.copy(), Rg, 1.0, name="close", hold=5),
            Waypoint(p + 0.08 * n, Rg, 1.0, name="lift", step=0.015),
            Waypoint(np.array([p[0], p[1], 0.22]), Rd, 1.0),
            Waypoint(np.array([c[0], c[1], 0.2]), Rd, 1.0, name="pre_place"),
            Waypoint(np.array([c[0], c[1], 0.1]), Rd, 1.0, name="place"),
            Waypoint(np.array([c[0], c[1], 0.1]), Rd, -1.0, name="release", hold=4),
            Waypoint(np.array([c[0], c[1], 0.2]), Rd, -1.0),
        ]


TASKS: dict[str, type[Task]] = {
    t.name: t for t in (PickPlace, StackBlocks, PegInsert, PressButton, OpenDrawer, SlopeStore)
}
