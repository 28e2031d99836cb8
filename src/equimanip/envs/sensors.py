"""Sensors: ray-cast depth cameras -> fused point clouds (no GL), and a wrist RGB camera (EGL).

One module per job, re-exported here:

- :mod:`._depth`: :class:`DepthCameras`, :class:`RayHits`, :func:`per_ray_depth` (pixel rays
  cast with ``mj_multiRay``; depth in metres along unit world-frame rays);
- :mod:`._point_cloud`: :class:`PointCloudConfig`, :class:`PointCloudSensor` (crop in the
  canonical frame, sub-pixel top-up, exact FPS; the symmetry argument is in its docstring);
- :mod:`._wrist`: :class:`WristCamera` (``mujoco.Renderer``);
- farthest point sampling on numpy arrays (numba) lives in :mod:`equimanip.geometry`
  (:func:`~equimanip.geometry.farthest_point_sampling_np`).

Point clouds are ``(n, 3)`` (xyz, world frame, metres, float32) or ``(n, 6)`` with per-point RGB
in [0, 1] taken from the colour of the geom that was hit (material colour if it has one).
"""

from __future__ import annotations

from ..geometry import farthest_point_sampling_np
from ._depth import DepthCameras, RayHits, per_ray_depth
from ._point_cloud import PointCloudConfig, PointCloudSensor
from ._wrist import WristCamera

__all__ = [
    "DepthCameras",
    "PointCloudConfig",
    "PointCloudSensor",
    "RayHits",
    "WristCamera",
    "farthest_point_sampling_np",
    "per_ray_depth",
]
