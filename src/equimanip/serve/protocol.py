"""The wire protocol of ``equimanip serve``: msgpack messages over one websocket, numpy arrays.

docs/serve.md is the protocol's full description, for clients in any language; this is a
summary. Every message is one binary websocket frame holding a msgpack map (str keys only)
with a ``"type"`` key. An optional ``"id"`` (any msgpack value) in a request is echoed in its
reply.

Arrays. A numpy array travels as a msgpack map with exactly these keys::

    {"__ndarray__": 1, "dtype": "<f4", "shape": [1024, 3], "data": <bin: the C-order bytes>}

``dtype`` is numpy's ``dtype.str`` (byte order + kind + item size): booleans ``|b1``, integers
``|u1 |i1 <u2 <i2 <u4 <i4 <u8 <i8``, floats ``<f2 <f4 <f8`` (big-endian ``>`` accepted too);
nothing else (no objects, strings or complex numbers: decoding never runs code).
``len(data)`` must equal ``prod(shape) * itemsize``. Numpy scalars travel as plain numbers.

Messages (server -> client first, on connect):

=================  =====================================================================
``metadata``       sent once on connect: ``protocol`` (PROTOCOL_VERSION), ``policy`` (name),
                   ``obs`` ``{key: {"shape": [...], "dtype": "float32"}}`` for ONE frame
                   (a string dimension such as ``"n"`` is any size, the same for every key
                   that names it; ``wrist_rgb``: uint8, or float in its ``float_range``
                   [0, 1]), ``obs_keys`` (the policy's keys, in order), ``text_keys``
                   (optional string observations, e.g. ``instruction``), ``n_obs_steps``,
                   ``horizon``, ``n_action_steps``, ``action_start``, ``action_dim``,
                   ``control_hz`` (``None`` if unknown), ``controller``,
                   ``equivariance_group``, ``run`` (the run's data settings: ``task``,
                   ``n_points``, ...), ``max_message_bytes``
``error``          ``error`` (a code: ``bad_request``, ``no_episode``, ``too_large``,
                   ``unauthorized``, ``internal``), ``message`` (says what was wrong),
                   ``request`` (the type)
=================  =====================================================================

Requests (client -> server) and their replies:

=============================================  ==============================================
``{"type": "reset", "seed": int | None}``      new episode on this connection: a fresh
                                               controller, its sampling noise seeded by
                                               ``seed`` (random when None) -> ``{"type":
                                               "reset", "seed": the seed, "episode": int}``
``{"type": "act", "obs": {key: frame}}``       one control step: obs holds one frame per key
                                               (shapes of ``metadata["obs"]``); the
                                               connection's controller keeps the history and
                                               the action queue -> ``{"type": "action",
                                               "action": (action_dim,) float32, world frame,
                                               "step": int, "new_chunk": bool}``; before
                                               the connection's first reset: the error
                                               ``no_episode``
``{"type": "infer", "obs": {key: window}}``    stateless: each key holds a window
                                               ``(n_obs_steps, *frame shape)`` -> ``{"type":
                                               "chunk", "actions": (horizon, action_dim)
                                               float32}``; execute ``actions[action_start:
                                               action_start + n_action_steps]``
``{"type": "metadata"}``                       the metadata message again
=============================================  ==============================================
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

__all__ = [
    "ARRAY_KEY",
    "PROTOCOL_VERSION",
    "ProtocolError",
    "RemoteError",
    "Unauthorized",
    "decode_array",
    "encode_array",
    "pack",
    "unpack",
]

PROTOCOL_VERSION = 1
ARRAY_KEY = "__ndarray__"
_ARRAY_FIELDS = frozenset((ARRAY_KEY, "dtype", "shape", "data"))
_MAX_NDIM = 32
# kind + item size; either byte order (a 1-byte type has none: "|")
_DTYPES = frozenset(
    ["b1", "u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8", "f2", "f4", "f8"],
)


class ProtocolError(ValueError):
    """A message that does not follow the protocol (not msgpack, not a map, a bad array)."""


class RemoteError(RuntimeError):
    """The server answered a request with an error message; ``code`` is its error code."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"policy server: {code}: {message}")
        self.code, self.message = code, message


