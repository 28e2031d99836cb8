"""Ray-cast depth cameras, fused point clouds and the wrist camera, on a tiny hand-written MJCF.

The scene (a plane, a yawed box, a sphere on its own body, three cameras) is written directly in
world coordinates for any Sim3 g, so the transformed scene is built here, not by envs.tasks.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch

from equimanip.envs.sensors import (
    DepthCameras,
    PointCloudConfig,
    PointCloudSensor,
    WristCamera,
    farthest_point_sampling_np,
    per_ray_depth,
)
from equimanip.geometry import Sim3
from equimanip.geometry._numpy import _fps_numpy

CAMS = ("top", "left", "right")
BOX_POS, BOX_HALF, BOX_YAW = np.array([0.1, -0.05, 0.05]), np.array([0.05, 0.04, 0.05]), 0.3
SPHERE_POS, SPHERE_R = np.array([-0.08, 0.06, 0.3]), 0.03
BOUNDS = np.array([[-0.3, -0.3, -0.01], [0.3, 0.3, 0.4]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _look_at(pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera rotation (columns: camera x, y, z in the world) looking from pos to target."""
    back = pos - target
    back /= np.linalg.norm(back)
    x = np.cross([0.0, 0.0, 1.0], back)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(back, x), back], axis=1)


def scene_xml(r: np.ndarray, t: np.ndarray, s: float) -> str:
    """The test scene moved by g = (r, t, s): positions g.x, orientations r Q, lengths s L."""

    def p(x):
        return " ".join(f"{v:.17g}" for v in s * (r @ np.asarray(x)) + t)

    def ax(q):
        m = r @ q
        return " ".join(f"{v:.17g}" for v in np.concatenate([m[:, 0], m[:, 1]]))

    def sz(*v):
        return " ".join(f"{s * x:.17g}" for x in v)

    cams = {
        "top": (np.array([0.0, 0.0, 1.0]), np.eye(3)),
        "left": (np.array([0.6, 0.7, 0.6]), _look_at(np.array([0.6, 0.7, 0.6]), np.zeros(3))),
        "right": (np.array([0.5, -0.8, 0.7]), _look_at(np.array([0.5, -0.8, 0.7]), np.zeros(3))),
    }
    cam_xml = "\n".join(
        f'<camera name="{n}" pos="{p(c)}" xyaxes="{ax(q)}" fovy="45"/>'
        for n, (c, q) in cams.items()
    )
    return f"""
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" pos="{p([0, 0, 0])}" xyaxes="{ax(np.eye(3))}"
          size="{sz(1, 1)} 0.1" rgba="0.5 0.5 0.5 1"/>
    <geom name="box" type="box" pos="{p(BOX_POS)}" xyaxes="{ax(_rz(BOX_YAW))}"
          size="{sz(*BOX_HALF)}" rgba="1 0 0 1"/>
    <body name="grip" pos="{p(SPHERE_POS)}" xyaxes="{ax(np.eye(3))}">
      <geom name="ball" type="sphere" size="{sz(SPHERE_R)}" rgba="0 0 1 1"/>
      <camera name="wrist" pos="{sz(0, 0, -0.04)}"/>
    </body>
    {cam_xml}
  </worldbody>
</mujoco>"""


def build(g: Sim3 | None = None):
    if g is None:
        r, t, s = np.eye(3), np.zeros(3), 1.0
    else:
        r, t, s = g.rotation.numpy(), g.translation.numpy(), float(g.scale)
    m = mujoco.MjModel.from_xml_string(scene_xml(r, t, s))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


def _analytic_top_depth(dirs: np.ndarray, with_sphere: bool) -> np.ndarray:
    """Exact ray lengths from (0, 0, 1) along unit dirs (r, 3): plane z=0, the box, the sphere."""
    o = np.array([0.0, 0.0, 1.0])
    best = np.where(dirs[:, 2] < 0, -o[2] / np.minimum(dirs[:, 2], -1e-300), np.inf)
    rb = _rz(BOX_YAW)
    lo_ = rb.T @ (o - BOX_POS)
    dl = dirs @ rb  # directions in the box frame
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-BOX_HALF - lo_) / dl
        t2 = (BOX_HALF - lo_) / dl
    tn = np.nanmax(np.minimum(t1, t2), axis=1)
    tf = np.nanmin(np.maximum(t1, t2), axis=1)
    hit_box = (tn <= tf) & (tn > 0)
    best = np.where(hit_box & (tn < best), tn, best)
    if with_sphere:
        oc = o - SPHERE_POS
        b = dirs @ oc
        disc = b * b - (oc @ oc - SPHERE_R**2)
        ts = -b - np.sqrt(np.maximum(disc, 0))
        best = np.where((disc >= 0) & (ts > 0) & (ts < best), ts, best)
    plane_ok = np.all(np.abs((o + best[:, None] * dirs)[:, :2]) <= 1.0, axis=1)
    return np.where(plane_ok | ~np.isinf(best), best, np.inf)


