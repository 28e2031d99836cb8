"""The viser app without a browser: what the scene nodes hold at a step, predictions computed
only when a step is shown, a failing prediction reported in the panel."""

import urllib.request

import numpy as np
import pytest
from _view_fakes import FakeKeyframePolicy, episodes

from equimanip.data import ReplayStore
from equimanip.view import episode_scene, wxyz
from equimanip.view.predict import RunPredictions
from equimanip.view.server import EpisodeViewer


@pytest.fixture(scope="module")
def store():
    return ReplayStore.from_episodes(*episodes(1, length=10, n_points=32))


class _Recording:
    kind, horizon, action_start, name = "chunk", 4, 1, "recording"

    def __init__(self, scene):
        self.scene, self.calls = scene, []

    def __call__(self, step):
        self.calls.append(step)
        out = np.zeros((4, 10))
        out[:, :3] = self.scene.action_pos[step] + np.arange(4)[:, None] * [0, 0, 0.01]
        out[:, 3:9] = [0, 1, 0, -1, 0, 0]  # x -> y, y -> -x: a quarter turn about z
        return out


def test_the_nodes_show_the_slider_step_and_the_page_is_served(store):
    scene = episode_scene(store, 0)
    viewer = EpisodeViewer(scene, port=0, step=2, point_size=0.01)
    try:
        cloud = viewer._nodes["cloud"]
        np.testing.assert_array_equal(cloud.points, scene.points[2])
        np.testing.assert_array_equal(cloud.colors, scene.colors[2])
        assert cloud.point_size == 0.01
        viewer.slider.value = 7  # viser calls on_update (here synchronously): show(7)
        assert viewer.step == 7
        np.testing.assert_array_equal(viewer._nodes["cloud"].points, scene.points[7])
        np.testing.assert_allclose(viewer._nodes["gripper"].position, scene.gripper_pos[7])
        np.testing.assert_allclose(viewer._nodes["gripper"].wxyz, wxyz(scene.gripper_rot[7]))
        np.testing.assert_allclose(viewer._nodes["demo_target"].position, scene.action_pos[7])
        assert "step 7 of 9" in viewer._info.content
        with pytest.raises(ValueError, match="step=10 is out of range"):
            viewer.show(10)
        page = urllib.request.urlopen(viewer.url, timeout=10).read().decode()
        assert "<title>Viser</title>" in page  # viser's bundled client, from its package
    finally:
        viewer.close()


def test_predictions_are_computed_for_shown_steps_only(store):
    scene = episode_scene(store, 0)
    preds = _Recording(scene)
    viewer = EpisodeViewer(scene, predictions=preds, port=0, step=3)
    try:
        assert preds.calls == [3]
        viewer.show(5)
        assert preds.calls == [3, 5]
        chunk = preds(5)
        target = viewer._nodes["pred_target"]
        np.testing.assert_allclose(target.position, chunk[1, :3])  # from action_start on
        quarter = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
        np.testing.assert_allclose(target.wxyz, wxyz(quarter), atol=1e-12)
        seg = viewer._nodes["pred_chunk"].points
        np.testing.assert_allclose(seg[:, 0], chunk[1:-1, :3], atol=1e-6)
        assert "run `recording` (chunk)" in viewer._info.content
    finally:
        viewer.close()


def test_a_keyframe_is_drawn_from_the_gripper(store):
    scene = episode_scene(store, 0)
    preds = RunPredictions(FakeKeyframePolicy(), store, 0)
    viewer = EpisodeViewer(scene, predictions=preds, port=0, step=4)
    try:
        seg = viewer._nodes["pred_chunk"].points  # (1, 2, 3): gripper -> keyframe
        np.testing.assert_allclose(seg[0, 0], scene.gripper_pos[4], atol=1e-6)
        np.testing.assert_allclose(seg[0, 1], scene.gripper_pos[4] + [0, 0, 0.1], atol=1e-6)
    finally:
        viewer.close()


def test_a_failing_prediction_is_reported_and_the_demo_still_drawn(store):
    scene = episode_scene(store, 0)

    def broken(step):
        raise ValueError(f"no wrist camera at step {step}")

    viewer = EpisodeViewer(scene, predictions=broken, port=0, step=1)
    try:
        assert "prediction failed: ValueError: no wrist camera at step 1" in viewer._info.content
        assert viewer._nodes["pred_target"].visible is False
        np.testing.assert_array_equal(viewer._nodes["cloud"].points, scene.points[1])
    finally:
        viewer.close()


def test_bad_viewer_arguments_are_named(store):
    scene = episode_scene(store, 0)
    with pytest.raises(ValueError, match="step=10 is out of range"):
        EpisodeViewer(scene, port=0, step=10)
    with pytest.raises(ValueError, match="point_size=0 must be > 0"):
        EpisodeViewer(scene, port=0, point_size=0)