class Unauthorized(RemoteError):
    """The server refused the connection's token (and closed the connection)."""


def encode_array(a: np.ndarray) -> dict[str, Any]:
    """A numpy array -> its msgpack map (module docstring). Raises ProtocolError for a dtype
    outside the protocol's (objects, strings, complex)."""
    a = np.asarray(a)
    code = a.dtype.str[1:]
    if code not in _DTYPES:
        raise ProtocolError(
            f"arrays of dtype {a.dtype} cannot be sent (bool, int, uint and float only)"
        )
    if not a.flags.c_contiguous:
        a = a.copy(order="C")  # (np.ascontiguousarray would turn a 0-d array into 1-d)
    return {ARRAY_KEY: 1, "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def decode_array(d: Mapping[str, Any]) -> np.ndarray:
    """The msgpack map of an array -> a writable numpy array in native byte order.
    Raises ProtocolError naming what is wrong (dtype, shape, byte count)."""
    if set(d) != _ARRAY_FIELDS:
        raise ProtocolError(
            f"an array map must have exactly the keys {sorted(_ARRAY_FIELDS)}; got {sorted(d)}"
        )
    dtype, shape, data = d["dtype"], d["shape"], d["data"]
    if not (isinstance(dtype, str) and len(dtype) == 3 and dtype[0] in "<>|=" and dtype[1:]
            in _DTYPES):  # fmt: skip
        raise ProtocolError(
            f"array dtype {dtype!r} is not one of the protocol's (e.g. '<f4', '|u1', '<i8')"
        )
    if not (
        isinstance(shape, list)
        and len(shape) <= _MAX_NDIM
        and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)
    ):
        raise ProtocolError(
            f"array shape {shape!r} must be a list of at most {_MAX_NDIM} integers >= 0"
        )
    if not isinstance(data, bytes):
        raise ProtocolError(f"array data must be msgpack bin, got {type(data).__name__}")
    dt = np.dtype(dtype)
    expected = math.prod(shape) * dt.itemsize
    if len(data) != expected:
        raise ProtocolError(
            f"array of dtype {dtype} and shape {shape} needs {expected} bytes; got {len(data)}"
        )
    a = np.frombuffer(data, dtype=dt).reshape(shape)
    return a.astype(dt.newbyteorder("="), copy=True)  # owns its memory, native byte order


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return encode_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if hasattr(obj, "__array__"):  # e.g. a CPU torch tensor
        return encode_array(np.asarray(obj))
    raise ProtocolError(f"cannot send a {type(obj).__name__} (numbers, str, lists, maps, arrays)")


def _object_hook(d: dict) -> Any:
    for k in d:
        if not isinstance(k, str):  # strict_map_key lets msgpack bin (bytes) keys through
            raise ProtocolError(
                f"map key {k!r} is msgpack bin, not str; every map key must be a msgpack str "
                "(in Python, a bytes key packs as bin)"
            )
    return decode_array(d) if ARRAY_KEY in d else d


def _no_ext(code: int, data: bytes) -> Any:
    raise ProtocolError(f"msgpack extension type {code} is not part of the protocol")


def pack(msg: Mapping[str, Any]) -> bytes:
    """A message (a map with ``"type"``; numpy arrays anywhere in it) -> msgpack bytes."""
    return msgpack.packb(msg, default=_default, use_bin_type=True)


def _not_msgpack(why: str) -> ProtocolError:
    return ProtocolError(f"message is not valid msgpack: {why}")


_KEY_TYPE = re.compile(r"^(\w+) is not allowed for map key")
_TOO_LONG = re.compile(r"^(\d+) exceeds max_(\w+)_len\(\d+\)")
_WHAT = {"str": "a str of {} bytes", "bin": "a bin of {} bytes", "array": "an array of {} items",
         "map": "a map of {} entries", "ext": "an ext of {} bytes"}  # fmt: skip


