"""LeRobot v3.0 datasets in and out: :func:`export_lerobot` (store -> dataset directory) and
:func:`read_lerobot` (dataset directory -> episodes + meta for :func:`write_store`).

Layout written, as LeRobot's own reader (``LeRobotDatasetMetadata`` / ``LeRobotDataset``,
``CODEBASE_VERSION = "v3.0"``, ``lerobot/datasets/utils.py``) expects it::

    out/
      meta/info.json     codebase_version "v3.0", robot_type, fps, total_episodes, total_frames,
                         total_tasks, chunks_size 1000, data_files_size_in_mb 100,
                         video_files_size_in_mb 200, splits {"train": "0:E"},
                         data_path "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                         video_path null (no video feature), features {name: {dtype, shape, names}}
                         (ours first, then timestamp, frame_index, episode_index, index, task_index)
      meta/stats.json    {feature: {min, max, mean, std, count, q01, q10, q50, q90, q99}} over
                         every frame (:func:`feature_stats`)
      meta/tasks.parquet one row per distinct task string: column task_index, the strings as the
                         pandas index "task" (what ``pd.read_parquet`` gives LeRobot)
      meta/episodes/chunk-000/file-000.parquet
                         one row per episode: episode_index, tasks [str], length,
                         dataset_from_index, dataset_to_index (exclusive), data/chunk_index,
                         data/file_index, meta/episodes/chunk_index, meta/episodes/file_index,
                         stats/<feature>/<stat>
      meta/equimanip.json  ours (LeRobot ignores it): store key <-> feature with dtype and shape,
                         the store's attrs and keyframes -- what makes the round trip exact
      data/chunk-000/file-000.parquet, ...
                         one row per frame: the features, then timestamp (float32, frame_index /
                         fps), frame_index, episode_index, index (global), task_index (int64); one
                         row group per episode, files of at most ~100 MB, 1000 files per chunk

Store key -> feature (:data:`FEATURES`): ``agent_pos`` -> ``observation.state``, ``action`` ->
``action``, ``point_cloud`` -> ``observation.point_cloud``, ``point_rgb`` ->
``observation.point_rgb``, ``gravity`` -> ``observation.gravity``, ``wrist_rgb`` ->
``observation.images.wrist``, ``state`` -> ``observation.environment_state``; any other uint8
(H, W, 3) key ``<cam>[_rgb]`` -> ``observation.images.<cam>``, any other key ->
``observation.<key>``.
The instruction of an episode is its task string (``task_index`` per frame).

Choices where the format leaves one open (each following what LeRobot's reader does):

- Camera frames are ``dtype: "image"``: PNG bytes inside the parquet, in the ``{bytes, path}``
  struct of ``datasets.Image``, which LeRobot decodes as it is. Not ``"video"`` (LeRobot's
  default, mp4 files): PNG is lossless, so the round trip is exact, and the export needs no
  video encoder. Video features of a dataset to import are decoded with PyAV
  (:mod:`equimanip.data._video`).
- N-D features (point clouds (N, C)) are nested fixed-size lists; ``datasets`` casts them to the
  ``Array2D`` that LeRobot's ``get_hf_features_from_features`` declares for a 2-D shape. 1-D
  features are fixed-size lists (its ``Sequence(length=n)``), shape-(1,) features plain scalars.
- Stats follow the ``compute_stats`` of LeRobot >= 0.4.4 (checked against 0.6's
  ``get_feature_stats`` / ``compute_episode_stats``): min, max, mean, std (population), count
  and the quantiles q01, q10, q50, q90, q99 per feature, reduced over every axis but the last
  (a (N, 3) point cloud's stats are (3,)); image stats per channel in [0, 1], shape (3, 1, 1).
  Computed exactly in float64 over every frame (LeRobot estimates quantiles from a histogram,
  samples at most ~10k frames of an image feature, and bounds the global quantiles by the
  episodes' extremes; the per-episode ``stats/*`` columns are the same statistics per episode).
- A store holds one instruction per episode, so an imported episode must have one task; an
  episode whose frames name several tasks is refused.
- Reading is lenient where LeRobot's writer is strict: every ``data/*/*.parquet`` is read and
  ordered by ``index`` (as LeRobot's ``load_nested_dataset`` globs them); ``meta/episodes`` and
  ``meta/tasks.parquet`` are cross-checked when present.
"""

from __future__ import annotations

from ._lerobot_format import CODEBASE_VERSION, FEATURES, feature_name
from .lerobot_export import QUANTILES, export_lerobot, feature_stats
from .lerobot_import import ROTATION_TOL, read_lerobot

__all__ = [
    "CODEBASE_VERSION",
    "FEATURES",
    "QUANTILES",
    "ROTATION_TOL",
    "export_lerobot",
    "feature_name",
    "feature_stats",
    "read_lerobot",
]
