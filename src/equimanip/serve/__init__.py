"""equimanip.serve: a trained policy behind a websocket, for robots (openpi-style).

Server (``equimanip serve --run runs/dp3``, or from Python)::

    from equimanip.serve import PolicyServer, serve_in_thread
    server = PolicyServer.from_run("runs/dp3", token="s3cret")
    with serve_in_thread(server, port=8765) as url:   # or: asyncio.run(server.serve(...))
        ...

Client (needs numpy, msgpack and websockets only)::

    from equimanip.serve import PolicyClient
    with PolicyClient("ws://127.0.0.1:8765", token="s3cret") as client:
        client.reset(seed=0)
        action = client.act(obs)        # one frame {key: array} -> (10,) float32

``equimanip eval --remote ws://HOST:PORT`` evaluates through a server
(:class:`RemotePolicy`). The messages and the array encoding are in :mod:`.protocol`.
The server's names are imported on first use, so a client does not import torch.
"""

from __future__ import annotations

from typing import Any

from .client import TOKEN_ENV, PolicyClient, RemoteController, RemotePolicy
from .protocol import (
    PROTOCOL_VERSION,
    ProtocolError,
    RemoteError,
    Unauthorized,
    decode_array,
    encode_array,
    pack,
    unpack,
)

__all__ = [
    "DEFAULT_MAX_MESSAGE_BYTES",
    "PROTOCOL_VERSION",
    "PolicyClient",
    "PolicyServer",
    "ProtocolError",
    "RemoteController",
    "RemoteError",
    "RemotePolicy",
    "TOKEN_ENV",
    "Unauthorized",
    "decode_array",
    "encode_array",
    "pack",
    "serve_in_thread",
    "unpack",
]

_SERVER_NAMES = ("DEFAULT_MAX_MESSAGE_BYTES", "PolicyServer", "serve_in_thread")


def __getattr__(name: str) -> Any:
    if name in _SERVER_NAMES:
        from . import server

        return getattr(server, name)
    raise AttributeError(f"module 'equimanip.serve' has no attribute {name!r}")
