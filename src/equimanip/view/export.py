"""Static exports of an episode for reports: a PNG (matplotlib, several steps side by side) or
one self-contained HTML file (an inline canvas script: drag to rotate, wheel to zoom, a step
slider; no network, no external file).

Both draw what the viewer draws (see :mod:`equimanip.view.server`): the cloud in its colours,
the gripper's frame (x red, y green, z blue), the demonstrated track (grey) and the next
demonstrated actions (green), and a run's predictions (orange) when given. Files are written
atomically: rendered in memory, written to a temporary sibling, renamed over ``path``; a
failure leaves what was at ``path`` untouched and no temporary file.
"""

from __future__ import annotations

import base64
import io
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from equimanip.io import write_bytes_atomic, write_text_atomic

from .scene import EpisodeScene, check_step, demo_window, prediction_track, scene_bounds

__all__ = ["EXPORT_SUFFIXES", "default_steps", "export_html", "export_png", "export_scene"]

EXPORT_SUFFIXES = (".png", ".html", ".htm")
_DEMO, _PRED, _TRACK = "#28a03c", "#eb6e14", "#969696"
_AXES = ("#e03030", "#30b030", "#3050e0")

Predictions = Callable[[int], np.ndarray]


def default_steps(scene: EpisodeScene, n: int) -> list[int]:
    """``n`` steps evenly spaced from the first to the last (fewer for a short episode)."""
    if n < 1:
        raise ValueError(f"n={n} steps must be >= 1")
    return sorted({int(round(x)) for x in np.linspace(0, scene.n_steps - 1, n)})


def _checked_steps(scene: EpisodeScene, steps: Sequence[int] | None, n_default: int | None):
    if steps is None:
        return list(range(scene.n_steps)) if n_default is None else default_steps(scene, n_default)
    if len(steps) == 0:
        raise ValueError("steps=() is empty: give at least one step to export")
    return [check_step(scene, int(t)) for t in steps]


def _check_path(path: str | os.PathLike, suffixes: Sequence[str]) -> Path:
    path = Path(path)
    if path.suffix.lower() not in suffixes:
        raise ValueError(f"export path={str(path)!r} must end in one of {list(suffixes)}")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"export path={str(path)!r}: directory {str(parent)!r} does not exist")
    if path.is_dir():
        raise ValueError(f"export path={str(path)!r} is a directory")
    return path


def _prediction_line(scene: EpisodeScene, predictions: Predictions, step: int) -> np.ndarray:
    """The predicted positions (k, 3) drawn at ``step``."""
    line, _, _ = prediction_track(
        scene,
        step,
        np.asarray(predictions(step), dtype=np.float64),
        kind=getattr(predictions, "kind", "chunk"),
        action_start=int(getattr(predictions, "action_start", 0)),
    )
    return line


# ------------------------------------------------------------------------- PNG
def export_png(
    scene: EpisodeScene,
    path: str | os.PathLike,
    *,
    steps: Sequence[int] | None = None,
    predictions: Predictions | None = None,
    n_panels: int = 4,
    dpi: int = 100,
) -> Path:
    """Write a PNG of ``steps`` (default: ``n_panels`` evenly spaced) side by side, one 3-D
    panel each. Returns the path. ValueError names a bad path or step."""
    path = _check_path(path, (".png",))
    steps = _checked_steps(scene, steps, n_panels)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    center, radius = scene_bounds(scene)
    fig = Figure(figsize=(3.6 * len(steps), 3.9), dpi=dpi)
    for i, t in enumerate(steps):
        ax = fig.add_subplot(1, len(steps), i + 1, projection="3d")
        _draw_panel(ax, scene, t, predictions)
        for set_lim, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), center):
            set_lim(c - radius, c + radius)  # one cube for every panel: steps compare
        ax.set_box_aspect((1, 1, 1))
        ax.set_title(f"step {t}", fontsize=10)
        ax.tick_params(labelsize=6)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.02, top=0.82, wspace=0.05)
    title = f"episode {scene.episode}" + (f": {scene.instruction}" if scene.instruction else "")
    legend = "grey: demo track, green: next demo actions"
    legend += ", orange: predicted" if predictions is not None else ""
    fig.suptitle(f"{title}\n{legend}", fontsize=10)
    buf = io.BytesIO()
    FigureCanvasAgg(fig).print_png(buf)
    write_bytes_atomic(path, buf.getvalue())
    return path


