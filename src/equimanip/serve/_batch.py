"""One batched ``predict_action`` over the rows of several clients, each row's noise drawn
from that client's own generator exactly as when the row runs alone.

``predict_action(batch, generator)`` takes one generator for the whole batch. A row that runs
alone draws, in order, tensors of shape ``(1, ...)`` from its client's generator (the initial
noise of the sampler, a DDPM step's noise, ...). In a batch of b rows the same draws have
shape ``(b, ...)``: while :func:`predict_rows` runs, ``torch.randn``, ``torch.rand`` and
``torch.randint`` called with the batch's token generator draw row i's ``(1, ...)`` slice from
row i's generator and concatenate them, so every row sees the numbers it would see alone.
(The hook is three module attributes of torch, installed only while a batched forward runs
and a no-op for every other call; a ``TorchFunctionMode`` would see every op and cost 25-37%
of an EquiBot / E3Flow forward.) A draw that cannot be split by row (a leading dim other than
b, another random function, a direct use of the token) raises :class:`NotRowwise` with every
generator put back as it was, so the caller can run the rows one by one instead.

The network itself computes each row as before, but batched kernels may round differently:
batched rows equal the rows alone to float32 rounding (about 1e-6), not bit for bit.
"""

from __future__ import annotations

import contextlib
import functools
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

__all__ = ["NotRowwise", "predict_rows", "signature"]

_DRAWS = ("randn", "rand", "randint")

_state = threading.local()  # .rows = (token, generators) while a batched forward runs here
_lock = threading.Lock()
_installs = 0
_originals: dict[str, Callable[..., Tensor]] = {}


class NotRowwise(RuntimeError):
    """The policy draws noise in a way that cannot be split into one draw per row."""


def signature(inputs: Mapping[str, Any]) -> tuple | None:
    """What rows must share to be batched: each tensor's key, shape, dtype and device, each
    list's key (an instruction per row). None: a value of another kind (the row runs alone)."""
    sig = []
    for k in sorted(inputs):
        v = inputs[k]
        if isinstance(v, Tensor):
            sig.append((k, tuple(v.shape), v.dtype, str(v.device)))
        elif isinstance(v, list) and len(v) == 1:
            sig.append((k, "list"))
        else:
            return None
    return tuple(sig)


def _size(args: tuple, kwargs: dict, skip: int) -> tuple[tuple[int, ...], tuple]:
    """The size argument of a draw (``randn(2, 3)``, ``randn((2, 3))``, ``size=``) and the
    positional arguments before it."""
    if "size" in kwargs:
        return tuple(kwargs["size"]), args
    head, rest = args[:skip], args[skip:]
    if len(rest) == 1 and isinstance(rest[0], (tuple, list, torch.Size)):
        return tuple(rest[0]), head
    return tuple(rest), head


def _split(name: str, draw: Callable, args: tuple, kwargs: dict, gens: Sequence) -> Tensor:
    if kwargs.get("out") is not None:
        raise NotRowwise(f"torch.{name}(out=...) with the batch's generator")
    # randint(high, size) / randint(low, high, size): the size is the last positional
    skip = max(0, len(args) - 1) if name == "randint" else 0
    size, head = _size(args, kwargs, skip)
    if not size or size[0] != len(gens):
        raise NotRowwise(
            f"torch.{name} of size {size} with the batch's generator: its leading dim is not "
            f"the batch's {len(gens)} rows"
        )
    kw = {k: v for k, v in kwargs.items() if k not in ("size", "generator")}
    row = (1, *size[1:])
    return torch.cat([draw(*head, row, generator=g, **kw) for g in gens])


def _hook(name: str, draw: Callable[..., Tensor]) -> Callable[..., Tensor]:
    @functools.wraps(draw)
    def rowwise(*args: Any, **kwargs: Any) -> Tensor:
        rows = getattr(_state, "rows", None)
        if rows is None or kwargs.get("generator") is not rows[0]:
            return draw(*args, **kwargs)
        return _split(name, draw, args, kwargs, rows[1])

    return rowwise


@contextlib.contextmanager
def _hooked() -> Iterator[None]:
    """torch.randn / rand / randint hooked while any thread runs a batched forward."""
    global _installs
    with _lock:
        if _installs == 0:
            for name in _DRAWS:
                _originals[name] = getattr(torch, name)
                setattr(torch, name, _hook(name, _originals[name]))
        _installs += 1
    try:
        yield
    finally:
        with _lock:
            _installs -= 1
            if _installs == 0:
                for name, draw in _originals.items():
                    setattr(torch, name, draw)
                _originals.clear()


def _stack(inputs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in inputs[0].items():
        if isinstance(v, Tensor):
            out[k] = torch.cat([x[k] for x in inputs])
        else:
            out[k] = [s for x in inputs for s in x[k]]
    return out


def predict_rows(
    policy: Any, inputs: Sequence[Mapping[str, Any]], generators: Sequence[torch.Generator]
) -> list[Tensor]:
    """``policy.predict_action`` on the rows ``inputs`` (each ``{key: (1, ...)}``, of one
    :func:`signature`) in one forward -> one ``(1, ...)`` output per row, row i's noise drawn
    from ``generators[i]`` as if it ran alone. Raises :class:`NotRowwise` (every generator put
    back) when that cannot be done; any error of the policy is raised with the generators put
    back too, so the rows can be rerun one by one."""
    b = len(inputs)
    if b != len(generators) or len({id(g) for g in generators}) != b:
        raise ValueError(f"predict_rows: {b} rows need {b} distinct generators")
    saved = [g.get_state() for g in generators]
    token = torch.Generator(generators[0].device)
    before = token.get_state()
    batch = _stack(inputs)
    _state.rows = (token, tuple(generators))
    try:
        with _hooked(), torch.no_grad():
            out = policy.predict_action(batch, generator=token)
        if not torch.equal(token.get_state(), before):
            raise NotRowwise(
                "the policy drew noise from the batch's generator by another function than "
                f"torch.{', torch.'.join(_DRAWS)}"
            )
        if not isinstance(out, Tensor) or out.ndim < 1 or out.shape[0] != b:
            shape = tuple(out.shape) if isinstance(out, Tensor) else type(out).__name__
            raise NotRowwise(f"predict_action on {b} rows returned {shape}")
    except BaseException:
        for g, s in zip(generators, saved):
            g.set_state(s)
        raise
    finally:
        _state.rows = None
    return [out[i : i + 1] for i in range(b)]
