"""equimanip.data: the dataset store (diffusion_policy zarr layout), samplers, normalizer."""

from .dataset import KeyframeDataset, SequenceDataset, split_episodes
from .normalizer import KINDS, Normalizer, default_layout
from .store import ReplayStore, StoreError, append_episodes, write_store
from .synthetic import make_synthetic_episodes, make_synthetic_store

__all__ = [
    "KINDS",
    "KeyframeDataset",
    "Normalizer",
    "ReplayStore",
    "SequenceDataset",
    "StoreError",
    "append_episodes",
    "default_layout",
    "make_synthetic_episodes",
    "make_synthetic_store",
    "split_episodes",
    "write_store",
]
