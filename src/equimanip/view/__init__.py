"""equimanip.view: a store's episodes (and a run's predictions) in 3-D, in the browser (viser)
or as a static PNG / HTML export.

    from equimanip.view import episode_scene, open_view_store, export_scene
    scene = episode_scene(open_view_store("demos.zarr"), 0)
    export_scene(scene, "episode0.png")

The browser app is :class:`equimanip.view.server.EpisodeViewer` (imports viser when used).
"""

from .export import export_html, export_png, export_scene
from .scene import (
    HEIGHT_COLORMAP,
    EpisodeScene,
    action_poses,
    check_episode,
    check_step,
    episode_scene,
    gripper_poses,
    height_colors,
    open_view_store,
    point_colors,
    rgb_to_uint8,
    scene_bounds,
    track_segments,
    wxyz,
)

__all__ = [
    "HEIGHT_COLORMAP",
    "EpisodeScene",
    "action_poses",
    "check_episode",
    "check_step",
    "episode_scene",
    "export_html",
    "export_png",
    "export_scene",
    "gripper_poses",
    "height_colors",
    "open_view_store",
    "point_colors",
    "rgb_to_uint8",
    "scene_bounds",
    "track_segments",
    "wxyz",
]
