"""Hypothesis strategies: seeds, group elements, irreps sizes (needs the dev extra)."""

from __future__ import annotations

import torch
from hypothesis import strategies as st

from ..geometry import SE3, SO3, Sim3

seeds = st.integers(min_value=0, max_value=2**31 - 1)
lmaxes = st.integers(min_value=0, max_value=4)
channels = st.integers(min_value=1, max_value=8)


@st.composite
def group_elements(
    draw,
    group: str = "sim3",
    translation_range: float = 2.0,
    scale_range: tuple[float, float] = (0.25, 4.0),
    dtype=torch.float64,
) -> Sim3:
    """A single random element of `group`, built from a drawn seed (shrinks well)."""
    gen = torch.Generator().manual_seed(draw(seeds))
    if group == "so3":
        return SO3.random(generator=gen, dtype=dtype)
    if group == "se3":
        return SE3.random(translation_range=translation_range, generator=gen, dtype=dtype)
    if group == "sim3":
        return Sim3.random(
            translation_range=translation_range, scale_range=scale_range, generator=gen, dtype=dtype
        )
    raise ValueError(f"group must be so3, se3 or sim3, got {group!r}")
