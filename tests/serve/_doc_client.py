"""A client of ``equimanip serve`` written from docs/serve.md alone: websockets, msgpack and
numpy, nothing of equimanip (test_serve_doc_client.py checks this file's imports). It is what a
third party would write; the tests drive the server with it."""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np
from websockets.sync.client import connect

__all__ = ["DocClient", "ServerError", "decode", "encode"]


class ServerError(Exception):
    """An ``error`` reply: ``code`` (``bad_request``, ``no_episode``, ...) and ``message``."""

    def __init__(self, reply: dict) -> None:
        super().__init__(f"{reply['error']}: {reply['message']}")
        self.code, self.message, self.reply = reply["error"], reply["message"], reply


def encode(a: Any) -> dict:
    """An array as the page's four-key map (C order, numpy's ``dtype.str``)."""
    a = np.ascontiguousarray(a)
    return {"__ndarray__": 1, "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def _hook(m: dict) -> Any:
    if "__ndarray__" in m:
        return np.frombuffer(m["data"], np.dtype(m["dtype"])).reshape(m["shape"])
    return m


def decode(data: bytes) -> dict:
    return msgpack.unpackb(data, raw=False, object_hook=_hook)


class DocClient:
    """One connection. ``metadata``: the first message the server sent (or the ``error``
    it sent instead, for a refused token)."""

    def __init__(self, url: str, token: str | None = None, timeout: float = 30.0) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else None
        self.timeout = timeout
        self.ws = connect(url, additional_headers=headers, compression=None, proxy=None,
                          open_timeout=timeout)  # fmt: skip
        self.metadata = decode(self.ws.recv(timeout=timeout))

    def send_raw(self, data: bytes | str) -> dict:
        """Send one frame as it is; the decoded reply (an ``error`` reply returned, not raised)."""
        self.ws.send(data)
        return decode(self.ws.recv(timeout=self.timeout))

    def ask(self, msg: dict) -> dict:
        """Send a request map; its reply, or ServerError for an ``error`` reply."""
        reply = self.send_raw(msgpack.packb(msg, use_bin_type=True))
        if reply["type"] == "error":
            raise ServerError(reply)
        return reply

    def reset(self, seed: int | None = None) -> dict:
        return self.ask({"type": "reset", "seed": seed})

    def act(self, frame: dict) -> dict:
        obs = {k: v if isinstance(v, str) else encode(v) for k, v in frame.items()}
        return self.ask({"type": "act", "obs": obs})

    def infer(self, window: dict) -> dict:
        return self.ask({"type": "infer", "obs": {k: encode(v) for k, v in window.items()}})

    def close(self) -> None:
        self.ws.close()

    def __enter__(self) -> DocClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