def _msgpack_reason(text: str, n: int) -> str:
    """msgpack's error text, said in the protocol's words."""
    if m := _KEY_TYPE.match(text):
        return f"a map key is a msgpack {m.group(1)}; every map key must be a msgpack str"
    if (m := _TOO_LONG.match(text)) and m.group(2) in _WHAT:
        what = _WHAT[m.group(2)].format(m.group(1))
        return f"it declares {what}, more than its {n} bytes can hold (damaged or cut short?)"
    return text


def _diagnose(data: bytes) -> None:
    """Raise the ProtocolError that says why ``data`` is not one msgpack value: decoded again
    by an Unpacker, which tells where decoding stopped (its length limits follow
    max_buffer_size: a declared length past the message's size is refused, never allocated).
    (Twice as slow as unpackb on a valid message, so used only once unpackb failed.)"""
    n = len(data)
    unpacker = msgpack.Unpacker(
        object_hook=_object_hook, ext_hook=_no_ext, raw=False, strict_map_key=True,
        max_buffer_size=n,
    )  # fmt: skip
    unpacker.feed(data)
    try:
        unpacker.unpack()
    except ProtocolError:
        raise
    except msgpack.OutOfData:
        raise _not_msgpack(
            f"the message ends inside a msgpack value after {n} bytes (cut short?)"
        ) from None
    except msgpack.FormatError:
        at = unpacker.tell()
        byte = f"byte 0x{data[at]:02x} at offset {at}" if at < n else f"the byte at offset {at}"
        raise _not_msgpack(f"{byte} of {n} starts no msgpack value (is it msgpack?)") from None
    except msgpack.StackError:
        raise _not_msgpack(
            "maps and arrays are nested deeper than msgpack's limit (1024 levels)"
        ) from None
    except UnicodeDecodeError as err:
        raise _not_msgpack(f"a msgpack str is not valid UTF-8 ({err.reason} at byte "
                           f"{err.start} of the string)") from None  # fmt: skip
    except (ValueError, TypeError) as err:  # msgpack's own: a map key, a declared length
        raise _not_msgpack(_msgpack_reason(str(err), n)) from None
    end = unpacker.tell()
    if end != n:
        extra = n - end
        follow = f"{extra} bytes follow" if extra != 1 else "1 byte follows"
        raise _not_msgpack(
            f"{follow} the first msgpack value (which ends at offset {end}); send one message "
            "per websocket frame"
        )
    raise _not_msgpack("msgpack could not decode it")  # (unpackb failed, the Unpacker not)


def unpack(data: bytes | bytearray | memoryview | str) -> dict[str, Any]:
    """msgpack bytes -> a message (arrays decoded). Raises ProtocolError naming what is wrong:
    a text frame, an empty message, a byte that starts no msgpack value (and its offset), a
    message cut short, bytes after the first value, nesting past msgpack's limit, a map key
    that is not a string, a value that is not a map with a string ``type``, or a malformed
    array."""
    if isinstance(data, str):
        raise ProtocolError("expected a binary websocket message holding msgpack, got text")
    if len(data) == 0:
        raise _not_msgpack("the message is empty (0 bytes); send one msgpack map per frame")
    try:
        msg = msgpack.unpackb(
            data, object_hook=_object_hook, ext_hook=_no_ext, raw=False, strict_map_key=True
        )
    except ProtocolError:
        raise
    except (ValueError, TypeError):  # msgpack's errors say little: decode again to say what
        _diagnose(bytes(data))
        raise  # (not reached: _diagnose raises)
    if not isinstance(msg, dict):
        raise ProtocolError(f"a message must be a msgpack map, got {type(msg).__name__}")
    if not isinstance(msg.get("type"), str):
        raise ProtocolError(f"a message needs a string 'type'; got keys {sorted(msg)}")
    return msg
