"""``equimanip import`` / ``equimanip export``: datasets in and out (docs/datasets.md).

    equimanip import lerobot   DIR       --out demos.zarr [--gravity 0,0,-1] [--drop FEATURE]
    equimanip import robomimic FILE.hdf5 --out demos.zarr [--mask train] [--cameras agentview]
    equimanip import zarr      STORE     --out demos.zarr --gravity 0,0,-1   # e.g. a DP3 store
    equimanip export lerobot   STORE     --out DIR [--fps 10]

Every import checks the keys of the equimanip layout (agent_pos 13, action 10, point_cloud
(N, 3|6), ...) and writes the store atomically; an existing ``--out`` is replaced only with
``--overwrite`` and only if it is a store (an export: a LeRobot dataset). The commands are wired
as ``equimanip.commands.dataset_import`` and ``equimanip.commands.dataset_export``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Union

import tyro

from equimanip.data import ReplayStore
from equimanip.data._convert import import_zarr, parse_gravity, parse_renames, write_imported
from equimanip.data.robomimic import RobomimicOptions

__all__ = [
    "ExportArgs",
    "ExportLeRobot",
    "ImportArgs",
    "ImportLeRobot",
    "ImportRobomimic",
    "ImportZarr",
    "run_export",
    "run_import",
]


@dataclass(kw_only=True)
class ImportLeRobot:
    """Import a LeRobot v3 dataset directory into a zarr store.

    Example: equimanip import lerobot data/pick_lerobot --out demos.zarr --gravity 0,0,-1

    A dataset whose observation.state holds joint positions (most LeRobot datasets):
    equimanip import lerobot DIR --out demos.zarr --kinematics so100.xml --ee-site gripper
    """

    # the dataset directory (meta/info.json, data/, meta/episodes/, meta/tasks.parquet)
    src: tyro.conf.Positional[Path]
    out: Path  # the zarr store to write
    # constant unit gravity direction x,y,z added as the gravity key (equibot, e3flow and sdp
    # observe it)
    gravity: str | None = None
    rename: tuple[str, ...] = ()  # FEATURE=KEY, e.g. observation.state=joint_state
    drop: tuple[str, ...] = ()  # features left out
    # H,W to resize video frames to while decoding (e.g. 84,84, the policies' wrist image size);
    # default: the size in the mp4 files
    video_size: str | None = None
    overwrite: bool = False  # replace the zarr store at out
    kinematics: Path | None = None
    """the robot's model (MuJoCo MJCF .xml or URDF) when observation.state holds joint positions:
    its first columns are the model's hinge / slide joints in model order (then the gripper,
    unless --gripper-joint names a model joint), turned into the gripper pose agent_pos by
    forward kinematics (docs/datasets.md)"""
    ee_site: str | None = None
    """the model's end-effector site (or body / URDF link) whose world pose is agent_pos"""
    gripper_joint: str | None = None
    """the model joint whose position, normalised by its range, is the finger opening; default:
    the state's last column (one past the model's joints), normalised over the dataset"""

    def __post_init__(self) -> None:
        parse_gravity(self.gravity)
        parse_renames(self.rename)
        _parse_size(self.video_size)
        if self.kinematics is None and (self.ee_site or self.gripper_joint):
            raise ValueError("--ee-site / --gripper-joint need --kinematics MODEL")
        if self.kinematics is not None and not self.ee_site:
            raise ValueError("--kinematics needs --ee-site NAME (the end-effector site or body)")


