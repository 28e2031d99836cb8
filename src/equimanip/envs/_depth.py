"""Ray-cast depth cameras (no GL): each named MuJoCo camera casts a fixed ``height x width`` grid
of rays through the pixel centres, with the camera's vertical field of view ``fovy`` (MuJoCo's
convention: the camera looks along its local -z, +y is up, +x is right; horizontal fov follows
from the aspect ratio). Rays are cast with ``mujoco.mj_multiRay`` from the camera's world
position, so no GL context is needed. Ray directions are unit vectors in the world frame, hence
the per-ray *depth* is a Euclidean distance in metres along the ray (``z_depth = depth * cos``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

__all__ = ["DepthCameras", "RayHits", "per_ray_depth"]

_CUTOFF = 1e4  # metres: rays ignore geoms farther than this (every scene here is far smaller)


@dataclass(frozen=True)
class RayHits:
    """One cast of every camera: ``c`` cameras, ``r = height * width`` rays each (row-major).

    depth: (c, r) float64, distance along the unit ray in metres (``inf`` where nothing is hit);
    points: (c, r, 3) float64 world-frame hit points (``nan`` where nothing is hit);
    geom: (c, r) int32 id of the geom hit (-1 where nothing is hit).
    """

    depth: np.ndarray
    points: np.ndarray
    geom: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return self.geom >= 0


class DepthCameras:
    """Ray-cast depth cameras: a fixed pixel grid per named camera, cast with ``mj_multiRay``.

    geomgroup: 6 flags (1 = visible to the rays), as MuJoCo's ``mjvOption.geomgroup``; ``None``
    sees every group. bodyexclude: a body id whose geoms the rays pass through (-1: none).
    Geoms with alpha 0 are invisible to rays (MuJoCo's rule).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        camera_names: Sequence[str],
        *,
        width: int = 64,
        height: int = 48,
        geomgroup: Sequence[int] | None = None,
        bodyexclude: int = -1,
    ) -> None:
        if isinstance(camera_names, str) or len(camera_names) == 0:
            raise ValueError(
                f"camera_names must be a non-empty list of names, got {camera_names!r}"
            )
        if width <= 0 or height <= 0:
            raise ValueError(f"width and height must be > 0, got {width=}, {height=}")
        if geomgroup is not None and len(geomgroup) != 6:
            raise ValueError(f"geomgroup must have 6 flags, got {geomgroup!r}")
        self.model = model
        self.camera_names = tuple(camera_names)
        self.width, self.height = int(width), int(height)
        self.cam_ids = []
        for name in self.camera_names:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cid < 0:
                raise ValueError(f"camera {name!r} is not in the model")
            self.cam_ids.append(cid)
        self.geomgroup = None if geomgroup is None else np.asarray(geomgroup, np.uint8)
        self.bodyexclude = int(bodyexclude)
        self.dirs_cam = np.stack([self._pixel_dirs(c) for c in self.cam_ids])  # (c, r, 3)

    @property
    def num_rays(self) -> int:
        return len(self.cam_ids) * self.width * self.height

    def _pixel_dirs(self, cam_id: int, sub: int = 1) -> np.ndarray:
        """(r, 3) unit ray directions in the camera frame through the pixel centres.

        With ``sub`` (odd) > 1: (r, sub², 3), a sub x sub grid inside each pixel, row-major;
        its centre ray (index sub² // 2) is the pixel's own ray.
        """
        w, h = self.width * sub, self.height * sub
        fovy = math.radians(float(self.model.cam_fovy[cam_id]))
        f = 0.5 * h / math.tan(0.5 * fovy)  # focal length in (sub-)pixels
        u = (np.arange(w) + 0.5 - 0.5 * w) / f
        v = (np.arange(h) + 0.5 - 0.5 * h) / f
        uu, vv = np.meshgrid(u, v)  # (h, w), image row 0 at the top
        d = np.stack([uu, -vv, -np.ones_like(uu)], axis=-1)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        if sub == 1:
            return d.reshape(-1, 3)
        d = d.reshape(self.height, sub, self.width, sub, 3).transpose(0, 2, 1, 3, 4)
        return d.reshape(self.height * self.width, sub * sub, 3)

    def set_subpixels(self, sub: int) -> None:
        """Prepare ``cast_subpixels`` with a sub x sub grid per pixel (odd sub >= 3)."""
        if sub < 3 or sub % 2 == 0:
            raise ValueError(f"sub must be odd and >= 3, got {sub}")
        self.sub = sub
        centre = sub * sub // 2
        fine = np.stack([self._pixel_dirs(c, sub) for c in self.cam_ids])  # (c, r, sub², 3)
        self.sub_dirs = np.ascontiguousarray(np.delete(fine, centre, axis=2))

    def pose(self, data: mujoco.MjData, k: int) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and rotation (3, 3) of camera k."""
        cid = self.cam_ids[k]
        return np.array(data.cam_xpos[cid]), data.cam_xmat[cid].reshape(3, 3)

    def rays(
        self, data: mujoco.MjData, origin: np.ndarray, rot: np.ndarray, dirs_cam: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast camera-frame unit dirs (m, 3) from a camera pose (origin (3,), rot (3, 3)):
        returns dist (m,), geom (m,) int32 and world dirs (m, 3); dist = geom = -1 on a miss."""
        vec = np.ascontiguousarray(dirs_cam @ rot.T)
        n = vec.shape[0]
        dist = np.empty(n)
        geom = np.empty(n, np.int32)
        mujoco.mj_multiRay(
            self.model,
            data,
            origin,
            vec.reshape(-1),
            self.geomgroup,
            1,
            self.bodyexclude,
            geom,
            dist,
            None,
            n,
            _CUTOFF,
        )
        return dist, geom, vec

    def cast(self, data: mujoco.MjData) -> RayHits:
        """Cast all rays at the current state (``mj_kinematics`` / ``mj_forward`` done)."""
        c, r = len(self.cam_ids), self.width * self.height
        depth = np.empty((c, r))
        pts = np.empty((c, r, 3))
        geom = np.empty((c, r), np.int32)
        for k in range(c):
            origin, rot = self.pose(data, k)
            dist, geom[k], vec = self.rays(data, origin, rot, self.dirs_cam[k])
            depth[k] = dist
            pts[k] = origin + dist[:, None] * vec
        miss = geom < 0
        depth[miss] = np.inf
        pts[miss] = np.nan
        return RayHits(depth=depth, points=pts, geom=geom)


def per_ray_depth(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    camera_names: Sequence[str],
    *,
    width: int = 64,
    height: int = 48,
    geomgroup: Sequence[int] | None = None,
    bodyexclude: int = -1,
) -> RayHits:
    """Per-ray depth, world hit points and geom ids of every camera's pixel grid (see RayHits).

    Symmetry: in the scene moved by g = (R, t, s), the same rays give depth ``s * depth``, hit
    points ``g . points`` and the same geoms.
    """
    cams = DepthCameras(
        model,
        camera_names,
        width=width,
        height=height,
        geomgroup=geomgroup,
        bodyexclude=bodyexclude,
    )
    return cams.cast(data)
