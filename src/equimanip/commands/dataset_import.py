"""``equimanip import {lerobot,robomimic,zarr} SRC --out STORE``: a dataset -> a zarr store.

The arguments and the work are in :mod:`equimanip.commands.dataset` (``import`` is a Python
keyword, so the command's module has this name); ``import lerobot``'s forward-kinematics options
(``--kinematics MODEL --ee-site NAME [--gripper-joint NAME]``, for datasets whose state holds
joint positions: docs/datasets.md) are added here.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Union

import tyro

from . import dataset as _dataset
from .dataset import ImportRobomimic, ImportZarr

__all__ = ["Args", "ImportLeRobot", "main"]


@dataclass(kw_only=True)
class ImportLeRobot(_dataset.ImportLeRobot):
    """Import a LeRobot v3 dataset directory into a zarr store.

    Example: equimanip import lerobot data/pick_lerobot --out demos.zarr --gravity 0,0,-1

    A dataset whose observation.state holds joint positions (most LeRobot datasets):
    equimanip import lerobot DIR --out demos.zarr --kinematics so100.xml --ee-site gripper
    """

    # the robot's model (MuJoCo MJCF .xml or URDF) when observation.state holds joint positions:
    # its first columns are the model's hinge / slide joints in model order (then the gripper,
    # unless --gripper-joint names a model joint), turned into the gripper pose agent_pos by
    # forward kinematics (docs/datasets.md)
    kinematics: Path | None = None
    # the model's end-effector site (or body / URDF link) whose world pose is agent_pos
    ee_site: str | None = None
    # the model joint whose position, normalised by its range, is the finger opening; default:
    # the state's last column (one past the model's joints), normalised over the dataset
    gripper_joint: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.kinematics is None and (self.ee_site or self.gripper_joint):
            raise ValueError("--ee-site / --gripper-joint need --kinematics MODEL")
        if self.kinematics is not None and not self.ee_site:
            raise ValueError("--kinematics needs --ee-site NAME (the end-effector site or body)")


Args = Union[  # noqa: UP007 - tyro reads the subcommands from the Union
    Annotated[ImportLeRobot, tyro.conf.subcommand("lerobot")],
    Annotated[ImportRobomimic, tyro.conf.subcommand("robomimic")],
    Annotated[ImportZarr, tyro.conf.subcommand("zarr")],
]


def main(args) -> int:
    """Run ``equimanip import <format>``; returns 0."""
    if not isinstance(args, ImportLeRobot) or args.kinematics is None:
        return _dataset.run_import(args)
    from equimanip.data._convert import parse_gravity, parse_renames, write_imported
    from equimanip.data.lerobot import read_lerobot

    where = f"LeRobot dataset {str(args.src)!r}"
    notes: list[str] = []
    episodes, meta = read_lerobot(
        args.src,
        rename=parse_renames(args.rename),
        drop=args.drop,
        gravity=parse_gravity(args.gravity),
        notes=notes,
        video_size=_dataset._parse_size(args.video_size),
        kinematics=args.kinematics,
        ee_site=args.ee_site,
        gripper_joint=args.gripper_joint,
    )
    for note in notes:
        print(f"import: note: {note}", file=sys.stderr)
    out = write_imported(args.out, episodes, meta, source=where, overwrite=args.overwrite)
    print(f"import: wrote {str(out)!r}: {_dataset._summary(out)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(tyro.cli(Args)))