def _draw_panel(ax, scene: EpisodeScene, t: int, predictions: Predictions | None) -> None:
    """Step ``t`` on a matplotlib 3-D axes: cloud, tracks, gripper axes, prediction."""
    p = scene.points[t]
    size = max(1.0, 3000.0 / p.shape[0])  # marker area (pt^2): a denser cloud, smaller dots
    ax.scatter(*p.T, c=scene.colors[t] / 255.0, s=size, depthshade=False, linewidths=0)
    if scene.action_pos is not None:
        ax.plot(*scene.action_pos.T, color=_TRACK, lw=0.8)
        ax.plot(*scene.action_pos[t : t + demo_window(predictions)].T, color=_DEMO, lw=2)
    if scene.gripper_pos is not None:
        length = 0.15 * scene_bounds(scene)[1]
        for axis, color in zip(scene.gripper_rot[t].T, _AXES):  # columns: x, y, z axes
            seg = np.stack([scene.gripper_pos[t], scene.gripper_pos[t] + length * axis])
            ax.plot(*seg.T, color=color, lw=2)
    if predictions is not None:
        line = _prediction_line(scene, predictions, t)
        ax.plot(*line.T, color=_PRED, lw=2, marker="o", ms=2)


# ------------------------------------------------------------------------- HTML
def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def html_payload(
    scene: EpisodeScene, steps: Sequence[int], predictions: Predictions | None = None
) -> dict:
    """The data an HTML export embeds (JSON-serialisable): points as base64 float32
    (s, n, 3) little-endian, colours base64 uint8 (s, n, 3), the rest as lists."""
    center, radius = scene_bounds(scene)
    s = list(steps)
    out: dict = {
        "episode": scene.episode,
        "instruction": scene.instruction or "",
        "steps": s,
        "n_points": int(scene.points.shape[1]),
        "center": center.tolist(),
        "radius": radius,
        "points": _b64(scene.points[s].astype("<f4")),
        "colors": _b64(scene.colors[s].astype(np.uint8)),
        "track": None if scene.action_pos is None else scene.action_pos.tolist(),
        "window": None,
        "gripper": None,
        "pred": None,
    }
    if scene.action_pos is not None:
        w = demo_window(predictions)
        out["window"] = [scene.action_pos[t : t + w].tolist() for t in s]
    if scene.gripper_pos is not None:  # the rotation's transpose: rows = the gripper's axes
        out["gripper"] = [
            [scene.gripper_pos[t].tolist(), scene.gripper_rot[t].T.tolist()] for t in s
        ]
    if predictions is not None:
        out["pred"] = [_prediction_line(scene, predictions, t).tolist() for t in s]
    return out


def export_html(
    scene: EpisodeScene,
    path: str | os.PathLike,
    *,
    steps: Sequence[int] | None = None,
    predictions: Predictions | None = None,
) -> Path:
    """Write one self-contained HTML page of ``steps`` (default: every step) with a slider.
    Returns the path. ValueError names a bad path or step."""
    path = _check_path(path, (".html", ".htm"))
    steps = _checked_steps(scene, steps, None)
    data = json.dumps(html_payload(scene, steps, predictions), separators=(",", ":"))
    title = f"equimanip view: episode {scene.episode}"
    page = _HTML.replace("__TITLE__", _escape(title)).replace(
        "__DATA__", data.replace("</", "<\\/")
    )
    write_text_atomic(path, page)
    return path


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def export_scene(
    scene: EpisodeScene,
    path: str | os.PathLike,
    *,
    steps: Sequence[int] | None = None,
    predictions: Predictions | None = None,
) -> Path:
    """:func:`export_png` or :func:`export_html`, chosen by ``path``'s suffix."""
    suffix = Path(path).suffix.lower()
    if suffix == ".png":
        return export_png(scene, path, steps=steps, predictions=predictions)
    if suffix in (".html", ".htm"):
        return export_html(scene, path, steps=steps, predictions=predictions)
    raise ValueError(f"export path={str(path)!r} must end in one of {list(EXPORT_SUFFIXES)}")


