"""The gymnasium environment shared by every task.

Frames: the simulator's world frame is the *scene* frame (the canonical scene moved by
g = scene_transform); every observation and action is in it. `canonical_*` helpers map back.

Control: 10 Hz. An action (10,) = absolute TCP target position (3, world, m) + 6-D rotation
[R[:, 0], R[:, 1]] (6, world, Gram-Schmidt) + finger command (1, +1 close, -1 open). The target
is clipped to 0.1·s m and 0.6 rad from the current mocap target, then the mocap body is
interpolated to it over SUBSTEPS = 20 physics steps of TIMESTEP = 5 ms (both equivariant).

Observations (gymnasium Dict, keys chosen by `obs_mode`):
  agent_pos (13,) float32: TCP position (3) + rotation row-major (9) + finger opening in [0, 1]
  state (7·k,) float64: per object (env.object_names) world position (3) + quaternion wxyz (4)
  instruction: str
  point_cloud (n_points, 3) float32, world frame (sensors.py, D2)   [obs_mode "pc"]
  point_rgb (n_points, 3) float32 in [0, 1], each point's colour    [point_rgb=True, with a cloud]
  wrist_rgb (84, 84, 3) uint8 (sensors.py, D2)                        [obs_mode "rgb"]
obs_mode: "state" (agent_pos, state, instruction; fastest), "pc" (+ point_cloud, default),
"rgb" (+ wrist_rgb), "full" (+ both).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np
import torch
from torch import Tensor

from ..geometry import Sim3, axis_angle_to_matrix, rotation_6d_to_matrix_np
from ._mjcf import SUBSTEPS, Transform, to_xml
from ._scene import (
    ABOVE_TABLE_Z,
    CAMERA_NAMES,
    FINGER_MAX,
    GRIPPER_START_POS,
    GRIPPER_START_ROT,
    WORKSPACE_HI,
    WORKSPACE_LO,
    base_scene,
)

__all__ = [
    "EquiManipEnv",
    "OBS_MODES",
    "SETTINGS",
    "TILT_MAX_DEG",
    "Setting",
    "check_setting",
    "check_transform",
    "invalid_settings",
    "parse_setting",
    "sample_transform",
]

# "tilt" also comes as "tilt:DEG" (the tilt angle fixed at DEG degrees), see `parse_setting`
SETTINGS = ("canonical", "se3", "sim3", "tilt")
# tilt: the default largest tilt (degrees), the largest at which every task's expert solves >= 90%
# of seeds (docs/benchmark.md, "The tilt setting": peg_insert limits it)
TILT_MAX_DEG = 15.0
OBS_MODES = {
    "state": (),
    "pc": ("point_cloud",),
    "rgb": ("wrist_rgb",),
    "full": ("point_cloud", "wrist_rgb"),
}
TRANSLATION_RANGE = 1.0  # se3 / sim3: translation uniform in [-1, 1]^3 m
SCALE_RANGE = (0.5, 2.0)  # sim3: log-uniform scale
# what the ``gravity`` observation holds: "world", the physical gravity's direction; "workspace",
# the workspace's own down axis g·(-z) (what a robot mounted on the workspace knows from its base
# frame). They differ only in "tilt", where the workspace turns and gravity does not.
GRAVITY_OBS = ("world", "workspace")
SETTLE_STEPS = 5  # control steps of settling at reset (gripper holds its start pose)
MAX_START_NOISE = 0.1  # m: the offset (≤ 2σ a side) keeps the start over the table, 0.3 m up


def check_transform(g: Sim3) -> Transform:
    """Sim3 with batch shape () -> float64 numpy Transform; ValueError on bad rotation / scale.

    The rotation must be orthonormal with det +1 to 1e-9 (float64) or 1e-5 (float32); it is
    then projected onto SO(3) in float64 (SVD), so a float32 element gives an exact scene.
    """
    if not isinstance(g, Sim3):
        raise ValueError(f"transform must be an equimanip.geometry.Sim3, got {type(g).__name__}")
    if g.batch_shape != torch.Size([]):
        raise ValueError(f"transform must be a single element, got batch {tuple(g.batch_shape)}")
    R = g.rotation.detach().double().cpu().numpy()
    t = g.translation.detach().double().cpu().numpy()
    s = float(g.scale)
    if not np.isfinite(s) or s <= 0:
        raise ValueError(f"transform scale must be > 0, got {s}")
    tol = 1e-9 if g.rotation.dtype == torch.float64 else 1e-5
    if (
        not np.all(np.isfinite(R))
        or np.abs(R.T @ R - np.eye(3)).max() > tol
        or np.linalg.det(R) < 0
    ):
        raise ValueError(f"transform rotation must be orthonormal with det +1, got {R.tolist()}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"transform translation must be finite, got {t.tolist()}")
    u, _, vt = np.linalg.svd(R)
    return Transform(u @ vt, t, s)


def _to_sim3(g: Transform) -> Sim3:
    return Sim3(
        torch.from_numpy(g.R.copy()),
        torch.from_numpy(g.t.copy()),
        torch.tensor(g.s, dtype=torch.float64),
    )


@dataclass(frozen=True)
class Setting:
    """A parsed setting name: ``kind`` in SETTINGS; for "tilt", the tilt angle (degrees) is
    drawn uniform in [0, tilt_max_deg], or fixed at ``tilt_deg`` ("tilt:DEG")."""

    kind: str
    tilt_deg: float | None = None
    tilt_max_deg: float = TILT_MAX_DEG

    @property
    def world_gravity(self) -> bool:
        """True when gravity stays world -z (9.81 m/s², unscaled) while the scene moves."""
        return self.kind == "tilt"


def parse_setting(name: str) -> Setting:
    """ "canonical" | "se3" | "sim3" | "tilt" | "tilt:DEG" -> Setting; ValueError naming the value.

    "tilt": the workspace (table, objects, fixtures, cameras, the gripper's start) moved by a
    rigid g as in "se3", but gravity stays world -z; g's tilt (the angle between g·z and z) is
    uniform in [0, TILT_MAX_DEG], its yaw uniform, its translation as "se3". "tilt:DEG" fixes
    the tilt at DEG degrees (0 <= DEG <= 180), for curves of success against tilt.
    """
    if not isinstance(name, str):
        raise ValueError(f"setting must be a string, got {name!r}")
    kind, sep, arg = name.partition(":")
    if kind not in SETTINGS or (sep and kind != "tilt"):
        raise ValueError(f"setting must be one of {SETTINGS} or 'tilt:DEG', got {name!r}")
    if not sep:
        return Setting(kind)
    try:
        deg = float(arg)
    except ValueError:
        deg = float("nan")
    if not 0.0 <= deg <= 180.0:  # NaN fails too
        raise ValueError(f"setting {name!r}: the tilt must be degrees in [0, 180], got {arg!r}")
    return Setting(kind, tilt_deg=deg)


def invalid_settings(names) -> list[str]:
    """The names among ``names`` that are not settings (see `parse_setting`), in order."""
    bad = []
    for name in names:
        try:
            parse_setting(name)
        except ValueError:
            bad.append(name)
    return bad


def check_setting(name: str) -> str:
    """`name` if it is a valid setting name (see `parse_setting`), else ValueError."""
    parse_setting(name)
    return name


def _tilt_rotation(gen: torch.Generator, tilt_deg: float | None, tilt_max_deg: float) -> Tensor:
    """(3, 3) float64 R = Rot(horizontal axis at azimuth φ, θ) · Rot_z(ψ): φ, ψ uniform; the angle
    between R z and z is θ (fixed, or uniform in [0, tilt_max_deg])."""
    u = torch.rand(3, generator=gen, dtype=torch.float64)
    theta = math.radians(tilt_deg if tilt_deg is not None else float(u[0]) * tilt_max_deg)
    phi, psi = 2 * math.pi * float(u[1]), 2 * math.pi * float(u[2])
    yaw = axis_angle_to_matrix(torch.tensor([0.0, 0.0, psi], dtype=torch.float64))
    axis = torch.tensor([math.cos(phi), math.sin(phi), 0.0], dtype=torch.float64)
    return axis_angle_to_matrix(axis * theta) @ yaw


def sample_transform(setting: str, seed: int) -> Sim3:
    """The scene transform a setting draws for a seed (identity for canonical)."""
    spec = parse_setting(setting)
    if spec.kind == "canonical":
        return Sim3.identity()
    gen = torch.Generator().manual_seed(10_007 * int(seed) + 17)
    if spec.kind == "tilt":
        R = _tilt_rotation(gen, spec.tilt_deg, spec.tilt_max_deg)
        u = torch.rand(3, generator=gen, dtype=torch.float64)
        t = (2 * u - 1) * TRANSLATION_RANGE
        return Sim3(R, t, torch.tensor(1.0, dtype=torch.float64))
    rng = SCALE_RANGE if spec.kind == "sim3" else (1.0, 1.0)
    return Sim3.random(translation_range=TRANSLATION_RANGE, scale_range=rng, generator=gen)


class EquiManipEnv(gym.Env):
    """One task in one setting. See the module docstring for frames, actions, observations."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        task,
        setting: str = "canonical",
        seed: int = 0,
        transform: Sim3 | None = None,
        obs_mode: str = "pc",
        n_points: int = 1024,
        max_steps: int | None = None,
        table_points: bool = True,
        gripper_points: bool = True,
        point_rgb: bool = False,
        start_noise: float = 0.0,
        gravity_obs: str = "world",
    ):
        self._setting = parse_setting(setting)
        if gravity_obs not in GRAVITY_OBS:
            raise ValueError(f"gravity_obs must be one of {GRAVITY_OBS}, got {gravity_obs!r}")
        self.gravity_obs = gravity_obs
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {tuple(OBS_MODES)}, got {obs_mode!r}")
        if n_points <= 0:
            raise ValueError(f"n_points must be > 0, got {n_points}")
        if not (0.0 <= start_noise <= MAX_START_NOISE):
            raise ValueError(
                f"start_noise must be in [0, {MAX_START_NOISE}] (canonical m), got {start_noise!r}"
            )
        self.task = task
        self.setting = setting
        self.obs_mode = obs_mode
        self.n_points = n_points
        self.table_points = bool(table_points)
        self.gripper_points = bool(gripper_points)
        self.point_rgb = bool(point_rgb)
        self.start_noise = float(start_noise)
        self._fixed = check_transform(transform) if transform is not None else None
        self._next_seed = int(seed)
        self.max_steps = int(max_steps or task.max_steps)
        self.camera_names = (*CAMERA_NAMES, "wrist")
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (10,), np.float64)
        self._sensors = None
        self._renderer = None
        self._view = None
        self._build(int(seed))
        self.task.reset(self)
        self.observation_space = self._make_obs_space()

    # ------------------------------------------------------------------ scene construction
    def _build(self, seed: int) -> None:
        self.seed_value = seed
        rng = np.random.default_rng(seed)
        if self._fixed is not None:
            self._g, self._g_sim3 = self._fixed, _to_sim3(self._fixed)
        else:
            self._g_sim3 = sample_transform(self.setting, seed)
            self._g = check_transform(self._g_sim3)
        scene = base_scene()
        self.variation = self.task.build(scene, rng)  # task appends bodies, returns its variation
        self.instruction = self.task.instruction(self.variation)
        self.xml = to_xml(
            scene, self._g, name=self.task.name, world_gravity=self._setting.world_gravity
        )
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        self.object_names = tuple(self.task.object_names(self.variation))
        self._obj_ids = [self.model.body(n).id for n in self.object_names]
        self._grip_id = self.model.body("gripper").id
        self._mocap_id = int(self.model.body_mocapid[self.model.body("mocap").id])
        self._finger_q = [
            self.model.jnt_qposadr[self.model.joint(n).id] for n in ("finger_left", "finger_right")
        ]
        if getattr(self, "_renderer", None) is not None:
            self._renderer.close()
        self.close_view() if hasattr(self, "_view") else None
        self._renderer = None
        self._sensors = None
        self._success = False
        self.steps = 0
        mujoco.mj_forward(self.model, self.data)

    @property
    def scene_transform(self) -> Sim3:
        """The group element in force (float64 Sim3; identity for canonical)."""
        return self._g_sim3

    @property
    def transform(self) -> Transform:
        return self._g

    @property
    def workspace_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) crop box in *canonical* scene coordinates (map points by g⁻¹ first)."""
        lo = WORKSPACE_LO.copy()
        if not self.table_points:
            lo[2] = ABOVE_TABLE_Z
        return lo, WORKSPACE_HI.copy()

    @property
    def scene_scale(self) -> float:
        return self._g.s

    # ------------------------------------------------------------------ frames
    def canonical_to_world_action(self, pos: np.ndarray, rot: np.ndarray, grip: float):
        g = self._g
        p, R = g.point(pos), g.rot(rot)
        return np.concatenate([p, R[:, 0], R[:, 1], [grip]])

    def canonical_gripper_target(self) -> tuple[np.ndarray, np.ndarray]:
        """Current mocap target, canonical frame (position (3,), rotation (3, 3))."""
        q = self.data.mocap_quat[self._mocap_id]
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, q)
        return self._g.inv_point(self.data.mocap_pos[self._mocap_id]), self._g.inv_rot(
            R.reshape(3, 3)
        )

    def body_pose(self, name: str, canonical: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Body position (3,) and rotation (3, 3), in the canonical frame unless asked."""
        b = self.model.body(name).id
        p, R = self.data.xpos[b].copy(), self.data.xmat[b].reshape(3, 3).copy()
        if canonical:
            return self._g.inv_point(p), self._g.inv_rot(R)
        return p, R

    def joint_pos(self, name: str, canonical: bool = True) -> float:
        """Slide-joint position (m), divided by s when canonical."""
        q = float(self.data.qpos[self.model.jnt_qposadr[self.model.joint(name).id]])
        return q / self._g.s if canonical else q

    def finger_opening(self) -> float:
        """Mean finger opening in [0, 1]."""
        q = (self.data.qpos[self._finger_q[0]] + self.data.qpos[self._finger_q[1]]) / 2
        return float(np.clip(q / (FINGER_MAX * self._g.s), 0.0, 1.0))

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if seed is None:
            seed = self._next_seed
        self._next_seed = int(seed) + 1
        self._build(int(seed))
        self.steps = 0
        self._success = False
        self.task.reset(self)
        start = GRIPPER_START_POS + self.start_offset(int(seed))
        hold = self.canonical_to_world_action(start, GRIPPER_START_ROT, -1.0)
        moves = int(np.ceil(np.linalg.norm(start - GRIPPER_START_POS) / 0.1))  # 0.1·s m a step
        for _ in range(moves + SETTLE_STEPS):
            self._apply(hold)
        self._expert = None
        return self._obs(), {"instruction": self.instruction, "seed": int(seed)}

    def start_offset(self, seed: int) -> np.ndarray:
        """(3,) canonical offset of the gripper's start from GRIPPER_START_POS for ``seed``: zero
        unless ``start_noise`` σ > 0, then horizontal, each axis N(0, σ²) clipped to ±2σ (its own
        generator: the scene drawn for the seed is the same with or without it)."""
        if self.start_noise == 0.0:
            return np.zeros(3)
        rng = np.random.default_rng([int(seed), 0x57A27])
        xy = np.clip(
            rng.normal(0.0, self.start_noise, 2), -2 * self.start_noise, 2 * self.start_noise
        )
        return np.array([xy[0], xy[1], 0.0])

    def _apply(self, action: np.ndarray) -> None:
        g = self._g
        m, d = self.model, self.data
        p0 = d.mocap_pos[self._mocap_id].copy()
        R0 = np.zeros(9)
        mujoco.mju_quat2Mat(R0, d.mocap_quat[self._mocap_id])
        R0 = R0.reshape(3, 3)
        p1 = action[:3].astype(np.float64)
        dp = p1 - p0
        n = np.linalg.norm(dp)
        lim = 0.1 * g.s
        if n > lim:
            dp *= lim / n
        R1 = rotation_6d_to_matrix_np(action[3:9].astype(np.float64))
        from .expert import _axis_angle, _rodrigues

        axis, ang = _axis_angle(R0.T @ R1)
        ang = min(ang, 0.6)
        grip = float(np.clip(action[9], -1.0, 1.0))
        ctrl = (1.0 - grip) / 2.0 * FINGER_MAX * g.s
        d.ctrl[:] = ctrl
        q = np.zeros(4)
        for k in range(1, SUBSTEPS + 1):
            f = k / SUBSTEPS
            d.mocap_pos[self._mocap_id] = p0 + f * dp
            mujoco.mju_mat2Quat(q, (R0 @ _rodrigues(axis, f * ang)).ravel())
            d.mocap_quat[self._mocap_id] = q
            mujoco.mj_step(m, d)

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (10,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be a finite (10,) array, got shape {a.shape}")
        self._apply(a)
        self.steps += 1
        self.task.update(self)
        self._success = self._success or bool(self.task.success(self))
        obs = self._obs()
        truncated = self.steps >= self.max_steps
        return obs, float(self._success), self._success, truncated, {"success": self._success}

    def is_success(self) -> bool:
        """Task success (latched: once reached in an episode, stays True)."""
        return bool(self._success or self.task.success(self))

    def expert(self, noise: float = 0.0, seed: int | None = None, perturb: float = 0.0):
        """Scripted expert for the current episode (plan from the current object poses);
        ``noise`` / ``perturb``: see WaypointExpert."""
        from .expert import WaypointExpert

        wps = self.task.plan(self)
        seed = self.seed_value if seed is None else seed
        return WaypointExpert(self, wps, noise=noise, perturb=perturb, seed=seed)

    # ------------------------------------------------------------------ observations
    def agent_pos(self) -> np.ndarray:
        p = self.data.xpos[self._grip_id]
        R = self.data.xmat[self._grip_id]
        return np.concatenate([p, R, [self.finger_opening()]]).astype(np.float32)

    def gravity_direction(self) -> np.ndarray:
        """(3,) float32 unit vector along gravity ("down"), world frame: it rotates with the
        scene in ``se3`` / ``sim3`` (the model's gravity is s R g0) and stays world -z in
        ``tilt``; with ``gravity_obs="workspace"``, the workspace's down axis g·(-z) instead
        (equal to gravity in every setting but ``tilt``)."""
        if self.gravity_obs == "workspace":
            return (-self._g.R[:, 2]).astype(np.float32)
        g = np.asarray(self.model.opt.gravity, dtype=np.float64)
        return (g / np.linalg.norm(g)).astype(np.float32)

    def state_vector(self) -> np.ndarray:
        """(7·k,) world position + quaternion (wxyz) of each object in `object_names`."""
        out = [np.concatenate([self.data.xpos[b], self.data.xquat[b]]) for b in self._obj_ids]
        return np.concatenate(out) if out else np.zeros(0)

    def state_dict(self) -> dict[str, np.ndarray]:
        """{object name: (7,) world position + quaternion}, plus 'gripper'."""
        d = {
            n: np.concatenate([self.data.xpos[b], self.data.xquat[b]])
            for n, b in zip(self.object_names, self._obj_ids)
        }
        d["gripper"] = np.concatenate(
            [self.data.xpos[self._grip_id], self.data.xquat[self._grip_id]]
        )
        return d

    def _make_obs_space(self) -> gym.spaces.Dict:
        sp = {
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (13,), np.float32),
            "gravity": gym.spaces.Box(-1.0, 1.0, (3,), np.float32),
            "state": gym.spaces.Box(-np.inf, np.inf, (7 * len(self.object_names),), np.float64),
            "instruction": gym.spaces.Text(256, charset=_CHARSET),
        }
        keys = OBS_MODES[self.obs_mode]
        if "point_cloud" in keys:
            sp["point_cloud"] = gym.spaces.Box(-np.inf, np.inf, (self.n_points, 3), np.float32)
            if self.point_rgb:
                sp["point_rgb"] = gym.spaces.Box(0.0, 1.0, (self.n_points, 3), np.float32)
        if "wrist_rgb" in keys:
            sp["wrist_rgb"] = gym.spaces.Box(0, 255, (84, 84, 3), np.uint8)
        return gym.spaces.Dict(sp)

    def _obs(self) -> dict:
        obs = {
            "agent_pos": self.agent_pos(),
            "gravity": self.gravity_direction(),
            "state": self.state_vector(),
            "instruction": self.instruction,
        }
        keys = OBS_MODES[self.obs_mode]
        if "point_cloud" in keys:
            cloud = self._cast_cloud()  # one cast gives both: the colours index the same points
            obs["point_cloud"] = np.ascontiguousarray(cloud[:, :3])
            if self.point_rgb:
                obs["point_rgb"] = np.ascontiguousarray(cloud[:, 3:])
        if "wrist_rgb" in keys:
            obs["wrist_rgb"] = self.wrist_rgb()
        return obs

    def gripper_geoms(self) -> tuple[int, ...]:
        """Geom ids of the gripper and its fingers (the bodies under the gripper's root)."""
        root = self.model.body_rootid[self._grip_id]
        body_of = self.model.geom_bodyid
        return tuple(int(i) for i in np.flatnonzero(self.model.body_rootid[body_of] == root))

    def point_cloud(self) -> np.ndarray:
        """(n_points, 3) float32 world-frame cloud fused from the fixed depth cameras (without
        the gripper's points when ``gripper_points`` is False: segmented out, as a robot is)."""
        return np.ascontiguousarray(self._cast_cloud()[:, :3])

    def _cast_cloud(self) -> np.ndarray:
        """(n_points, 3) xyz, or (n_points, 6) xyz + rgb in [0, 1] (the hit geom's colour) when
        ``point_rgb``: colour is invariant, so it is the same in every setting."""
        from .sensors import PointCloudConfig, PointCloudSensor

        if self._sensors is None:
            lo, hi = self.workspace_bounds
            excluded = () if self.gripper_points else self.gripper_geoms()
            self._sensors = PointCloudSensor(
                self.model,
                CAMERA_NAMES,
                np.stack([lo, hi]),
                transform=self._g_sim3,
                config=PointCloudConfig(
                    num_points=self.n_points, exclude_geoms=excluded, rgb=self.point_rgb
                ),
            )
        return self._sensors(self.data)

    def wrist_rgb(self) -> np.ndarray:
        """(84, 84, 3) uint8 image from the wrist camera (needs a GL context: MUJOCO_GL=egl)."""
        from .sensors import WristCamera

        if self._renderer is None:
            self._renderer = WristCamera(self.model, "wrist", width=84, height=84)
        return self._renderer.render(self.data)

    def render(self, camera: str = "front", width: int = 256, height: int = 256) -> np.ndarray:
        """(height, width, 3) uint8 RGB frame from a fixed camera (GL needed)."""
        key = (camera, width, height)
        if getattr(self, "_view", None) is None or self._view[0] != key:
            self.close_view()
            r = mujoco.Renderer(self.model, height, width)
            self._view = (key, r)
        r = self._view[1]
        r.update_scene(self.data, camera=camera)
        return np.array(r.render(), dtype=np.uint8)

    def close_view(self) -> None:
        v = getattr(self, "_view", None)
        if v is not None:
            v[1].close()
        self._view = None

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.close_view()


_CHARSET = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 .,'-_"