@pytest.mark.parametrize("exclude", [False, True])
def test_depth_matches_analytic(exclude: bool) -> None:
    m, d = build()
    grip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "grip")
    hits = per_ray_depth(m, d, ["top"], width=40, height=30, bodyexclude=grip if exclude else -1)
    cams = DepthCameras(m, ["top"], width=40, height=30)
    expect = _analytic_top_depth(cams.dirs_cam[0], with_sphere=not exclude)
    np.testing.assert_allclose(hits.depth[0], expect, rtol=1e-9, atol=1e-12)
    # the three kinds of surface are all in view, and hit points lie on the rays
    names = ("floor", "box") if exclude else ("floor", "box", "ball")
    ids = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names}
    assert set(np.unique(hits.geom[0]).tolist()) == ids, np.unique(hits.geom[0])
    np.testing.assert_allclose(
        hits.points[0],
        np.array([0, 0, 1.0]) + hits.depth[0][:, None] * cams.dirs_cam[0],
        atol=1e-12,
    )
    # camera intrinsics: vertical fov of the model camera (45 deg) spans the pixel rows
    top_row, bottom_row = cams.dirs_cam[0][0], cams.dirs_cam[0][-1]  # first and last pixels
    expect_angle = math.atan(math.tan(math.radians(22.5)) * (1 - 1 / 30))  # pixel centre
    assert abs(math.atan2(top_row[1], -top_row[2]) - expect_angle) < 1e-12, top_row
    assert abs(math.atan2(-bottom_row[1], -bottom_row[2]) - expect_angle) < 1e-12, bottom_row


def test_per_ray_depth_symmetry_under_sim3() -> None:
    m0, d0 = build()
    h0 = per_ray_depth(m0, d0, CAMS, width=32, height=24)
    gen = torch.Generator().manual_seed(3)
    for _ in range(4):
        g = Sim3.random(translation_range=1.0, scale_range=(0.5, 2.0), generator=gen)
        m1, d1 = build(g)
        h1 = per_ray_depth(m1, d1, CAMS, width=32, height=24)
        s = float(g.scale)
        np.testing.assert_array_equal(h1.geom, h0.geom)
        ok = h0.valid
        assert ok.mean() > 0.5, ok.mean()
        np.testing.assert_allclose(h1.depth[ok], s * h0.depth[ok], rtol=1e-9)
        gx = g.apply_points(torch.from_numpy(h0.points[ok])).numpy()
        np.testing.assert_allclose(h1.points[ok], gx, atol=1e-9 * s, rtol=0)


def test_point_cloud_crop_fps_and_equivariance() -> None:
    # a coarse grid, so that sub-pixel refinement is part of what is checked
    cfg = PointCloudConfig(width=16, height=12, num_points=256, max_candidates=1024, rgb=True)
    m0, d0 = build()
    sensor0 = PointCloudSensor(m0, CAMS, BOUNDS, config=cfg)
    pixel_hits = per_ray_depth(m0, d0, CAMS, width=16, height=12).points.reshape(-1, 3)
    m_pix = int(sensor0._in_crop(pixel_hits)[0].sum())
    assert 3 * m_pix < len(sensor0.candidates(d0)[0]), m_pix  # refinement is used
    pc0 = sensor0(d0)
    assert pc0.shape == (256, 6) and pc0.dtype == np.float32
    assert np.all(pc0[:, :3] >= BOUNDS[0] - 1e-6) and np.all(pc0[:, :3] <= BOUNDS[1] + 1e-6)
    assert len(np.unique(pc0[:, :3], axis=0)) == 256  # FPS picks distinct points
    red = np.all(pc0[:, 3:] == np.array([1, 0, 0], np.float32), axis=1)
    assert 0 < red.sum() < 256, red.sum()  # box points carry the box colour
    gen = torch.Generator().manual_seed(5)
    g = Sim3.random(translation_range=1.0, scale_range=(0.5, 2.0), generator=gen)
    m1, d1 = build(g)
    pc1 = PointCloudSensor(m1, CAMS, BOUNDS, transform=g, config=cfg)(d1)
    expect = g.apply_points(torch.from_numpy(pc0[:, :3]).double()).numpy()
    np.testing.assert_allclose(pc1[:, :3], expect, atol=1e-5 * float(g.scale), rtol=0)
    np.testing.assert_array_equal(pc1[:, 3:], pc0[:, 3:])


