"""The viser app: one episode in the browser, a time slider, and a run's predictions beside the
demonstration.

Drawn at the slider's step t (world frame; the scene's +z is up):

- ``/cloud``: the point cloud of step t, in its colours (``point_rgb``, the cloud's rgb
  channels, or its height);
- ``/gripper``: the gripper's frame from ``agent_pos`` (x red, y green, z blue);
- ``/demo/track``: the demonstrated target positions of the whole episode (grey), and
  ``/demo/window`` the next ones from t (green), ``/demo/target`` the pose of action t
  (green origin); ``/demo/keyframes`` the recorded keyframe poses;
- with a run: ``/pred/chunk`` the predicted chunk's positions from its ``action_start``
  (orange) and ``/pred/target`` its first pose (orange origin); for a keyframe policy, the
  line from the gripper to the predicted keyframe and its pose.

viser serves its prebuilt client from its own package: the page needs no network.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from .scene import (
    EpisodeScene,
    check_step,
    demo_window,
    prediction_track,
    scene_bounds,
    track_segments,
    wxyz,
)

__all__ = ["DEMO_RGB", "PRED_RGB", "TRACK_RGB", "EpisodeViewer"]

DEMO_RGB = (40, 160, 60)  # demonstrated actions
PRED_RGB = (235, 110, 20)  # predicted actions
TRACK_RGB = (150, 150, 150)  # the whole demonstrated track
_NO_SEGMENT = np.zeros((1, 2, 3), np.float32)  # stand-in for an empty polyline (hidden)


class EpisodeViewer:
    """Serve ``scene`` on ``http://host:port`` with a step slider.

    Args:
        scene: the episode's arrays (:func:`~equimanip.view.scene.episode_scene`).
        predictions: ``step -> (h, 10)`` world-frame actions (a
            :class:`~equimanip.view.predict.RunPredictions`), called when the slider reaches a
            step; ``kind``, ``action_start`` and ``name`` attributes are read when present.
        host, port: where to listen (port 0: a free one; viser moves on to the next port
            when the one asked for is taken, so read :attr:`port`).
        step: the step shown first.
        point_size: point diameter in metres (default: 2% of the scene's radius).
        label: the panel's title.

    The server starts listening in a thread at construction; :meth:`close` stops it.
    """

    def __init__(
        self,
        scene: EpisodeScene,
        *,
        predictions: Callable[[int], np.ndarray] | None = None,
        host: str = "127.0.0.1",
        port: int = 8080,
        step: int = 0,
        point_size: float | None = None,
        label: str | None = None,
    ) -> None:
        import viser

        check_step(scene, step)
        if point_size is not None and not point_size > 0:
            raise ValueError(f"point_size={point_size} must be > 0 (metres)")
        self.scene, self.predictions = scene, predictions
        self.step = step
        center, radius = scene_bounds(scene)
        self.point_size = float(point_size or 0.02 * radius)
        self._axis = 0.12 * radius  # frame axis length
        self._thick = 0.006 * radius
        self._lock = threading.Lock()
        self.server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
        s = self.server
        s.initial_camera.position = tuple(center + radius * np.array([1.2, -1.2, 0.9]))
        s.initial_camera.look_at = tuple(center)
        self._nodes: dict[str, Any] = {}
        self._add_nodes(step)
        self._info = s.gui.add_markdown("")
        self.slider = s.gui.add_slider("step", 0, scene.n_steps - 1, 1, step)
        self.slider.on_update(lambda _event: self.show(int(self.slider.value)))
        self.show(step)

    # ---------------------------------------------------------------- public
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{f'[{host}]' if ':' in host else host}:{self.port}/"

    def show(self, step: int) -> None:
        """Draw step ``step`` (the slider calls this; the prediction is computed on first use).
        A prediction that fails is reported in the panel; the demonstration stays drawn."""
        sc = check_step(self.scene, step)
        with self._lock:
            # predicted before the atomic block: a slow policy does not hold back messages
            pred, error = self._predict(sc) if self.predictions is not None else (None, None)
            with self.server.atomic():
                self._draw(sc, pred, error)

    def close(self) -> None:
        """Stop the server (its port is free again)."""
        self.server.stop()

    # ---------------------------------------------------------------- drawing
    def _draw(self, sc: int, pred: np.ndarray | None, error: str | None) -> None:
        """Step ``sc``'s cloud, gripper, demo window, prediction and panel text."""
        self.step = sc
        n = self._nodes
        n["cloud"].points = self.scene.points[sc]
        n["cloud"].colors = self.scene.colors[sc]
        if "gripper" in n:
            n["gripper"].position = self.scene.gripper_pos[sc]
            n["gripper"].wxyz = wxyz(self.scene.gripper_rot[sc])
        if "demo_target" in n:
            n["demo_target"].position = self.scene.action_pos[sc]
            n["demo_target"].wxyz = wxyz(self.scene.action_rot[sc])
            window = demo_window(self.predictions)
            self._set_polyline("demo_window", self.scene.action_pos[sc : sc + window])
        if self.predictions is not None:
            self._draw_prediction(sc, pred)
        self._info.content = self._describe(sc, error)

    def _add_nodes(self, step: int) -> None:
        s, sc, n = self.server.scene, self.scene, self._nodes
        n["cloud"] = s.add_point_cloud(
            "/cloud",
            sc.points[step],
            sc.colors[step],
            point_size=self.point_size,
            point_shading="flat",  # the stored colours as they are
            precision="float32",  # float16 loses millimetres a metre from the origin
        )
        frame = {"axes_length": self._axis, "axes_radius": self._axis / 12}
        if sc.gripper_pos is not None:
            n["gripper"] = s.add_frame("/gripper", **frame)
        if sc.action_pos is not None:
            s.add_line_segments(
                "/demo/track", track_segments(sc.action_pos), TRACK_RGB, thickness=self._thick / 2
            )
            n["demo_window"] = s.add_line_segments(
                "/demo/window", _NO_SEGMENT, DEMO_RGB, thickness=self._thick
            )
            n["demo_target"] = s.add_frame("/demo/target", origin_color=DEMO_RGB, **frame)
            if sc.keyframes is not None and len(sc.keyframes):
                k = sc.keyframes
                s.add_batched_axes(
                    "/demo/keyframes",
                    wxyz(sc.action_rot[k]),
                    sc.action_pos[k],
                    axes_length=self._axis / 2,
                    axes_radius=self._axis / 30,
                )
        if self.predictions is not None:
            n["pred_chunk"] = s.add_line_segments(
                "/pred/chunk", _NO_SEGMENT, PRED_RGB, thickness=self._thick
            )
            n["pred_target"] = s.add_frame("/pred/target", origin_color=PRED_RGB, **frame)

    def _set_polyline(self, key: str, points: np.ndarray) -> None:
        seg = track_segments(points)
        node = self._nodes[key]
        node.visible = len(seg) > 0
        if len(seg):
            node.points = seg

    def _predict(self, step: int) -> tuple[np.ndarray | None, str | None]:
        """(prediction (h, 10), None), or (None, the error) for the panel."""
        try:
            return np.asarray(self.predictions(step), dtype=np.float64), None
        except Exception as err:  # a GUI callback: report it in the panel, keep serving
            return None, f"{type(err).__name__}: {err}"

    def _draw_prediction(self, step: int, pred: np.ndarray | None) -> None:
        chunk, target = self._nodes["pred_chunk"], self._nodes["pred_target"]
        if pred is None:
            chunk.visible = target.visible = False
            return
        p = self.predictions
        line, pos, rot = prediction_track(
            self.scene,
            step,
            pred,
            kind=getattr(p, "kind", "chunk"),
            action_start=int(getattr(p, "action_start", 0)),
        )
        self._set_polyline("pred_chunk", line)
        target.visible = True
        target.position, target.wxyz = pos, wxyz(rot)

    def _describe(self, step: int, error: str | None) -> str:
        sc = self.scene
        lines = [f"**episode {sc.episode}**, step {step} of {sc.n_steps - 1}"]
        if sc.instruction:
            lines.append(f"instruction: *{sc.instruction}*")
        if sc.opening is not None:
            lines.append(f"finger opening: {sc.opening[step]:.2f}")
        if sc.finger_cmd is not None:
            lines.append(f"demo finger command: {'close' if sc.finger_cmd[step] > 0 else 'open'}")
        lines.append(f"colours: {sc.colored_by}")
        if self.predictions is not None:
            kind = getattr(self.predictions, "kind", "chunk")
            name = getattr(self.predictions, "name", "run")
            lines.append(f"run `{name}` ({kind}): orange; demonstration: green")
            if error:
                lines.append(f"prediction failed: {error}")
        return "\n\n".join(lines)
