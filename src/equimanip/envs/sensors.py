"""Sensors: ray-cast depth cameras -> fused point clouds (no GL), and a wrist RGB camera (EGL).

Depth cameras
    Each named MuJoCo camera casts a fixed ``height x width`` grid of rays through the pixel
    centres, with the camera's vertical field of view ``fovy`` (MuJoCo's convention: the camera
    looks along its local -z, +y is up, +x is right; horizontal fov follows from the aspect
    ratio). Rays are cast with ``mujoco.mj_multiRay`` from the camera's world position, so no GL
    context is needed. Ray directions are unit vectors in the world frame, hence the per-ray
    *depth* is a Euclidean distance in metres along the ray (``z_depth = depth * cos``).

Symmetry
    Under a scene transform g = (R, t, s) the camera moves with the scene and its rays rotate by
    R: the same ray hits the same geom at depth ``s * depth`` and at the world point ``g . x``.
    The workspace crop is done in the canonical (scene) frame, ``g^-1 . x``, and farthest point
    sampling runs on the canonical coordinates, so the sampled cloud is ``g`` applied to the
    canonical cloud (up to floating point; near-ties in FPS and points on the crop box are
    decided with small tolerances so rounding does not flip them).

Point-cloud pipeline (PointCloudSensor, per control step)
    pixel rays of each camera (default 40 x 30) -> keep hits in the canonical workspace box ->
    top up to ``max_candidates`` (2048) with sub-pixel rays of evenly spaced kept pixels ->
    thin to ``max_candidates`` -> exact FPS to ``num_points`` (1024) with a numba kernel.
    About 2 ms per cloud on one core of the development machine.

Point clouds are ``(n, 3)`` (xyz, world frame, metres, float32) or ``(n, 6)`` with per-point RGB
in [0, 1] taken from the colour of the geom that was hit (material colour if it has one).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

__all__ = [
    "DepthCameras",
    "PointCloudConfig",
    "PointCloudSensor",
    "RayHits",
    "WristCamera",
    "farthest_point_sampling_np",
    "per_ray_depth",
]

_CUTOFF = 1e4  # metres: rays ignore geoms farther than this (every scene here is far smaller)
# FPS ties: squared distances within this relative gap of the maximum count as equal and the
# smallest index wins, so rounding noise (a transformed scene) does not flip the choice.
_TIE = 1e-9
_CROP_TOL = 1e-9  # canonical metres


# ---------------------------------------------------------------------------------- FPS kernel
def _fps_numpy(p: np.ndarray, k: int, start: int) -> np.ndarray:  # slow reference (no numba)
    md = np.full(p.shape[0], np.inf)
    idx = np.empty(k, np.int64)
    i = start
    for j in range(k):
        idx[j] = i
        d = p - p[i]
        np.minimum(md, np.einsum("ij,ij->i", d, d), out=md)
        i = int(np.flatnonzero(md >= md.max() * (1.0 - _TIE))[0])
    return idx


def _fps_bucket_py(p, k, start, per_cell, tie):  # pragma: no cover - compiled by numba below
    """Exact FPS (same indices as the plain algorithm, near-ties -> smallest index), bucketed.

    Points are binned into a uniform grid; after a new sample at c, a cell can only change if
    the distance from c to the cell's bounding box is below the cell's current maximum of the
    min-distances, so far-away cells are skipped. Indices are those of the plain algorithm.
    """
    n = p.shape[0]
    lo = np.empty(3)
    ext = np.empty(3)
    for a in range(3):
        lo[a] = p[:, a].min()
        ext[a] = max(p[:, a].max() - lo[a], 1e-12)
    g = max(1, int(math.ceil((n / per_cell) ** (1.0 / 3.0))))
    cid = np.empty(n, np.int64)
    for q in range(n):
        c = 0
        for a in range(3):
            v = int((p[q, a] - lo[a]) / ext[a] * g)
            if v >= g:
                v = g - 1
            c = c * g + v
        cid[q] = c
    order = np.argsort(cid, kind="mergesort")
    nc = g * g * g
    cs = np.zeros(nc + 1, np.int64)
    for q in range(n):
        cs[cid[q] + 1] += 1
    for c in range(nc):
        cs[c + 1] += cs[c]
    ps = np.empty((n, 3))
    for q in range(n):
        for a in range(3):
            ps[q, a] = p[order[q], a]
    bmin = np.full((nc, 3), np.inf)
    bmax = np.full((nc, 3), -np.inf)
    for c in range(nc):
        for q in range(cs[c], cs[c + 1]):
            for a in range(3):
                bmin[c, a] = min(bmin[c, a], ps[q, a])
                bmax[c, a] = max(bmax[c, a], ps[q, a])
    md = np.full(n, np.inf)
    cmax = np.full(nc, -1.0)  # max of md in the cell (-1: empty cell)
    for c in range(nc):
        if cs[c + 1] > cs[c]:
            cmax[c] = np.inf
    s = 0
    for q in range(n):
        if order[q] == start:
            s = q
    idx = np.empty(k, np.int64)
    for j in range(k):
        idx[j] = order[s]
        x0 = ps[s, 0]
        y0 = ps[s, 1]
        z0 = ps[s, 2]
        for c in range(nc):
            if cmax[c] < 0.0:
                continue
            d2 = 0.0
            for a in range(3):
                v = ps[s, a]
                if v < bmin[c, a]:
                    d2 += (bmin[c, a] - v) ** 2
                elif v > bmax[c, a]:
                    d2 += (v - bmax[c, a]) ** 2
            if d2 >= cmax[c]:
                continue
            best = -1.0
            for q in range(cs[c], cs[c + 1]):
                dx = ps[q, 0] - x0
                dy = ps[q, 1] - y0
                dz = ps[q, 2] - z0
                d = dx * dx + dy * dy + dz * dz
                if d < md[q]:
                    md[q] = d
                best = max(best, md[q])
            cmax[c] = best
        top = cmax.max()
        thr = top * (1.0 - tie)
        first = n
        for c in range(nc):
            if cmax[c] >= thr:
                for q in range(cs[c], cs[c + 1]):
                    if md[q] >= thr and order[q] < first:
                        first = order[q]
                        s = q
    return idx


try:  # numba compiles the kernel once (cached on disk); without it the numpy loop is used
    import numba as _numba
except ImportError:  # pragma: no cover
    _fps_bucket = None
else:
    try:
        _fps_bucket = _numba.njit(cache=True, nogil=True)(_fps_bucket_py)
    except Exception:  # pragma: no cover - no writable cache location: compile per process
        _fps_bucket = _numba.njit(nogil=True)(_fps_bucket_py)


def farthest_point_sampling_np(points: np.ndarray, k: int, *, start: int = 0) -> np.ndarray:
    """Deterministic farthest point sampling: (n, 3) -> (k,) int64 indices, first = ``start``.

    Exactly the greedy algorithm: each next index maximises the distance to those chosen; squared
    distances within a relative 1e-9 of the maximum count as ties, won by the smallest index (so
    the choice is stable under rounding, e.g. of a transformed copy of the cloud). ``k > n``
    repeats the FPS order cyclically. Any frame. Compiled with numba (a ~1-10 s one-time
    compile, cached on disk); without numba a slow numpy loop gives the same indices.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
        raise ValueError(f"points must be (n>0, 3), got {points.shape}")
    if k <= 0:
        raise ValueError(f"k must be > 0, got {k}")
    n = points.shape[0]
    if not 0 <= start < n:
        raise ValueError(f"start must be in [0, {n}), got {start}")
    m = min(k, n)
    if _fps_bucket is not None:
        idx = _fps_bucket(points, m, start, 64, _TIE)
    else:  # pragma: no cover
        idx = _fps_numpy(points, m, start)
    return np.resize(idx, k) if k > n else idx