# The page: a 2-D canvas, orthographic view turned by yaw / pitch about the scene's centre
# (+z up), points painted far to near. Kept free of any URL: it must open offline.
_HTML = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>__TITLE__</title>
<style>
body{margin:0;font:13px sans-serif;background:#fff;color:#222;overflow:hidden}
#bar{padding:6px 10px;display:flex;gap:12px;align-items:center;flex-wrap:wrap}
#view{display:block;cursor:grab}
</style></head><body>
<div id="bar"><b>__TITLE__</b><span id="instr"></span>
<label>step <input id="step" type="range" min="0" value="0"></label><span id="label"></span>
<span>grey: demo track &middot; green: next demo actions &middot; orange: predicted &middot;
drag: rotate &middot; wheel: zoom</span></div>
<canvas id="view"></canvas>
<script id="data" type="application/json">__DATA__</script>
<script>
"use strict";
const D = JSON.parse(document.getElementById("data").textContent);
function bytes(b64) {
  const s = atob(b64), a = new Uint8Array(s.length);
  for (let i = 0; i < s.length; i++) a[i] = s.charCodeAt(i);
  return a;
}
const P = new Float32Array(bytes(D.points).buffer), C = bytes(D.colors), N = D.n_points;
const cv = document.getElementById("view"), ctx = cv.getContext("2d");
const slider = document.getElementById("step");
slider.max = D.steps.length - 1;
document.getElementById("instr").textContent = D.instruction;
let yaw = -0.8, pitch = 0.5, zoom = 1.0, drag = null;
function resize() {
  cv.width = innerWidth;
  cv.height = Math.max(200, innerHeight - document.getElementById("bar").offsetHeight);
  draw();
}
function project(p) {
  const x = p[0] - D.center[0], y = p[1] - D.center[1], z = p[2] - D.center[2];
  const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
  const u = cy * x - sy * y, w = sy * x + cy * y;       // turn about z
  const v = cp * z - sp * w, depth = sp * z + cp * w;   // tilt about the screen's x
  const s = zoom * 0.45 * Math.min(cv.width, cv.height) / D.radius;
  return [cv.width / 2 + s * u, cv.height / 2 - s * v, depth];
}
function polyline(pts, color, width) {
  if (!pts || pts.length < 2) return;
  ctx.strokeStyle = color; ctx.lineWidth = width; ctx.beginPath();
  pts.forEach((p, i) => {
    const q = project(p);
    i ? ctx.lineTo(q[0], q[1]) : ctx.moveTo(q[0], q[1]);
  });
  ctx.stroke();
}
function draw() {
  const k = +slider.value;
  const label = D.steps[k] + " (" + (k + 1) + "/" + D.steps.length + ")";
  document.getElementById("label").textContent = label;
  ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, cv.width, cv.height);
  const order = [], base = k * N;
  for (let i = 0; i < N; i++) {
    const j = 3 * (base + i);
    order.push([project([P[j], P[j + 1], P[j + 2]]), 3 * (base + i)]);
  }
  order.sort((a, b) => b[0][2] - a[0][2]);
  const r = Math.max(2, 2.5 * zoom * Math.sqrt(2000 / N));
  for (const [q, j] of order) {
    ctx.fillStyle = "rgb(" + C[j] + "," + C[j + 1] + "," + C[j + 2] + ")";
    ctx.fillRect(q[0] - r / 2, q[1] - r / 2, r, r);
  }
  polyline(D.track, "#969696", 1);
  if (D.window) polyline(D.window[k], "#28a03c", 3);
  if (D.pred) polyline(D.pred[k], "#eb6e14", 3);
  if (D.gripper) {
    const [o, axes] = D.gripper[k], L = 0.15 * D.radius;
    ["#e03030", "#30b030", "#3050e0"].forEach((c, a) =>
      polyline([o, [o[0] + L * axes[a][0], o[1] + L * axes[a][1], o[2] + L * axes[a][2]]], c, 3));
  }
}
slider.oninput = draw;
cv.onmousedown = e => { drag = [e.clientX, e.clientY, yaw, pitch]; };
onmouseup = () => { drag = null; };
onmousemove = e => {
  if (!drag) return;
  yaw = drag[2] + (e.clientX - drag[0]) * 0.01;
  pitch = Math.max(-1.5, Math.min(1.5, drag[3] + (e.clientY - drag[1]) * 0.01));
  draw();
};
cv.onwheel = e => { e.preventDefault(); zoom *= Math.exp(-e.deltaY * 0.001); draw(); };
onresize = resize;
resize();
</script></body></html>
"""
