"""Preset tables shared by several config classes, and their merge.

A preset table maps a preset name to field overrides (see :class:`PolicyConfig`'s ``preset``);
a dict for a nested config field overrides only the fields it names.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["CHUNK_DIFFUSION_PRESETS", "merge_presets"]

Presets = dict[str, dict[str, Any]]


def merge_presets(
    base: Mapping[str, Mapping[str, Any]], extra: Mapping[str, Mapping[str, Any]]
) -> Presets:
    """``base`` with ``extra``'s overrides added per preset (nested dicts merged, recursively);
    a preset only in ``extra`` is added."""

    def merge(a: Mapping[str, Any], b: Mapping[str, Any]) -> dict[str, Any]:
        out = dict(a)
        for k, v in b.items():
            both = isinstance(v, Mapping) and isinstance(out.get(k), Mapping)
            out[k] = merge(out[k], v) if both else v
        return out

    return {n: merge(base.get(n, {}), extra.get(n, {})) for n in dict.fromkeys((*base, *extra))}


# Diffusion Policy's network (dp, dp3): each family's own encoder and sampler are kept, only
# their sizes change.
CHUNK_DIFFUSION_PRESETS: Presets = {
    # tests: U-Net (16, 32), step embedding 16, small encoders, 4 sampling steps
    "tiny": dict(
        scheduler=dict(num_inference_steps=4),
        unet=dict(down_dims=(16, 32), step_embed_dim=16),
        encoder=dict(
            point_channels=(16, 32),
            point_out_dim=16,
            state_hidden=(16,),
            image=dict(width=8, num_keypoints=8, out_dim=32),
        ),
    ),
    # 2 CPU cores: U-Net 64/128/256, a width-16 ResNet-18 for wrist_rgb
    "cpu": dict(
        unet=dict(down_dims=(64, 128, 256), step_embed_dim=64),
        encoder=dict(image=dict(width=16)),
    ),
}
