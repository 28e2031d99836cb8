"""The LeRobot v3.0 layout shared by the export (:mod:`.lerobot_export`) and the import
(:mod:`.lerobot_import`): paths and sizes, the store key <-> feature table, the per-column names,
LeRobot's default per-frame features, and pyarrow's lazy import. The layout itself is described
in :mod:`equimanip.data.lerobot`."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["CODEBASE_VERSION", "FEATURES", "feature_name"]

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
CHUNKS_SIZE = 1000  # files per chunk directory (LeRobot's DEFAULT_CHUNK_SIZE)
DATA_FILE_MB = 100  # LeRobot's DEFAULT_DATA_FILE_SIZE_IN_MB
VIDEO_FILE_MB = 200
OURS = "meta/equimanip.json"

# store key -> LeRobot feature: the names LeRobot's policies and tools look for
FEATURES: dict[str, str] = {
    "agent_pos": "observation.state",
    "action": "action",
    "point_cloud": "observation.point_cloud",
    "point_rgb": "observation.point_rgb",
    "gravity": "observation.gravity",
    "wrist_rgb": "observation.images.wrist",
    "state": "observation.environment_state",
}
_KEYS = {f: k for k, f in FEATURES.items()}
_ROT = [f"r{i}{j}" for i in range(3) for j in range(3)]
_NAMES: dict[str, Any] = {
    "agent_pos": ["x", "y", "z", *_ROT, "opening"],
    "action": ["x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21", "finger"],
    "gravity": ["x", "y", "z"],
}
# LeRobot's DEFAULT_FEATURES: every frame carries them
_DEFAULT = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:  # pragma: no cover - a dependency
        raise ImportError("LeRobot datasets need pyarrow: pip install pyarrow") from e
    return pa, pq


def _is_image(dtype: np.dtype, shape: tuple[int, ...]) -> bool:
    return np.dtype(dtype) == np.uint8 and len(shape) == 3 and shape[2] == 3


def feature_name(key: str, dtype: np.dtype, shape: tuple[int, ...]) -> str:
    """The LeRobot feature a store key is exported as (module docstring)."""
    if key in FEATURES:
        return FEATURES[key]
    if _is_image(dtype, shape):
        return f"observation.images.{key.removesuffix('_rgb')}"
    return f"observation.{key}"


def _default_key(feature: str) -> str:
    """The store key a foreign dataset's feature is imported as."""
    if feature in _KEYS:
        return _KEYS[feature]
    if feature.startswith("observation.images."):
        return feature.removeprefix("observation.images.").replace(".", "_") + "_rgb"
    return feature.removeprefix("observation.").replace(".", "_")
