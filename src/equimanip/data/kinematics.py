"""Joint positions -> the 13-value gripper pose ``agent_pos`` by forward kinematics (MuJoCo).

Used by ``equimanip import lerobot --kinematics MODEL --ee-site NAME [--gripper-joint NAME]``
for datasets whose ``observation.state`` holds joint positions (most LeRobot datasets) rather
than a world-frame gripper pose.

The model is a MuJoCo MJCF (.xml) or a URDF, both loaded by ``mujoco.MjModel.from_xml_path``.
Mapping (docs/datasets.md, "Joint-space datasets"):

- The first columns of the state are the model's hinge and slide joints, **in model order**
  (the order of ``model.jnt_*``, i.e. of the joints in the file); other joints (free, ball) stay
  at the model's ``qpos0``.
- The finger opening (the 13th value) is either
  - ``gripper_joint`` given: that joint's position (one of the model's hinge / slide joints,
    whose column it reads like any other) normalised by its range, ``(q - lo) / (hi - lo)``
    clipped to [0, 1]; the state is then exactly as wide as the model's joint count; or
  - no ``gripper_joint``: the **last column**, one past the model's joints (a gripper the model
    does not have), normalised by its smallest and largest value over the whole dataset
    (0 at the smallest, 1 at the largest: larger is taken as more open; a constant column gives
    0). The state is then the model's joint count + 1 wide.
- The pose is that of the site ``ee_site`` (``site_xpos`` (3) + ``site_xmat`` (9, row-major));
  a URDF has no sites, so a body (URDF link) of that name is used when no site has it. MuJoCo
  merges links attached by fixed joints into their parent when it loads a URDF
  (``fusestatic``): add ``<mujoco><compiler fusestatic="false"/></mujoco>`` to the URDF to keep
  a fixed end-effector link by its name.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["Kinematics"]


class Kinematics:
    """Forward kinematics of one robot model to one end-effector frame.

    Attributes:
        joints: names of the model's hinge / slide joints in model order (the state's columns).
        width: the state width this mapping needs: ``len(joints)``, or ``len(joints) + 1``
            without ``gripper_joint`` (the last column is the gripper).
    """

    def __init__(
        self,
        model_path: str | os.PathLike,
        ee_site: str,
        gripper_joint: str | None = None,
    ) -> None:
        import mujoco

        self.path = Path(model_path)
        if not self.path.is_file():
            raise ValueError(f"kinematics model {str(self.path)!r} does not exist")
        try:
            self.model = mujoco.MjModel.from_xml_path(str(self.path))
        except Exception as e:  # mujoco raises ValueError with the parser's message
            raise ValueError(
                f"kinematics model {str(self.path)!r} cannot be loaded by MuJoCo (MJCF or URDF; "
                f"meshes must be found): {e}"
            ) from e
        m = self.model
        self.name = self.path.name
        kinds = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
        ids = [j for j in range(m.njnt) if int(m.jnt_type[j]) in kinds]
        if not ids:
            raise ValueError(f"kinematics model {self.name!r} has no hinge or slide joint")
        self.joints = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or f"#{j}" for j in ids]
        self._ids = ids
        self._qpos = np.array([m.jnt_qposadr[j] for j in ids], dtype=np.int64)

        site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, ee_site)
        body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, ee_site) if site < 0 else -1
        if site < 0 and body < 0:
            sites = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, i) for i in range(m.nsite)]
            bodies = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) for i in range(m.nbody)]
            raise ValueError(
                f"kinematics model {self.name!r} has no site or body {ee_site!r} (--ee-site); "
                f"sites: {sites}, bodies: {bodies}"
            )
        self._site, self._body = site, body

        self.gripper_joint = gripper_joint
        self._grip_col: int | None = None
        if gripper_joint is not None:
            if gripper_joint not in self.joints:
                raise ValueError(
                    f"--gripper-joint {gripper_joint!r} is not a hinge or slide joint of "
                    f"{self.name!r}; its joints: {self.joints}"
                )
            self._grip_col = self.joints.index(gripper_joint)
            j = ids[self._grip_col]
            lo, hi = (float(v) for v in m.jnt_range[j])
            if not m.jnt_limited[j] or hi <= lo:
                raise ValueError(
                    f"--gripper-joint {gripper_joint!r} of {self.name!r} has no range (limited "
                    "with range lo < hi), so its position cannot be normalised to an opening"
                )
            self._grip_range = (lo, hi)
        self.width = len(self.joints) + (0 if gripper_joint is not None else 1)

    def check_width(self, width: int, feature: str, where: str) -> None:
        """Refuse a state of ``width`` values that does not fit the model."""
        if width == self.width:
            return
        n = len(self.joints)
        if self.gripper_joint is None:
            need = f"{n} joints (+1 gripper)"
        else:
            need = f"{n} joints (gripper {self.gripper_joint!r} among them)"
        raise ValueError(
            f"{where}: {feature} has {width} values, {self.name} has {need}: the state must "
            f"hold the model's hinge / slide joints in model order {self.joints}"
            + ("" if self.gripper_joint else ", then the gripper as the last column")
        )

    def unit_note(self, q: np.ndarray) -> str | None:
        """A note when a hinge column goes beyond +-2 pi (degrees or motor units, not radians?)."""
        import mujoco

        n = len(self.joints)
        hinge = int(mujoco.mjtJoint.mjJNT_HINGE)
        over = [
            name
            for c, name in enumerate(self.joints)
            if c < n
            and int(self.model.jnt_type[self._ids[c]]) == hinge
            and np.nanmax(np.abs(q[:, c]), initial=0.0) > 2 * np.pi
        ]
        if not over:
            return None
        return (
            f"hinge joint(s) {over} go beyond +-2 pi: MuJoCo reads hinge positions in radians "
            "(a state in degrees or motor units must be converted first)"
        )

    def agent_pos(self, q: np.ndarray) -> np.ndarray:
        """Joint positions ``q`` (T, width) -> ``agent_pos`` (T, 13) float32: end-effector
        position (3), rotation matrix row-major (9), finger opening in [0, 1] (1).

        Without ``gripper_joint`` the opening is normalised over the rows of ``q``: pass every
        frame of the dataset at once."""
        import mujoco

        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != self.width:
            raise ValueError(f"q has shape {q.shape}, expected (T, {self.width})")
        m = self.model
        data = mujoco.MjData(m)
        out = np.empty((len(q), 13), dtype=np.float64)
        n = len(self.joints)
        for t, row in enumerate(q):
            data.qpos[:] = m.qpos0
            data.qpos[self._qpos] = row[:n]
            mujoco.mj_kinematics(m, data)
            if self._site >= 0:
                out[t, :3] = data.site_xpos[self._site]
                out[t, 3:12] = data.site_xmat[self._site]
            else:
                out[t, :3] = data.xpos[self._body]
                out[t, 3:12] = data.xmat[self._body]
        if self._grip_col is not None:
            lo, hi = self._grip_range
            out[:, 12] = np.clip((q[:, self._grip_col] - lo) / (hi - lo), 0.0, 1.0)
        else:
            g = q[:, -1]
            finite = g[np.isfinite(g)]
            lo, hi = (finite.min(), finite.max()) if finite.size else (0.0, 0.0)
            out[:, 12] = (g - lo) / (hi - lo) if hi > lo else np.where(np.isfinite(g), 0.0, g)
        return out.astype(np.float32)