def _parse_size(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        h, w = (int(p) for p in text.replace("x", ",").split(","))
    except ValueError as e:
        raise ValueError(f"video_size={text!r} must be H,W (e.g. 84,84)") from e
    if h < 1 or w < 1:
        raise ValueError(f"video_size={text!r} must be two positive sizes H,W")
    return h, w


@dataclass(kw_only=True)
class ImportRobomimic(RobomimicOptions):
    """Import a robomimic / MimicGen hdf5 file (absolute actions) into a zarr store.

    Example: equimanip import robomimic lift_ph_abs.hdf5 --out lift.zarr --mask train

    Mapping and choices: docs/datasets.md. A delta-only file is refused (see --actions).
    """

    src: tyro.conf.Positional[Path]  # the robomimic hdf5 file
    out: Path  # the zarr store to write
    overwrite: bool = False  # replace the zarr store at out

    def __post_init__(self) -> None:
        super().__post_init__()
        parse_gravity(self.gravity)


@dataclass(kw_only=True)
class ImportZarr:
    """Copy a diffusion_policy / DP3-layout zarr store into an equimanip store, e.g. to add the
    constant gravity direction that equibot, e3flow and sdp observe.

    Example: equimanip import zarr dp3_demos.zarr --out demos.zarr --gravity 0,0,-1
    """

    src: tyro.conf.Positional[Path]  # the zarr store to read
    # the zarr store to write; may be src (with --overwrite: read whole, replaced atomically)
    out: Path
    # constant unit gravity direction x,y,z added as the gravity key
    gravity: str | None = None
    rename: tuple[str, ...] = ()  # OLD=NEW keys, e.g. state=agent_pos
    drop: tuple[str, ...] = ()  # keys left out
    overwrite: bool = False  # replace the zarr store at out

    def __post_init__(self) -> None:
        parse_gravity(self.gravity)
        parse_renames(self.rename)


ImportArgs = Union[  # noqa: UP007 - tyro reads the subcommands from the Union
    Annotated[ImportLeRobot, tyro.conf.subcommand("lerobot")],
    Annotated[ImportRobomimic, tyro.conf.subcommand("robomimic")],
    Annotated[ImportZarr, tyro.conf.subcommand("zarr")],
]


@dataclass(kw_only=True)
class ExportLeRobot:
    """Export a zarr store as a LeRobot v3.0 dataset (parquet; camera frames as PNG images).

    Example: equimanip export lerobot demos.zarr --out demos_lerobot --fps 10
    """

    format: tyro.conf.Positional[Literal["lerobot"]]  # the dataset format
    src: tyro.conf.Positional[Path]  # the zarr store to export
    out: Path  # the dataset directory to write
    fps: int | None = None  # frames per second (default: the store's control_hz, else 10)
    robot_type: str | None = None  # LeRobot's robot_type (default: the store's attr, or null)
    overwrite: bool = False  # replace a LeRobot dataset at out

    def __post_init__(self) -> None:
        if self.fps is not None and self.fps < 1:
            raise ValueError(f"fps={self.fps} must be >= 1")


ExportArgs = ExportLeRobot


def _summary(path: Path) -> str:
    store = ReplayStore.open(path, required=())
    shapes = {k: store.spec(k)[1] for k in store.keys()}
    return f"{store.n_episodes} episodes, {store.n_steps} steps, keys {shapes}"


def run_import(args: ImportLeRobot | ImportRobomimic | ImportZarr) -> int:
    """Run ``equimanip import <format>``; returns 0."""
    if isinstance(args, ImportLeRobot):
        from equimanip.data.lerobot import read_lerobot

        where = f"LeRobot dataset {str(args.src)!r}"
        notes: list[str] = []
        episodes, meta = read_lerobot(
            args.src,
            rename=parse_renames(args.rename),
            drop=args.drop,
            gravity=parse_gravity(args.gravity),
            notes=notes,
            video_size=_parse_size(args.video_size),
            kinematics=args.kinematics,
            ee_site=args.ee_site,
            gripper_joint=args.gripper_joint,
        )
        for note in notes:
            print(f"import: note: {note}", file=sys.stderr)
        out = write_imported(args.out, episodes, meta, source=where, overwrite=args.overwrite)
    elif isinstance(args, ImportRobomimic):
        from equimanip.data.robomimic import read_robomimic

        episodes, meta, notes = read_robomimic(args.src, args)
        for note in notes:
            print(f"import: note: {note}", file=sys.stderr)
        where = f"robomimic file {str(args.src)!r}"
        out = write_imported(args.out, episodes, meta, source=where, overwrite=args.overwrite)
    elif isinstance(args, ImportZarr):
        out = import_zarr(
            args.src,
            args.out,
            gravity=parse_gravity(args.gravity),
            rename=parse_renames(args.rename),
            drop=args.drop,
            overwrite=args.overwrite,
        )
    else:  # pragma: no cover - tyro gives one of the above
        raise ValueError(f"unknown import arguments {args!r}")
    print(f"import: wrote {str(out)!r}: {_summary(out)}", file=sys.stderr)
    return 0


def run_export(args: ExportLeRobot) -> int:
    """Run ``equimanip export lerobot``; returns 0."""
    from equimanip.data.lerobot import export_lerobot

    store = ReplayStore.open(args.src)
    out = export_lerobot(
        store, args.out, fps=args.fps, robot_type=args.robot_type, overwrite=args.overwrite
    )
    print(
        f"export: wrote LeRobot v3.0 dataset {str(out)!r} ({store.n_episodes} episodes, "
        f"{store.n_steps} frames)",
        file=sys.stderr,
    )
    return 0