def test_subpixel_refinement() -> None:
    m, d = build()
    cams = DepthCameras(m, CAMS, width=8, height=6)
    cams.set_subpixels(3)
    fine = np.stack([cams._pixel_dirs(c, 3) for c in cams.cam_ids])  # (c, r, 9, 3)
    np.testing.assert_allclose(fine[:, :, 4], cams.dirs_cam, atol=1e-15)  # centre = pixel ray
    np.testing.assert_allclose(np.delete(fine, 4, axis=2), cams.sub_dirs, atol=0)
    coarse = PointCloudSensor(
        m, CAMS, BOUNDS, config=PointCloudConfig(width=16, height=12, num_points=64, refine=1)
    )
    fine_s = PointCloudSensor(
        m, CAMS, BOUNDS, config=PointCloudConfig(width=16, height=12, num_points=64, refine=5)
    )
    pc, _, _ = coarse.candidates(d)
    pf, cf, gf = fine_s.candidates(d)
    # refinement tops the pixel hits up to ~max_candidates (2048), not more
    assert 0 < len(pc) < 1500 < len(pf) <= 2048 + 24, (len(pf), len(pc))
    assert set(map(tuple, pc.round(12))) <= set(map(tuple, pf.round(12)))
    keep, _ = fine_s._in_crop(pf)
    assert keep.all() and (gf >= 0).all()


def test_fps_exact_and_deterministic() -> None:
    rng = np.random.default_rng(0)
    p = rng.random((700, 3)) * np.array([1.0, 0.5, 0.05])
    idx = farthest_point_sampling_np(p, 128)
    np.testing.assert_array_equal(idx, _fps_numpy(p, 128, 0))
    np.testing.assert_array_equal(idx, farthest_point_sampling_np(p, 128))
    np.testing.assert_array_equal(
        farthest_point_sampling_np(p[:5], 12), np.resize(_fps_numpy(p[:5], 5, 0), 12)
    )
    with pytest.raises(ValueError, match="k must be"):
        farthest_point_sampling_np(p, 0)
    # the same algorithm as equimanip.nn's batched torch FPS (start at index 0)
    from equimanip.nn._points import farthest_point_sampling

    ref = farthest_point_sampling(torch.from_numpy(p)[None], 128, start="first")[0].numpy()
    np.testing.assert_array_equal(idx, ref)


def test_bad_inputs() -> None:
    m, _ = build()
    with pytest.raises(ValueError, match="camera 'nope'"):
        DepthCameras(m, ["nope"])
    with pytest.raises(ValueError, match="max_candidates"):
        PointCloudConfig(num_points=64, max_candidates=32)
    with pytest.raises(ValueError, match="workspace_bounds"):
        PointCloudSensor(m, CAMS, [[0, 0, 0], [0, 1, 1]])
    with pytest.raises(ValueError, match="camera 'nope'"):
        WristCamera(m, "nope")


def test_wrist_rgb_renders_and_closes() -> None:
    m, d = build()
    cam = WristCamera(m, "wrist")
    img = cam.render(d)
    assert img.shape == (84, 84, 3) and img.dtype == np.uint8
    assert img.std() > 1.0  # not a blank frame: the box and floor are in view
    cam.close()
    assert cam._renderer is None
    with WristCamera(m, "wrist", width=32, height=24) as c2:
        assert c2.render(d).shape == (24, 32, 3)


@pytest.mark.parametrize("scale_range", [(1.0, 1.0), (0.5, 2.0)], ids=["se3", "sim3"])
def test_suite_task_readings_map_by_g(scale_range) -> None:
    """On a real task: per-ray depth x s, hit points g.x, and the observed cloud g . cloud."""
    from equimanip.envs import make
    from equimanip.envs._scene import CAMERA_NAMES

    g = Sim3.random(
        translation_range=1.0, scale_range=scale_range, generator=torch.Generator().manual_seed(11)
    )
    env0 = make("stack_blocks", seed=4, n_points=256)
    env1 = make("stack_blocks", seed=4, n_points=256, transform=g)
    obs0, _ = env0.reset(seed=4)
    obs1, _ = env1.reset(seed=4)
    u0, u1 = env0.unwrapped, env1.unwrapped
    h0 = per_ray_depth(u0.model, u0.data, CAMERA_NAMES, width=24, height=18)
    h1 = per_ray_depth(u1.model, u1.data, CAMERA_NAMES, width=24, height=18)
    s = float(g.scale)
    np.testing.assert_array_equal(h1.geom, h0.geom)
    ok = h0.valid
    np.testing.assert_allclose(h1.depth[ok], s * h0.depth[ok], rtol=1e-7)
    gx = g.apply_points(torch.from_numpy(h0.points[ok])).numpy()
    np.testing.assert_allclose(h1.points[ok], gx, atol=1e-7 * s, rtol=0)
    pc0 = torch.from_numpy(obs0["point_cloud"]).double()
    np.testing.assert_allclose(
        obs1["point_cloud"], g.apply_points(pc0).numpy(), atol=2e-5 * s, rtol=0
    )
    env0.close()
    env1.close()


def test_wrist_rgb_without_gl_says_what_to_do(monkeypatch) -> None:
    m, d = build()

    def no_gl(*a, **k):
        raise mujoco.FatalError("gladLoadGL error")

    monkeypatch.setattr(mujoco, "Renderer", no_gl)
    samples = int(m.vis.quality.offsamples)
    cam = WristCamera(m, "wrist")
    with pytest.raises(RuntimeError, match="MUJOCO_GL=egl"):
        cam.render(d)
    assert m.vis.quality.offsamples == samples  # the model's setting is restored
