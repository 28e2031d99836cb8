"""What a served policy observes: one frame's shape and dtype per key, and the check of a
request's observations against it (before anything reaches the policy's history).

A shape is a list of dimensions: an int is that size; a string (``"n"``, ``"h"``) is any size,
the same for every key that names it (``point_cloud`` and ``point_rgb`` share ``"n"``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["TEXT_KEYS", "check_observation", "obs_spec"]

# string observations a controller may read (a keyframe policy's language instruction)
TEXT_KEYS = ("instruction",)
# an image key's "float_range": it takes uint8 (0..255) or floats within this range
IMAGE_FLOAT_RANGE = (0.0, 1.0)
_MAX_TEXT = 4096

Dim = int | str
Spec = dict[str, dict[str, Any]]


def _image_shape(policy: Any, key: str) -> list[Dim]:
    for m in policy.modules() if hasattr(policy, "modules") else ():
        shape = getattr(getattr(m, "config", None), "image_shape", None)
        if getattr(m, "key", None) == key and shape is not None:
            return [int(shape[0]), int(shape[1]), 3]
    return ["h", "w", 3]


def obs_spec(policy: Any) -> Spec:
    """``{key: {"shape": [dims of ONE frame], "dtype": "float32" | "uint8" | None}}`` for each
    of ``policy.config.obs_keys`` (world frame, metres). A uint8 key with ``"float_range":
    [lo, hi]`` (the wrist image) also takes floats within that range. A key this table does
    not know is any array (shape and dtype None)."""
    dims: dict[str, int] = {}
    try:
        dims = dict(policy.key_dims())
    except (AttributeError, ValueError):
        pass  # a policy without the base class's key_dims: the defaults below
    spec: Spec = {}
    for k in policy.config.obs_keys:
        if k == "point_cloud":
            spec[k] = {"shape": ["n", int(dims.get(k, 3))], "dtype": "float32"}
        elif k == "point_rgb":
            spec[k] = {"shape": ["n", 3], "dtype": "float32"}
        elif k == "wrist_rgb":  # as the image encoder takes it: uint8, or float in [0, 1]
            spec[k] = {"shape": _image_shape(policy, k), "dtype": "uint8",
                       "float_range": list(IMAGE_FLOAT_RANGE)}  # fmt: skip
        elif k in ("agent_pos", "gravity") or k in dims:
            spec[k] = {"shape": [int(dims.get(k, 13 if k == "agent_pos" else 3))],
                       "dtype": "float32"}  # fmt: skip
        else:
            spec[k] = {"shape": None, "dtype": None}
    return spec


def _shape_text(shape: list[Dim]) -> str:
    return "(" + ", ".join(str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"


def check_observation(
    obs: Any, spec: Spec, *, window: int | None = None
) -> dict[str, np.ndarray | str]:
    """A request's ``obs`` map -> ``{key: array}`` for the spec's keys (plus the text keys
    present). ``window``: each array holds ``window`` frames, ``(window, *frame shape)``.

    Raises ValueError naming the key and what is wrong: a missing key (listing the keys
    sent), a value that is not an array, a wrong shape or dtype kind (float keys take any
    float dtype, uint8 keys only uint8), string dimensions that disagree between keys, NaN or
    inf, or a text key that is not a string. A uint8 key with a ``float_range`` also takes
    any float dtype, every value within the range. Keys outside the spec are ignored."""
    if not isinstance(obs, Mapping):
        raise ValueError(f"'obs' must be a map {{key: array}}, got {type(obs).__name__}")
    lead = [] if window is None else [window]
    sizes: dict[str, tuple[int, str]] = {}  # string dim -> (size, the key that fixed it)
    out: dict[str, np.ndarray | str] = {}
    for key, s in spec.items():
        if key not in obs:
            raise ValueError(f"observation lacks key {key!r}; got {sorted(map(str, obs))}")
        x = obs[key]
        if not isinstance(x, np.ndarray):
            raise ValueError(
                f"observation {key!r} must be an array (protocol.encode_array), got "
                f"{type(x).__name__}"
            )
        want, dtype = s["shape"], s["dtype"]
        if want is not None:
            full = lead + list(want)
            ok = x.ndim == len(full)
            for i, d in enumerate(full):
                if not ok:
                    break
                if isinstance(d, str):
                    size, first = sizes.setdefault(d, (int(x.shape[i]), key))
                    if size != x.shape[i]:
                        raise ValueError(
                            f"observation {key!r} has {d}={x.shape[i]} (dimension {i}), but "
                            f"{first!r} has {d}={size}: they must agree"
                        )
                else:
                    ok = d == x.shape[i]
            if not ok:
                raise ValueError(
                    f"observation {key!r} must have shape {_shape_text(full)}, got "
                    f"{_shape_text(list(x.shape))}"
                )
        span = s.get("float_range")
        if dtype == "uint8" and x.dtype != np.uint8:
            if span is None:
                raise ValueError(f"observation {key!r} must be uint8, got {x.dtype}")
            if x.dtype.kind != "f":
                raise ValueError(
                    f"observation {key!r} must be uint8 (0..255) or floating point in "
                    f"[{span[0]:g}, {span[1]:g}], got {x.dtype}"
                )
            if x.size and np.isfinite(x).all() and not (span[0] <= x.min() and x.max() <= span[1]):
                raise ValueError(
                    f"observation {key!r} is {x.dtype} with values in [{float(x.min()):.4g}, "
                    f"{float(x.max()):.4g}]; floats must be in [{span[0]:g}, {span[1]:g}] "
                    "(or send uint8 0..255)"
                )
        if dtype == "float32" and x.dtype.kind != "f":
            raise ValueError(f"observation {key!r} must be floating point, got {x.dtype}")
        if x.dtype.kind == "f" and not np.isfinite(x).all():
            raise ValueError(f"observation {key!r} holds NaN or inf")
        out[key] = x
    for key in TEXT_KEYS:
        if key in obs:
            t = obs[key]
            if not isinstance(t, str) or len(t) > _MAX_TEXT:
                raise ValueError(
                    f"observation {key!r} must be a string of at most {_MAX_TEXT} characters"
                )
            out[key] = t
    return out
