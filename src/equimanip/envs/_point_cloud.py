"""The fused point-cloud sensor: ray-cast depth cameras -> cropped, FPS-sampled cloud.

Symmetry
    Under a scene transform g = (R, t, s) the camera moves with the scene and its rays rotate by
    R: the same ray hits the same geom at depth ``s * depth`` and at the world point ``g . x``.
    The workspace crop is done in the canonical (scene) frame, ``g^-1 . x``, and farthest point
    sampling runs on the canonical coordinates, so the sampled cloud is ``g`` applied to the
    canonical cloud (up to floating point; near-ties in FPS and points on the crop box are
    decided with small tolerances so rounding does not flip them).

Pipeline (PointCloudSensor, per control step)
    pixel rays of each camera (default 40 x 30) -> keep hits in the canonical workspace box ->
    top up to ``max_candidates`` (2048) with sub-pixel rays of evenly spaced kept pixels ->
    thin to ``max_candidates`` -> exact FPS to ``num_points`` (1024) with a numba kernel
    (:func:`equimanip.geometry.farthest_point_sampling_np`).
    About 2 ms per cloud on one core of the development machine.

Point clouds are ``(n, 3)`` (xyz, world frame, metres, float32) or ``(n, 6)`` with per-point RGB
in [0, 1] taken from the colour of the geom that was hit (material colour if it has one).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from ..geometry import farthest_point_sampling_np
from ._depth import DepthCameras

__all__ = ["PointCloudConfig", "PointCloudSensor"]

_CROP_TOL = 1e-9  # canonical metres


@dataclass(kw_only=True)
class PointCloudConfig:
    """Fused point-cloud sensor settings.

    width, height: ray grid per camera; num_points: FPS output size n; max_candidates: cropped
    hits are thinned to this many evenly spaced ones before FPS (its cost is
    O(n * candidates)); rgb: append per-point geom colour; geomgroup / bodyexclude: see
    DepthCameras (e.g. leave the gripper's group out to not see it); refine (odd): when fewer
    than max_candidates pixel rays land in the workspace, some of those pixels (evenly spaced)
    cast refine² - 1 more rays on a sub-pixel grid until ~max_candidates candidates exist
    (1: off; see PointCloudSensor.candidates). So a workspace that fills a small part of the
    views still gets max_candidates points for ~max_candidates extra rays. exclude_geoms: geom
    ids whose hits are dropped after the cast (a segmented-out robot: unlike ``geomgroup`` it
    still hides what lies behind it, as in a real depth image).
    """

    width: int = 40
    height: int = 30
    num_points: int = 1024
    max_candidates: int = 2048
    refine: int = 5
    rgb: bool = False
    geomgroup: tuple[int, ...] | None = None
    bodyexclude: int = -1
    exclude_geoms: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"width and height must be > 0, got {self.width=}, {self.height=}")
        if self.num_points <= 0:
            raise ValueError(f"num_points must be > 0, got {self.num_points=}")
        if self.refine < 1 or self.refine % 2 == 0:
            raise ValueError(f"refine must be odd and >= 1, got {self.refine=}")
        if self.max_candidates < self.num_points:
            raise ValueError(
                f"max_candidates must be >= num_points, got {self.max_candidates=}, "
                f"{self.num_points=}"
            )
        if self.geomgroup is not None and len(self.geomgroup) != 6:
            raise ValueError(f"geomgroup must have 6 flags, got {self.geomgroup=}")


def _as_numpy_sim3(transform) -> tuple[np.ndarray, np.ndarray, float]:
    if transform is None:
        return np.eye(3), np.zeros(3), 1.0
    r = np.asarray(transform.rotation.detach().cpu().double().numpy())
    t = np.asarray(transform.translation.detach().cpu().double().numpy())
    s = np.asarray(transform.scale.detach().cpu().double().numpy())
    if r.shape != (3, 3) or t.shape != (3,) or s.shape != ():
        raise ValueError(f"transform must be a single Sim3 element, got rotation {r.shape}")
    return r, t, float(s)


class PointCloudSensor:
    """Fused, cropped, FPS-sampled point cloud from ray-cast depth cameras.

    workspace_bounds: (2, 3) [lo, hi] box in the canonical scene frame; transform: the scene's
    Sim3 g (``None``: identity), so a world point x is kept iff ``lo <= g^-1 . x <= hi``.
    ``__call__(data)`` -> (n, 3) or (n, 6) float32, xyz in the world frame (+ rgb in [0, 1]).
    With no hit in the workspace, every point is ``g . centre`` of the workspace (rgb 0).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        camera_names: Sequence[str],
        workspace_bounds,
        *,
        transform=None,
        config: PointCloudConfig | None = None,
    ) -> None:
        self.config = config or PointCloudConfig()
        cfg = self.config
        self.cameras = DepthCameras(
            model,
            camera_names,
            width=cfg.width,
            height=cfg.height,
            geomgroup=cfg.geomgroup,
            bodyexclude=cfg.bodyexclude,
        )
        b = np.asarray(workspace_bounds, dtype=np.float64)
        if b.shape != (2, 3) or not np.all(b[0] < b[1]):
            raise ValueError(f"workspace_bounds must be (2, 3) with lo < hi, got {b.tolist()}")
        self.bounds = b
        self._r, self._t, self._s = _as_numpy_sim3(transform)
        if cfg.refine > 1:
            self.cameras.set_subpixels(cfg.refine)
        self._geom_rgb = self._geom_colours(model)
        self._excluded = np.asarray(cfg.exclude_geoms, dtype=np.int64)

    @staticmethod
    def _geom_colours(model: mujoco.MjModel) -> np.ndarray:
        rgb = np.array(model.geom_rgba[:, :3], dtype=np.float32)
        mat = np.asarray(model.geom_matid)
        has = mat >= 0
        if has.any():
            rgb[has] = model.mat_rgba[mat[has], :3]
        return rgb

    @property
    def channels(self) -> int:
        return 6 if self.config.rgb else 3

    def to_canonical(self, x: np.ndarray) -> np.ndarray:
        """World (..., 3) -> canonical scene frame: R^T (x - t) / s."""
        return ((x - self._t) @ self._r) / self._s

    def _in_crop(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mask (m,) of world points (m, 3) inside the canonical workspace box, and g^-1 . pts."""
        can = self.to_canonical(pts)
        lo, hi = self.bounds
        # _CROP_TOL: a surface lying exactly on the box (a table side at the bound) stays in,
        # whatever the rounding of the transformed copy of the scene
        return np.all((can >= lo - _CROP_TOL) & (can <= hi + _CROP_TOL), axis=-1), can

    def _kept(self, pts: np.ndarray, geom: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mask (m,) of hits (m, 3) on geoms (m,) that are in the crop and not excluded, and
        g^-1 . pts."""
        keep, can = self._in_crop(pts)
        if self._excluded.size:
            keep &= ~np.isin(geom, self._excluded)
        return keep, can

    def _cast_kept(
        self, data: mujoco.MjData, origin: np.ndarray, rot: np.ndarray, dirs_cam: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Cast camera-frame dirs (m, 3) from a camera pose and keep the hits in the crop:
        world points, canonical points, geom ids, and the indices (into ``dirs_cam``) kept."""
        dist, geom, vec = self.cameras.rays(data, origin, rot, dirs_cam)
        hit = np.flatnonzero(geom >= 0)
        pts = origin + dist[hit, None] * vec[hit]
        keep, can = self._kept(pts, geom[hit])
        return pts[keep], can[keep], geom[hit[keep]], hit[keep]

    def candidates(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Hits inside the workspace: world (m, 3), canonical (m, 3), geom ids (m,).

        The pixel rays of every camera are cast first (m0 of them land in the workspace). If
        m0 < max_candidates and refine > 1, K = ceil((max_candidates - m0) / (refine² - 1)) of
        those m0 pixels, evenly spaced in their order, cast their sub-pixel rays, so the cost
        stays bounded by ~max_candidates extra rays whatever the scene. The choice depends only
        on counts and ray order, which the scene transform does not change. Order: pixel hits
        (camera, row-major), then sub-pixel hits (pixel, sub-ray).
        """
        cams, f = self.cameras, self.config.refine
        out_w, out_c, out_g, poses, pix = [], [], [], [], []
        for k in range(len(cams.cam_ids)):
            origin, rot = cams.pose(data, k)
            w, c, g, kept = self._cast_kept(data, origin, rot, cams.dirs_cam[k])
            out_w.append(w)
            out_c.append(c)
            out_g.append(g)
            poses.append((origin, rot))
            pix.append(kept)
        m0 = sum(len(p) for p in pix)
        target = self.config.max_candidates
        if f > 1 and 0 < m0 < target:
            n_pix = min(m0, -(-(target - m0) // (f * f - 1)))
            chosen = (np.arange(n_pix) * m0) // n_pix  # global indices into the m0 pixels
            start = 0
            for k, p in enumerate(pix):
                sel = chosen[(chosen >= start) & (chosen < start + len(p))] - start
                start += len(p)
                if sel.size == 0:
                    continue
                origin, rot = poses[k]
                dirs = cams.sub_dirs[k][p[sel]].reshape(-1, 3)
                w, c, g, _ = self._cast_kept(data, origin, rot, dirs)
                out_w.append(w)
                out_c.append(c)
                out_g.append(g)
        return np.concatenate(out_w), np.concatenate(out_c), np.concatenate(out_g)

    def __call__(self, data: mujoco.MjData) -> np.ndarray:
        pts, can, geom = self.candidates(data)
        lo, hi = self.bounds
        n = self.config.num_points
        out = np.zeros((n, self.channels), np.float32)
        if pts.shape[0] == 0:
            centre = 0.5 * (lo + hi)
            out[:, :3] = self._s * (self._r @ centre) + self._t
            return out
        m = pts.shape[0]
        cap = self.config.max_candidates
        if m > cap:
            sel = (np.arange(cap) * m) // cap  # evenly spaced, exactly cap indices
            pts, geom, can = pts[sel], geom[sel], can[sel]
        idx = farthest_point_sampling_np(can, n)
        out[:, :3] = pts[idx]
        if self.config.rgb:
            out[:, 3:] = self._geom_rgb[geom[idx]]
        return out