# ---------------------------------------------------------------------------------- depth rays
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


# ---------------------------------------------------------------------------------- point cloud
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
            dist, geom, vec = cams.rays(data, origin, rot, cams.dirs_cam[k])
            hit = np.flatnonzero(geom >= 0)
            pts = origin + dist[hit, None] * vec[hit]
            keep, can = self._kept(pts, geom[hit])
            out_w.append(pts[keep])
            out_c.append(can[keep])
            out_g.append(geom[hit[keep]])
            poses.append((origin, rot))
            pix.append(hit[keep])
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
                dist, geom, vec = cams.rays(data, origin, rot, dirs)
                hit = np.flatnonzero(geom >= 0)
                pts = origin + dist[hit, None] * vec[hit]
                keep, can = self._kept(pts, geom[hit])
                out_w.append(pts[keep])
                out_c.append(can[keep])
                out_g.append(geom[hit[keep]])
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


# ---------------------------------------------------------------------------------- wrist RGB
class WristCamera:
    """RGB images from a model camera through ``mujoco.Renderer`` (EGL / OSMesa / GLFW).

    The renderer is created on the first ``render`` call and released by ``close`` (also a
    context manager). ``render(data)`` -> (height, width, 3) uint8. Shadows, reflections and
    multisample anti-aliasing are off by default: without a GPU (Mesa llvmpipe) the 4096²
    shadow map alone costs ~30 ms per frame and 4x MSAA triples the remaining ~0.25 ms.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        camera: str = "wrist",
        *,
        width: int = 84,
        height: int = 84,
        shadows: bool = False,
        antialias: bool = False,
    ) -> None:
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            raise ValueError(f"camera {camera!r} is not in the model")
        if width <= 0 or height <= 0:
            raise ValueError(f"width and height must be > 0, got {width=}, {height=}")
        self.model, self.camera = model, camera
        self.width, self.height = int(width), int(height)
        self.shadows = bool(shadows)
        self.antialias = bool(antialias)
        self._renderer: mujoco.Renderer | None = None

    def _ensure(self) -> mujoco.Renderer:
        if self._renderer is None:
            q = self.model.vis.quality
            samples = q.offsamples
            if not self.antialias:
                q.offsamples = 0  # read when the GL context is made; restored right after
            try:
                self._renderer = mujoco.Renderer(self.model, self.height, self.width)
            except Exception as e:  # no GL context: say what to do
                raise RuntimeError(
                    f"cannot create an OpenGL context for camera {self.camera!r} "
                    f"(MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): set MUJOCO_GL=egl (GPU or "
                    "Mesa EGL) or MUJOCO_GL=osmesa before importing mujoco, or disable the "
                    f"wrist_rgb observation. Cause: {e}"
                ) from e
            finally:
                q.offsamples = samples
        return self._renderer

    def render(self, data: mujoco.MjData) -> np.ndarray:
        r = self._ensure()
        r.update_scene(data, camera=self.camera)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.shadows
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = self.shadows
        return np.array(r.render(), dtype=np.uint8)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> WristCamera:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # best effort; close() is the documented way
        try:
            self.close()
        except Exception:
            pass
