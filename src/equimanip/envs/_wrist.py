"""The wrist RGB camera: a model camera rendered through ``mujoco.Renderer`` (EGL / OSMesa /
GLFW)."""

from __future__ import annotations

import os

import mujoco
import numpy as np

__all__ = ["WristCamera"]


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
