"""robomimic / MimicGen hdf5 files -> equimanip episodes: :func:`read_robomimic`.

What is read (robomimic's layout, as its ``dataset_states_to_obs.py`` and
``robosuite_add_absolute_actions.py`` write it)::

    data                        attrs: env_args (JSON: env_name, env_kwargs with robots and
                                controller_configs), total
    data/demo_<i>/obs/robot0_eef_pos      (T, 3) gripper site position, world frame
    data/demo_<i>/obs/robot0_eef_quat     (T, 4) its orientation, quaternion x, y, z, w (robosuite's
                                          order; equimanip's is w, x, y, z)
    data/demo_<i>/obs/robot0_gripper_qpos (T, 2) the two finger joints (Panda: [0, 0.04] and
                                          [-0.04, 0] m)
    data/demo_<i>/actions                 (T, 7) robosuite OSC_POSE: by default DELTA (position and
                                          axis-angle steps scaled to [-1, 1]) + gripper (-1 open,
                                          +1 close)
    data/demo_<i>/actions_abs             (T, 7) optional: absolute target position + axis-angle
                                          + gripper, in the robot BASE frame
    data/demo_<i>/datagen_info/target_pose    (T, 4, 4) MimicGen: absolute target pose, world
    data/demo_<i>/datagen_info/gripper_action (T, 1) MimicGen: gripper command
    data/demo_<i>/obs/<cam>_depth         (T, H, W, 1) optional: depth in metres, rows top-down
    data/demo_<i>/obs/<cam>_image         (T, H, W, 3) optional: uint8 RGB, rows top-down
    data/demo_<i>  attrs: camera_info     optional JSON {cam: {intrinsics 3x3, extrinsics 4x4
                                          camera-to-world, OpenCV axes: x right, y down, z ahead}}
    mask/<filter>                         optional: demo names of a split (train, valid, ...)

Mapping (equimanip layout, docs/datasets.md):
    agent_pos (T, 13) = eef_pos + R(eef_quat) row-major + opening, opening =
        (qpos[0] - qpos[1]) / gripper_width clipped to [0, 1] (gripper_width 0.08 m: Panda)
    action (T, 10)    = target position + [R[:,0], R[:,1]] of the target rotation + gripper
    point_cloud (T, N, 3) from the depth cameras, fused, FPS to N points (when the file has them)
    point_rgb (T, N, 3) their colours (with point_rgb=True)
    wrist_rgb (T, H, W, 3) = obs/robot0_eye_in_hand_image when present
    gravity (T, 3)    = (0, 0, -1): robosuite's world is z-up
    instruction       = the demo's ep_meta "lang" when present, else none

Choices where the format leaves one open:
- Absolute actions only. robomimic's default actions are delta OSC commands, relative to the
  controller's state and scaled by its limits; turning them into absolute targets exactly
  needs the simulator (robomimic's and diffusion_policy's converters replay each demo), so a
  delta-only file is refused, naming what is missing. Sources, in order: ``actions_abs``,
  MimicGen's ``datagen_info/target_pose``, then ``actions`` when env_args' controller says
  ``control_delta: false`` (``actions="actions"`` forces it, e.g. diffusion_policy's
  ``*_abs.hdf5``, which keep the delta controller config).
- Frames. ``actions_abs`` is in the robot base frame (robomimic's converter subtracts the base
  pose); the observations are in the world frame. The actions are moved to the world frame
  with ``obs/robot0_base_pos`` / ``robot0_base_quat`` when the file has them, else with
  ``base_pose``; every source is then checked against the observations: the median distance
  from a target position to the next step's gripper position must stay under
  ``max_action_offset`` (0.1 m), else the error names the frame mismatch.
- The orientation of ``robot0_eef_quat`` and of the action targets are taken as recorded
  (robosuite versions differ in which gripper frame they report; a constant offset between
  them is carried into the store as it is).
- Point clouds from static cameras only: an eye-in-hand camera's ``camera_info`` holds one
  pose for the whole demo (robomimic writes it relative to the gripper), so it is not fused.
  Pixel (row v, column u) back-projects at its centre (u + 0.5, v + 0.5) through the
  intrinsics; depths <= 0, non-finite or beyond ``max_depth`` are dropped, then an optional
  world-frame ``workspace`` box, then farthest-point sampling to ``n_points``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

# numpy rotation helpers and FPS: equimanip.geometry (names kept importable from here)
from equimanip.geometry import (
    axis_angle_to_matrix_np,
    farthest_point_sampling_np,
    quat_xyzw_to_matrix,
)

__all__ = ["ACTION_SOURCES", "RobomimicOptions", "read_robomimic"]

ACTION_SOURCES = ("auto", "actions_abs", "datagen_info", "actions")
FRAMES = ("auto", "world", "base")
WRIST_IMAGE = "robot0_eye_in_hand_image"
_OBS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


@dataclass(kw_only=True)
class RobomimicOptions:
    """How a robomimic file is read (the module docstring has the mapping and the choices)."""

    # the absolute actions' source: auto | actions_abs | datagen_info | actions
    actions: str = "auto"
    # frame of the actions: auto (base for actions_abs, else world) | world | base
    action_frame: str = "auto"
    # the robot base in the world, x,y,z or x,y,z,qx,qy,qz,qw, for base-frame actions in a file
    # without obs/robot0_base_pos and robot0_base_quat
    base_pose: str | None = None
    # finger-joint separation (m) of the fully open gripper, opening 1 (0.08: Panda)
    gripper_width: float = 0.08
    # comma-separated cameras fused into the point cloud (default: every static camera with
    # <cam>_depth and camera_info; none: no point cloud)
    cameras: str | None = None
    n_points: int = 1024  # points per cloud (farthest-point sampling)
    max_depth: float = 3.0  # metres: farther depth pixels are dropped
    workspace: str | None = None  # world-frame crop box x0,x1,y0,y1,z0,z1
    point_rgb: bool = False  # also store each point's colour (from <cam>_image) as point_rgb
    # obs key stored as wrist_rgb (auto: robot0_eye_in_hand_image if present; none)
    wrist_image: str = "auto"
    mask: str | None = None  # only the demos listed in mask/<name> (e.g. train)
    # one instruction for every demo (default: each demo's ep_meta "lang", if any)
    instruction: str | None = None
    # unit direction x,y,z added as gravity (robosuite's world is z-up; None: no key)
    gravity: str | None = "0,0,-1"
    # metres: the median distance allowed from a target position to the next gripper position
    max_action_offset: float = 0.1

    def __post_init__(self) -> None:
        if self.actions not in ACTION_SOURCES:
            raise ValueError(f"actions={self.actions!r} must be one of {ACTION_SOURCES}")
        if self.action_frame not in FRAMES:
            raise ValueError(f"action_frame={self.action_frame!r} must be one of {FRAMES}")
        for name in ("gripper_width", "max_depth", "max_action_offset"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name}={value!r} must be a finite number > 0")
        if isinstance(self.n_points, bool) or self.n_points < 1:
            raise ValueError(f"n_points={self.n_points!r} must be >= 1")
        _floats(self.workspace, (6,), "workspace")
        _floats(self.base_pose, (3, 7), "base_pose")


def _floats(text: str | None, sizes: tuple[int, ...], name: str) -> np.ndarray | None:
    if text is None:
        return None
    try:
        v = np.asarray([float(p) for p in text.split(",")], dtype=np.float64)
    except ValueError as e:
        raise ValueError(f"{name}={text!r} must be {' or '.join(map(str, sizes))} numbers") from e
    if v.size not in sizes or not np.isfinite(v).all():
        raise ValueError(f"{name}={text!r} must be {' or '.join(map(str, sizes))} finite numbers")
    return v


def _h5py():
    try:
        import h5py
    except ImportError as e:  # pragma: no cover - a dependency
        raise ImportError("robomimic files need h5py: pip install h5py") from e
    return h5py


# --------------------------------------------------------------------------- reading
def read_robomimic(
    path: str | os.PathLike, options: RobomimicOptions | None = None
) -> tuple[list[dict[str, np.ndarray]], dict[str, Any], list[str]]:
    """Read the demos of a robomimic hdf5 file -> ``(episodes, meta, notes)``.

    ``episodes`` and ``meta`` are :func:`write_store`'s arguments (module docstring for the
    mapping); ``notes`` are sentences for the user (e.g. why there is no point cloud). Raises
    ValueError naming the file, the demo and the missing or inconsistent key.
    """
    from ._convert import parse_gravity

    opts = options or RobomimicOptions()
    path = Path(path)
    where = f"robomimic file {str(path)!r}"
    if not path.is_file():
        raise ValueError(f"{where} does not exist")
    h5py = _h5py()
    notes: list[str] = []
    try:
        f = h5py.File(str(path), "r")
    except OSError as e:
        raise ValueError(f"{where} is not an hdf5 file ({e})") from e
    with f:
        if "data" not in f or not isinstance(f["data"], h5py.Group):
            raise ValueError(f"{where} has no 'data' group (not in robomimic's layout)")
        env_args = _env_args(f["data"], where)
        _refuse_two_arms(env_args, where)
        demos = _demo_names(f, opts.mask, where)
        first = f["data"][demos[0]]
        source = _action_source(first, env_args, opts.actions, where)
        frame = opts.action_frame
        if frame == "auto":
            frame = "base" if source == "actions_abs" else "world"
        cams = _cameras(first, opts.cameras, where, notes)
        wrist = _wrist_key(first, opts.wrist_image, where)
        gravity = parse_gravity(opts.gravity)
        episodes, instructions, offsets = [], [], []
        for name in demos:
            demo = f["data"][name]
            try:
                ep, offset = _demo(demo, name, source, frame, opts, cams, wrist, where)
            except OSError as e:  # a read outside _read: name the demo at least
                raise ValueError(
                    f"{where}: {name} cannot be read ({e}): the file is damaged (HDF5's "
                    "checksum or decompression failed); restore it from a copy"
                ) from e
            if gravity is not None:
                ep["gravity"] = np.tile(gravity, (len(ep["action"]), 1))
            episodes.append(ep)
            offsets.append(offset)
            instructions.append(opts.instruction or _lang(demo))
    offset = float(np.median(np.concatenate(offsets))) if offsets else 0.0
    if offset > opts.max_action_offset:
        raise ValueError(
            f"{where}: the {source!r} target positions are on median {offset:.3f} m from the "
            f"next step's robot0_eef_pos (more than max_action_offset={opts.max_action_offset} "
            f"m): they are not absolute targets in the observations' frame (read as frame "
            f"{frame!r}). {_frame_hint(source, frame)}"
        )
    if not cams:
        notes.append(
            f"no point cloud: {path.name} has no static camera with <cam>_depth observations "
            "and camera_info (re-extract with robomimic's dataset_states_to_obs.py --depth "
            "--camera_names ...); dp3, equibot and e3flow need point_cloud"
        )
    attrs = {
        "source": "robomimic",
        "source_path": str(path),
        "task": env_args.get("env_name"),
        "env_args": env_args,
        "demos": demos,
        "action_source": source,
        "action_frame": frame,
        "gripper_width": opts.gripper_width,
        "cameras": cams,
        "point_rgb": bool(opts.point_rgb and cams),
        "n_points": opts.n_points if cams else None,
        "step_convention": "step t holds the observation before action t",
    }
    meta: dict[str, Any] = {"attrs": attrs}
    if any(instructions):
        meta["instructions"] = [s or "" for s in instructions]
    return episodes, meta, notes


def _frame_hint(source: str, frame: str) -> str:
    if frame == "base":
        return (
            "Check the base pose (obs/robot0_base_pos, robot0_base_quat or --base-pose), or "
            "pass --action-frame world if the targets are in the world frame"
        )
    if source == "actions_abs":
        return "robomimic writes actions_abs in the robot base frame: pass --action-frame base"
    return (
        "If they are in the robot base frame pass --action-frame base; if they are delta OSC "
        "commands they cannot be imported (no absolute actions: see docs/datasets.md)"
    )


def _json_attr(node, name: str, what: str) -> dict[str, Any]:
    """An hdf5 attribute holding a JSON object ({} when absent or not an object); ValueError
    starting with ``what`` when it is not JSON."""
    raw = node.attrs.get(name)
    if raw is None:
        return {}
    if isinstance(raw, bytes):
        raw = raw.decode()
    try:
        value = json.loads(raw)
    except ValueError as e:
        raise ValueError(f"{what} is not JSON ({e})") from e
    return value if isinstance(value, dict) else {}


def _env_args(data, where: str) -> dict[str, Any]:
    return _json_attr(data, "env_args", f"{where}: data attrs 'env_args'")


def _refuse_two_arms(env_args: dict, where: str) -> None:
    robots = (env_args.get("env_kwargs") or {}).get("robots")
    if isinstance(robots, list) and len(robots) > 1:
        raise ValueError(
            f"{where}: env_args names {len(robots)} robots {robots}; equimanip's layout has one "
            "gripper (agent_pos 13, action 10)"
        )


def _demo_names(f, mask: str | None, where: str) -> list[str]:
    names = [k for k in f["data"].keys() if k.startswith("demo_")]
    if mask is not None:
        if "mask" not in f or mask not in f["mask"]:
            have = sorted(f["mask"].keys()) if "mask" in f else []
            raise ValueError(f"{where} has no mask/{mask}; masks: {have}")
        wanted = [s.decode() if isinstance(s, bytes) else str(s) for s in f["mask"][mask][()]]
        missing = [n for n in wanted if n not in names]
        if missing:
            raise ValueError(f"{where}: mask/{mask} lists demos {missing[:5]} that data lacks")
        names = wanted
    if not names:
        raise ValueError(f"{where}: data has no demo_<i> groups")

    def number(n: str) -> tuple[int, str]:
        tail = n[len("demo_") :]
        return (int(tail), n) if tail.isdigit() else (1 << 62, n)

    return sorted(names, key=number)


def _control_delta(env_args: dict) -> bool | None:
    cc = (env_args.get("env_kwargs") or {}).get("controller_configs") or {}
    if "control_delta" in cc:
        return bool(cc["control_delta"])
    right = (cc.get("body_parts") or {}).get("right") or {}  # robosuite >= 1.5
    if "input_type" in right:
        return right["input_type"] != "absolute"
    if "control_delta" in right:
        return bool(right["control_delta"])
    return None


def _action_source(demo, env_args: dict, wanted: str, where: str) -> str:
    have = {
        "actions_abs": "actions_abs" in demo,
        "datagen_info": "datagen_info" in demo and "target_pose" in demo["datagen_info"],
        "actions": "actions" in demo,
    }
    if wanted != "auto":
        if not have[wanted]:
            raise ValueError(f"{where}: {demo.name} has no {wanted!r} (actions={wanted!r})")
        return wanted
    if have["actions_abs"]:
        return "actions_abs"
    if have["datagen_info"]:
        return "datagen_info"
    if have["actions"] and _control_delta(env_args) is False:
        return "actions"
    raise ValueError(
        f"{where}: no absolute actions. {demo.name} has "
        f"{'only delta actions' if have['actions'] else 'no actions'} (env_args' controller "
        f"control_delta={_control_delta(env_args)}); equimanip's action is an absolute target "
        "pose and a delta OSC command can be made absolute exactly only by replaying the demo "
        "in the simulator. Add actions_abs with robomimic's "
        "scripts/conversion/robosuite_add_absolute_actions.py (or diffusion_policy's "
        "robomimic_dataset_conversion.py, then --actions actions)"
    )


def _cameras(demo, wanted: str | None, where: str, notes: list[str]) -> list[str]:
    info = _camera_info(demo, where)
    obs = demo["obs"] if "obs" in demo else {}
    if wanted is not None and wanted.strip().lower() == "none":
        return []
    if wanted is None:
        cams = sorted(k[: -len("_depth")] for k in obs.keys() if k.endswith("_depth"))
        moving = [c for c in cams if "eye_in_hand" in c]
        if moving:
            notes.append(f"not fused into the point cloud (a camera that moves): {moving}")
        without = [c for c in cams if c not in info and c not in moving]
        if without:
            notes.append(f"depth without camera_info (not fused): {without}")
        return [c for c in cams if c in info and c not in moving]
    cams = [c.strip() for c in wanted.split(",") if c.strip()]
    for c in cams:
        missing = [k for k in (f"{c}_depth",) if k not in obs]
        if missing or c not in info:
            raise ValueError(
                f"{where}: camera {c!r} needs obs/{c}_depth and camera_info[{c!r}] in "
                f"{demo.name}; missing: {missing + ([] if c in info else ['camera_info'])}"
            )
        if "eye_in_hand" in c:
            raise ValueError(
                f"{where}: camera {c!r} moves with the gripper; its camera_info holds one pose "
                "for the whole demo, so its depth cannot be placed in the world"
            )
    return cams


def _camera_info(demo, where: str) -> dict[str, Any]:
    return _json_attr(demo, "camera_info", f"{where}: {demo.name} attrs camera_info")


def _wrist_key(demo, wanted: str, where: str) -> str | None:
    obs = demo["obs"] if "obs" in demo else {}
    if wanted == "none":
        return None
    if wanted == "auto":
        return WRIST_IMAGE if WRIST_IMAGE in obs else None
    if wanted not in obs:
        raise ValueError(f"{where}: {demo.name} has no obs/{wanted} (wrist_image)")
    return wanted


def _lang(demo) -> str | None:
    raw = demo.attrs.get("ep_meta")
    if raw is None:
        return None
    try:
        meta = json.loads(raw.decode() if isinstance(raw, bytes) else raw)
    except (ValueError, AttributeError):
        return None
    lang = meta.get("lang") if isinstance(meta, dict) else None
    return str(lang) if lang else None


def _read(group, key: str, where: str, name: str) -> np.ndarray:
    if key not in group:
        have = sorted(group.keys())
        raise ValueError(f"{where}: {name} has no {key}; it has {have}")
    try:
        return np.asarray(group[key][()])
    except OSError as e:  # HDF5's own checks (a fletcher32 checksum, a filter) failed
        raise ValueError(
            f"{where}: {name}/{key} cannot be read ({e}): the file is damaged (HDF5's checksum "
            "or decompression of that dataset failed); restore it from a copy"
        ) from e


def _demo(demo, name, source, frame, opts, cams, wrist, where):
    """One demo -> ({key: (T, ...)}, (T-1,) distances of the target to the next position)."""
    if "obs" not in demo:
        raise ValueError(
            f"{where}: {name} has no obs group (a states-only file: extract "
            "observations with robomimic's dataset_states_to_obs.py)"
        )
    obs = demo["obs"]
    missing = [k for k in _OBS if k not in obs]
    if missing:
        raise ValueError(
            f"{where}: {name} lacks obs {missing} (equimanip's agent_pos needs "
            f"{list(_OBS)}); it has {sorted(obs.keys())}"
        )
    pos = _read(obs, "robot0_eef_pos", where, name).astype(np.float64)
    quat = _read(obs, "robot0_eef_quat", where, name).astype(np.float64)
    qpos = _read(obs, "robot0_gripper_qpos", where, name).astype(np.float64)
    t = len(pos)
    for key, x, width in (("robot0_eef_pos", pos, 3), ("robot0_eef_quat", quat, 4)):
        if x.shape != (t, width) or not np.isfinite(x).all():
            raise ValueError(
                f"{where}: {name}/obs/{key} must be ({t}, {width}) finite values, got {x.shape}"
            )
    norms = np.linalg.norm(quat, axis=-1)
    if (norms < 1e-6).any():
        raise ValueError(
            f"{where}: {name}/obs/robot0_eef_quat is zero at step {int(np.argmax(norms < 1e-6))}"
        )
    rot = quat_xyzw_to_matrix(quat)
    opening = _opening(qpos, opts.gripper_width, where, name, t)
    target_pos, target_rot, finger = _targets(demo, name, source, where, t)
    if frame == "base":
        base_p, base_r = _base_pose(obs, opts.base_pose, where, name, t)
        target_pos = np.einsum("tij,tj->ti", base_r, target_pos) + base_p
        target_rot = base_r @ target_rot
    ep: dict[str, np.ndarray] = {
        "agent_pos": np.concatenate([pos, rot.reshape(t, 9), opening[:, None]], -1).astype(
            np.float32
        ),
        "action": np.concatenate(
            [target_pos, target_rot[:, :, 0], target_rot[:, :, 1], finger[:, None]], -1
        ).astype(np.float32),
    }
    if cams:
        clouds, colours = _point_clouds(demo, name, cams, opts, where, t)
        ep["point_cloud"] = clouds
        if colours is not None:
            ep["point_rgb"] = colours
    if wrist is not None:
        img = _read(obs, wrist, where, name)
        if img.dtype != np.uint8 or img.ndim != 4 or img.shape[-1] != 3 or len(img) != t:
            raise ValueError(
                f"{where}: {name}/obs/{wrist} must be ({t}, H, W, 3) uint8, got {img.dtype}"
                f"{img.shape}"
            )
        ep["wrist_rgb"] = img
    offset = np.linalg.norm(target_pos[:-1] - pos[1:], axis=-1)
    return ep, offset


def _opening(qpos: np.ndarray, width: float, where: str, name: str, t: int) -> np.ndarray:
    if qpos.ndim != 2 or qpos.shape != (t, 2) or not np.isfinite(qpos).all():
        raise ValueError(
            f"{where}: {name}/obs/robot0_gripper_qpos is {qpos.shape}; equimanip maps the "
            f"opening of a two-finger gripper, ({t}, 2) finite joint positions"
        )
    raw = (qpos[:, 0] - qpos[:, 1]) / width
    if raw.max() > 1.05 or raw.min() < -0.05:
        raise ValueError(
            f"{where}: {name}: finger separation / gripper_width spans [{raw.min():.3f}, "
            f"{raw.max():.3f}], outside [0, 1]: set --gripper-width to the open gripper's "
            f"finger-joint separation (now {width} m, a Panda's)"
        )
    return np.clip(raw, 0.0, 1.0)


def _targets(demo, name, source, where, t):
    """(T, 3) positions, (T, 3, 3) rotations, (T,) gripper commands of the absolute actions."""
    if source == "datagen_info":
        pose = _read(demo["datagen_info"], "target_pose", where, f"{name}/datagen_info")
        grip = _read(demo["datagen_info"], "gripper_action", where, f"{name}/datagen_info")
        if pose.ndim == 4 and pose.shape[1] == 1:
            pose = pose[:, 0]
        if pose.shape != (t, 4, 4):
            raise ValueError(
                f"{where}: {name}/datagen_info/target_pose is {pose.shape}, expected ({t}, 4, 4)"
            )
        pos, rot, finger = pose[:, :3, 3], pose[:, :3, :3], grip.reshape(len(grip), -1)[:, 0]
    else:
        act = _read(demo, source, where, name).astype(np.float64)
        if act.ndim != 2 or act.shape[0] != t or act.shape[1] != 7:
            raise ValueError(
                f"{where}: {name}/{source} is {act.shape}; expected ({t}, 7) = position (3) + "
                "axis-angle (3) + gripper (1) of one arm"
            )
        pos, rot, finger = act[:, :3], axis_angle_to_matrix_np(act[:, 3:6]), act[:, 6]
    finger = np.asarray(finger, dtype=np.float64)
    if len(finger) != t:
        raise ValueError(f"{where}: {name}: gripper commands have {len(finger)} steps, obs {t}")
    if not (np.isfinite(pos).all() and np.isfinite(rot).all() and np.isfinite(finger).all()):
        raise ValueError(f"{where}: {name}/{source} holds NaN or inf")
    if np.abs(finger).max() > 1 + 1e-6:
        raise ValueError(
            f"{where}: {name}/{source}: gripper command reaches {np.abs(finger).max():.3g}, "
            "outside [-1, 1] (robosuite: -1 open, +1 close)"
        )
    return pos.astype(np.float64), rot.astype(np.float64), finger


def _base_pose(obs, base_pose: str | None, where: str, name: str, t: int):
    if "robot0_base_pos" in obs and "robot0_base_quat" in obs:
        p = np.asarray(obs["robot0_base_pos"][()], dtype=np.float64).reshape(t, 3)
        r = quat_xyzw_to_matrix(np.asarray(obs["robot0_base_quat"][()]).reshape(t, 4))
        return p, r
    v = _floats(base_pose, (3, 7), "base_pose")
    if v is None:
        raise ValueError(
            f"{where}: the actions are in the robot base frame but {name} has no "
            "obs/robot0_base_pos and robot0_base_quat: pass --base-pose x,y,z[,qx,qy,qz,qw] "
            "(the base in the world frame), or --action-frame world if they are world-frame"
        )
    q = v[3:] if v.size == 7 else np.array([0.0, 0.0, 0.0, 1.0])
    return np.tile(v[:3], (t, 1)), np.tile(quat_xyzw_to_matrix(q), (t, 1, 1))


# --------------------------------------------------------------------------- point clouds
def backproject(depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """Depth image (H, W) in metres -> world points (H*W, 3), row-major over pixels.

    ``intrinsics`` (3, 3) pinhole K; ``extrinsics`` (4, 4) camera-to-world with OpenCV axes
    (x right, y down, z along the view). Pixel (v, u) is taken at its centre (u + .5, v + .5).
    """
    h, w = depth.shape
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    z = depth.astype(np.float64)
    cam = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], -1).reshape(-1, 3)
    return cam @ extrinsics[:3, :3].T + extrinsics[:3, 3]


def _point_clouds(demo, name, cams, opts, where, t):
    info = _camera_info(demo, where)
    obs = demo["obs"]
    box = _floats(opts.workspace, (6,), "workspace")
    depth, images, mats = {}, {}, {}
    for c in cams:
        d = _read(obs, f"{c}_depth", where, name).astype(np.float64)
        d = d[..., 0] if d.ndim == 4 and d.shape[-1] == 1 else d
        if d.ndim != 3 or len(d) != t:
            raise ValueError(
                f"{where}: {name}/obs/{c}_depth is {d.shape}, expected ({t}, H, W[, 1])"
            )
        try:
            k = np.asarray(info[c]["intrinsics"], dtype=np.float64)
            e = np.asarray(info[c]["extrinsics"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(
                f"{where}: {name} camera_info[{c!r}] needs 'intrinsics' (3x3) and 'extrinsics' "
                f"(4x4): {err}"
            ) from err
        if (
            k.shape != (3, 3)
            or e.shape != (4, 4)
            or not (np.isfinite(k).all() and np.isfinite(e).all())
        ):
            raise ValueError(
                f"{where}: {name} camera_info[{c!r}]: intrinsics {k.shape} / extrinsics "
                f"{e.shape} must be finite 3x3 / 4x4"
            )
        depth[c], mats[c] = d, (k, e)
        if opts.point_rgb:
            img = _read(obs, f"{c}_image", where, name)
            if img.shape[:3] != d.shape or img.shape[-1] != 3:
                raise ValueError(
                    f"{where}: {name}/obs/{c}_image is {img.shape}, its depth {d.shape}"
                )
            images[c] = img
    clouds = np.empty((t, opts.n_points, 3), np.float32)
    colours = np.empty((t, opts.n_points, 3), np.float32) if opts.point_rgb else None
    for s in range(t):
        pts, cols = [], []
        for c in cams:
            z = depth[c][s].reshape(-1)
            keep = np.isfinite(z) & (z > 0) & (z <= opts.max_depth)
            p = backproject(depth[c][s], *mats[c])[keep]
            if box is not None:
                inside = np.all((p >= box[0::2]) & (p <= box[1::2]), axis=1)
                p, keep = p[inside], np.flatnonzero(keep)[inside]
            pts.append(p)
            if colours is not None:
                cols.append(images[c][s].reshape(-1, 3)[keep] / 255.0)
        p = np.concatenate(pts)
        if len(p) == 0:
            raise ValueError(
                f"{where}: {name} step {s}: no depth pixel within max_depth={opts.max_depth} m"
                + (" and the workspace box" if box is not None else "")
                + f" in cameras {cams}"
            )
        idx = farthest_point_sampling_np(p, opts.n_points)
        clouds[s] = p[idx]
        if colours is not None:
            colours[s] = np.concatenate(cols)[idx]
    return clouds, colours
