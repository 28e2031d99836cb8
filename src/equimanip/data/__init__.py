"""equimanip.data: the dataset store (diffusion_policy zarr layout), samplers, normalizer."""

from .dataset import KeyframeDataset, SequenceDataset, instruction_vocabulary, split_episodes
from .keyframes import KeyframeRule, detect_keyframes, match_keyframes, store_keyframes
from .normalizer import KINDS, Normalizer, default_layout
from .store import ReplayStore, StoreError, append_episodes, write_store
from .synthetic import make_synthetic_episodes, make_synthetic_store

__all__ = [
    "KINDS",
    "KeyframeDataset",
    "KeyframeRule",
    "Normalizer",
    "ReplayStore",
    "SequenceDataset",
    "StoreError",
    "append_episodes",
    "default_layout",
    "detect_keyframes",
    "instruction_vocabulary",
    "match_keyframes",
    "store_keyframes",
    "make_synthetic_episodes",
    "make_synthetic_store",
    "split_episodes",
    "write_store",
]
