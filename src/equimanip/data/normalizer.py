"""Normalizer: an ``nn.Module`` whose statistics are buffers, so they travel with the weights.

Each key's last dimension is a sequence of segments, each of one kind:

========== ===== =============================================================================
kind       width map
========== ===== =============================================================================
point      3     ``(x - c) / s``: centre ``c`` (3,) and ONE isotropic scale ``s`` (the largest
                 distance to ``c``), so normalization commutes with rotations about ``c``
vector     3     ``v / s``: one isotropic scale (largest norm); velocities, offsets
direction  any   unchanged (unit vectors)
rotation   any   unchanged (rotation matrix entries, 6-D rotations)
scalar     k     per component min-max to [-1, 1] (finger opening / command, rgb)
image      any   uint8 -> ``x / 127.5 - 1`` (fixed, no statistics)
========== ===== =============================================================================

Per-axis min-max of positions is never used: it breaks rotation equivariance.

Default layouts (see :func:`default_layout`): ``action`` (10) = point 3 + rotation 6 + scalar 1;
``agent_pos`` (13) = point 3 + rotation 9 + scalar 1; ``point_cloud`` (3 or 6) = point 3
[+ scalar 3]; ``wrist_rgb`` = image; anything else = scalar.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

__all__ = ["KINDS", "Normalizer", "default_layout"]

KINDS = ("point", "vector", "direction", "rotation", "scalar", "image")
_STAT_FREE = ("direction", "rotation", "image")
_EPS = 1e-6

Layout = Sequence[tuple[str, int]]


def default_layout(key: str, dim: int) -> list[tuple[str, int]]:
    """The segment layout used for a store key whose last dimension is ``dim``."""
    if key == "action" and dim == 10:
        return [("point", 3), ("rotation", 6), ("scalar", 1)]
    if key == "agent_pos" and dim == 13:
        return [("point", 3), ("rotation", 9), ("scalar", 1)]
    if key == "point_cloud" and dim in (3, 6):
        return [("point", 3)] + ([("scalar", 3)] if dim == 6 else [])
    if key.endswith("rgb") or key.endswith("image"):
        return [("image", dim)]
    return [("scalar", dim)]


def _buf(key: str, what: str) -> str:
    return re.sub(r"\W", "_", key) + "__" + what


class Normalizer(nn.Module):
    """Per-key affine normalization ``(x - offset) / scale`` over the last dimension.

    Args:
        layouts: ``{key: [(kind, width), ...]}``; the widths sum to the key's last dimension.
            A plain ``{key: dim}`` uses :func:`default_layout`.

    Buffers (saved in the state dict): ``<key>__offset`` (D,), ``<key>__scale`` (D,),
    ``<key>__fitted`` () bool. Using a key before its statistics are fitted or set raises.
    """

    def __init__(self, layouts: Mapping[str, Layout | int]) -> None:
        super().__init__()
        self.layouts: dict[str, list[tuple[str, int]]] = {}
        for key, lay in layouts.items():
            lay = default_layout(key, lay) if isinstance(lay, int) else [tuple(s) for s in lay]
            for kind, width in lay:
                if kind not in KINDS:
                    raise ValueError(
                        f"Normalizer: key {key!r} has unknown kind={kind!r}; kinds: {KINDS}"
                    )
                if width < 1 or (kind in ("point", "vector") and width != 3):
                    raise ValueError(f"Normalizer: key {key!r} segment {kind!r} width={width}")
            self.layouts[key] = lay
            dim = sum(w for _, w in lay)
            fixed = all(k in _STAT_FREE for k, _ in lay)
            off, sc = torch.zeros(dim), torch.ones(dim)
            i = 0
            for kind, width in lay:
                if kind == "image":
                    off[i : i + width], sc[i : i + width] = 127.5, 127.5
                elif kind not in _STAT_FREE:
                    off[i : i + width], sc[i : i + width] = float("nan"), float("nan")
                i += width
            self.register_buffer(_buf(key, "offset"), off)
            self.register_buffer(_buf(key, "scale"), sc)
            self.register_buffer(_buf(key, "fitted"), torch.tensor(fixed))

    # ---------------------------------------------------------------- statistics
    def keys(self) -> list[str]:
        return list(self.layouts)

    def dim(self, key: str) -> int:
        return sum(w for _, w in self._layout(key))

    @torch.no_grad()
    def fit(self, arrays: Mapping[str, Any], keys: Sequence[str] | None = None) -> Normalizer:
        """Fit statistics from ``{key: array (..., D)}`` (numpy or torch), for ``keys``
        (default: every key of the layout).

        Raises ValueError naming the key for a missing key, a wrong last dimension, no samples,
        or a NaN / inf value; then no statistic is changed (every key is checked first).
        """
        fitted = {}
        for key in self.layouts if keys is None else keys:
            lay = self._layout(key)
            if key not in arrays:
                raise ValueError(f"Normalizer.fit: no data for key {key!r}; got {sorted(arrays)}")
            x = torch.as_tensor(
                np.asarray(arrays[key]) if not isinstance(arrays[key], Tensor) else arrays[key]
            ).to(torch.float64)
            x = x.reshape(-1, x.shape[-1])
            if x.shape[-1] < self.dim(key):
                raise ValueError(
                    f"Normalizer.fit: key {key!r} has last dim {x.shape[-1]}, "
                    f"layout needs {self.dim(key)}"
                )
            x = x[:, : self.dim(key)]
            if x.shape[0] == 0:
                raise ValueError(f"Normalizer.fit: key {key!r} has no samples")
            # an inf passes a NaN check and turns the scale (max distance) into inf: every
            # normalized value is then 0 or NaN, and training fails at step 1 far from the cause
            bad = ~torch.isfinite(x)
            if bad.any():
                row = int(bad.any(-1).nonzero()[0, 0])
                word = "NaN" if torch.isnan(x[row]).any() else "inf"
                raise ValueError(
                    f"Normalizer.fit: {word} in data for key {key!r} (sample {row} of "
                    f"{x.shape[0]}, flattened over the leading dimensions)"
                )
            fitted[key] = self._fit_key(lay, x, key)
        for key, (off, sc) in fitted.items():
            self._set(key, off, sc)
        return self

    def _fit_key(self, lay: Layout, x: Tensor, key: str) -> tuple[Tensor, Tensor]:
        """(offset, scale), each (D,) float64, of finite samples ``x`` (s, D) for ``key``."""
        off = getattr(self, _buf(key, "offset")).to(torch.float64).clone()
        sc = getattr(self, _buf(key, "scale")).to(torch.float64).clone()
        i = 0
        for kind, width in lay:
            seg = x[:, i : i + width]
            if kind == "point":
                c = (seg.amin(0) + seg.amax(0)) / 2
                r = (seg - c).norm(dim=-1).max()
                off[i : i + 3], sc[i : i + 3] = c, r if r > _EPS else 1.0
            elif kind == "vector":
                r = seg.norm(dim=-1).max()
                off[i : i + 3], sc[i : i + 3] = 0.0, r if r > _EPS else 1.0
            elif kind == "scalar":
                lo, hi = seg.amin(0), seg.amax(0)
                half = (hi - lo) / 2
                off[i : i + width] = (hi + lo) / 2
                sc[i : i + width] = torch.where(half > _EPS, half, torch.ones_like(half))
            i += width
        return off, sc

    def get_stats(self) -> dict[str, dict[str, Tensor]]:
        """``{key: {"offset": (D,), "scale": (D,)}}`` (copies)."""
        return {
            k: {
                "offset": getattr(self, _buf(k, "offset")).clone(),
                "scale": getattr(self, _buf(k, "scale")).clone(),
            }
            for k in self.layouts
            if bool(getattr(self, _buf(k, "fitted")))
        }

    @torch.no_grad()
    def set_stats(self, stats: Mapping[str, Mapping[str, Any]]) -> Normalizer:
        """Set statistics ``{key: {"offset": (D,), "scale": (D,)}}`` (from :meth:`get_stats`).

        Raises ValueError for an unknown key, a wrong shape, a non-positive scale, or a point /
        vector segment whose three scales differ (that would break isotropy)."""
        for key, st in stats.items():
            lay = self._layout(key)
            if "offset" not in st or "scale" not in st:
                raise ValueError(f"Normalizer.set_stats: key {key!r} needs 'offset' and 'scale'")
            off = torch.as_tensor(np.asarray(st["offset"]), dtype=torch.float64).reshape(-1)
            sc = torch.as_tensor(np.asarray(st["scale"]), dtype=torch.float64).reshape(-1)
            d = self.dim(key)
            if off.shape != (d,) or sc.shape != (d,):
                raise ValueError(
                    f"Normalizer.set_stats: key {key!r} stats must be ({d},); got "
                    f"offset {tuple(off.shape)}, scale {tuple(sc.shape)}"
                )
            if not torch.all(sc > 0):
                raise ValueError(f"Normalizer.set_stats: key {key!r} scale must be > 0; got {sc}")
            i = 0
            for kind, width in lay:
                s = sc[i : i + width]
                if kind in ("point", "vector") and not torch.allclose(s, s[:1].expand(width)):
                    raise ValueError(
                        f"Normalizer.set_stats: key {key!r} {kind} segment needs one "
                        f"isotropic scale; got {s.tolist()}"
                    )
                i += width
            self._set(key, off, sc)
        return self

    # ---------------------------------------------------------------- maps
    def normalize(self, key: str, x: Tensor) -> Tensor:
        """``(..., D)`` raw -> normalized (float). NaN or inf in ``x`` raises ValueError naming
        ``key``."""
        off, sc = self._stats(key, x)
        # data-dependent checks are skipped while torch.compile traces (each would split the
        # graph); the trainer re-runs a batch whose loss is not finite eagerly, where they run
        if not torch.compiler.is_compiling() and x.is_floating_point():
            if not torch.isfinite(x).all():
                word = "NaN" if torch.isnan(x).any() else "inf"
                raise ValueError(f"{word} in batch key {key!r}")
        return (x.to(off.dtype) - off) / sc

    def unnormalize(self, key: str, x: Tensor) -> Tensor:
        """``(..., D)`` normalized -> raw units."""
        off, sc = self._stats(key, x)
        return x.to(off.dtype) * sc + off

    def scale_of(self, key: str) -> Tensor:
        """The (D,) scale of ``key`` (raises if not fitted)."""
        return self._stats(key, None)[1]

    # ---------------------------------------------------------------- internals
    def _layout(self, key: str) -> list[tuple[str, int]]:
        if key not in self.layouts:
            raise ValueError(f"Normalizer has no key {key!r}; keys: {list(self.layouts)}")
        return self.layouts[key]

    def _set(self, key: str, off: Tensor, sc: Tensor) -> None:
        b_off, b_sc = getattr(self, _buf(key, "offset")), getattr(self, _buf(key, "scale"))
        b_off.copy_(off.to(b_off))
        b_sc.copy_(sc.to(b_sc))
        getattr(self, _buf(key, "fitted")).fill_(True)

    def _stats(self, key: str, x: Tensor | None) -> tuple[Tensor, Tensor]:
        self._layout(key)
        if not torch.compiler.is_compiling() and not bool(getattr(self, _buf(key, "fitted"))):
            raise ValueError(
                f"normalizer statistic for key {key!r} is missing: call "
                "policy.fit_normalizer(dataset) or policy.set_normalizer_stats(stats) first"
            )
        off, sc = getattr(self, _buf(key, "offset")), getattr(self, _buf(key, "scale"))
        if x is not None:
            if x.shape[-1] != off.shape[0]:
                raise ValueError(
                    f"Normalizer: key {key!r} expects last dim {off.shape[0]}; got "
                    f"shape {tuple(x.shape)}"
                )
            if x.is_floating_point() and x.dtype != off.dtype:
                off, sc = off.to(x.dtype), sc.to(x.dtype)
        return off, sc

    def extra_repr(self) -> str:
        return ", ".join(
            f"{k}: {'+'.join(f'{kind}{w}' for kind, w in lay)}" for k, lay in self.layouts.items()
        )
