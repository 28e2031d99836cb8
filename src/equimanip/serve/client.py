"""Clients of ``equimanip serve``: PolicyClient (a robot's side) and RemotePolicy (the
evaluator's). They need numpy, msgpack and websockets only: no torch on the robot.

    from equimanip.serve import PolicyClient

    with PolicyClient("ws://127.0.0.1:8765") as client:  # token: token= or $EQUIMANIP_SERVE_TOKEN
        client.metadata["obs"]          # {"agent_pos": {"shape": [13], "dtype": "float32"}, ...}
        client.reset(seed=0)            # a new episode, its sampling noise seeded
        while not done:
            action = client.act(obs)    # obs: one frame {key: array}; action (10,) float32
            obs, ... = env.step(action)

A client is one connection, for one thread at a time; open one per robot (or per worker).
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Mapping
from types import SimpleNamespace
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.sync.client import connect

from .protocol import PROTOCOL_VERSION, ProtocolError, RemoteError, Unauthorized, pack, unpack

__all__ = ["TOKEN_ENV", "PolicyClient", "RemoteController", "RemotePolicy"]

TOKEN_ENV = "EQUIMANIP_SERVE_TOKEN"  # the shared token, when not passed (kept out of `ps`)
_REPLY_LIMIT = 2**26


def _check_url(url: str) -> str:
    if not isinstance(url, str) or not url.startswith(("ws://", "wss://")):
        raise ValueError(f"url={url!r} must be a websocket URL: ws://HOST:PORT (or wss://)")
    return url


class PolicyClient:
    """One connection to a policy server (see the module docstring).

    Args:
        url: ``ws://HOST:PORT``.
        token: the server's shared token (default: ``$EQUIMANIP_SERVE_TOKEN`` if set).
        timeout: seconds to wait for each reply; a late reply fails with TimeoutError and
            closes the connection (its answer would arrive out of turn).
        open_timeout: seconds to connect and receive the metadata.

    Raises ConnectionError when the server cannot be reached or closes the connection,
    :class:`Unauthorized` for a refused token, :class:`RemoteError` when the server refuses
    a request (its message names the problem; the connection stays usable), ProtocolError
    for a server that speaks another protocol version.
    """

    def __init__(
        self,
        url: str,
        token: str | None = None,
        *,
        timeout: float = 60.0,
        open_timeout: float = 10.0,
    ) -> None:
        self.url, self.timeout = _check_url(url), float(timeout)
        token = token if token is not None else os.environ.get(TOKEN_ENV) or None
        headers = {"Authorization": f"Bearer {token}"} if token else None
        self._lock = threading.Lock()
        self.closed = False
        self._stack = contextlib.ExitStack()  # `with connect(...)`, the form websockets wants
        try:
            self._ws = self._stack.enter_context(connect(
                url,
                additional_headers=headers,
                open_timeout=open_timeout,
                compression=None,
                proxy=None,
                max_size=_REPLY_LIMIT,
                user_agent_header=None,
            ))  # fmt: skip
        except InvalidURI as err:
            raise ValueError(f"url={url!r} is not a valid websocket URL: {err}") from None
        except (OSError, TimeoutError, InvalidHandshake) as err:
            raise ConnectionError(
                f"cannot connect to the policy server at {url}: {err} (is `equimanip serve` "
                "running there?)"
            ) from err
        try:
            first = self._recv(open_timeout)
        except BaseException:
            self._shut()
            raise
        if first.get("type") == "error":
            self._shut()
            cls = Unauthorized if first.get("error") == "unauthorized" else RemoteError
            raise cls(str(first.get("error")), str(first.get("message")))
        if first.get("type") != "metadata" or first.get("protocol") != PROTOCOL_VERSION:
            self._shut()
            raise ProtocolError(
                f"{url} speaks protocol {first.get('protocol')!r} (first message "
                f"{first.get('type')!r}); this client speaks {PROTOCOL_VERSION}"
            )
        self.metadata: dict[str, Any] = first

    # ---------------------------------------------------------------- transport
    def _shut(self) -> None:
        self.closed = True
        self._stack.close()

    def _recv(self, timeout: float) -> dict[str, Any]:
        try:
            data = self._ws.recv(timeout=timeout)
        except TimeoutError:
            self._shut()
            raise TimeoutError(
                f"the policy server at {self.url} sent no reply within {timeout:g} s "
                "(connection closed)"
            ) from None
        except ConnectionClosed as err:
            raise self._closed_error(err) from None
        return unpack(data)

    def _closed_error(self, err: ConnectionClosed) -> ConnectionError:
        self._shut()
        rcvd = err.rcvd
        why = f"code {rcvd.code}" + (f": {rcvd.reason}" if rcvd.reason else "") if rcvd else ""
        return ConnectionError(
            f"the policy server at {self.url} closed the connection" + (f" ({why})" if why else "")
        )

    def request(self, msg: Mapping[str, Any], expect: str) -> dict[str, Any]:
        """Send one request and return its reply of type ``expect`` (RemoteError for an
        ``error`` reply)."""
        data = pack(msg)
        limit = int(self.metadata.get("max_message_bytes") or 0)
        if limit and len(data) > limit:
            raise ValueError(
                f"request {msg.get('type')!r} of {len(data)} bytes is over the server's "
                f"max_message_bytes={limit}"
            )
        with self._lock:
            if self.closed:
                raise ConnectionError(f"the connection to {self.url} is closed")
            try:
                self._ws.send(data)
            except ConnectionClosed as err:
                raise self._closed_error(err) from None
            reply = self._recv(self.timeout)
        if reply.get("type") == "error":
            raise RemoteError(str(reply.get("error")), str(reply.get("message")))
        if reply.get("type") != expect:
            raise ProtocolError(f"expected a {expect!r} reply, got {reply.get('type')!r}")
        return reply

    def _payload(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """The keys the policy observes (others are not sent); float64 frames as float32,
        which is what the policy computes in."""
        out: dict[str, Any] = {}
        for k, spec in self.metadata["obs"].items():
            if k in obs:
                x = np.asarray(obs[k])
                if spec.get("dtype") == "float32" and x.dtype == np.float64:
                    x = x.astype(np.float32)
                out[k] = x
        for k in self.metadata.get("text_keys", ()):
            if isinstance(obs.get(k), str):
                out[k] = obs[k]
        return out

    # ---------------------------------------------------------------- API
    def reset(self, seed: int | None = None) -> int:
        """Start a new episode on this connection; returns its seed (drawn when None)."""
        return int(self.request({"type": "reset", "seed": seed}, "reset")["seed"])

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """One control step: one observation frame ``{key: array}`` (world frame) -> the
        action ``(action_dim,)`` float32 to execute now. The server keeps the history."""
        return self.request({"type": "act", "obs": self._payload(obs)}, "action")["action"]

    def infer(self, obs: Mapping[str, Any]) -> np.ndarray:
        """Stateless: each key a window ``(n_obs_steps, *frame)`` -> the chunk ``(horizon,
        action_dim)``; execute ``[action_start : action_start + n_action_steps]``."""
        return self.request({"type": "infer", "obs": self._payload(obs)}, "chunk")["actions"]

    def close(self) -> None:
        if not self.closed:
            self._shut()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RemoteController:
    """The evaluator's controller interface over a connection: ``reset()`` starts the
    server-side episode with this controller's seed, ``act(obs)`` steps it."""

    def __init__(self, client: PolicyClient, seed: int) -> None:
        self.client, self.seed = client, int(seed)

    def reset(self) -> None:
        self.client.reset(self.seed)

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        return self.client.act(obs)


class RemotePolicy:
    """A served policy as the evaluator steps one: ``config`` (name, obs_keys, window),
    ``info`` (the run's data settings), ``make_controller(seed)``.

    Picklable: a copy (in an evaluation worker) opens its own connection on first use.
    ``equimanip.eval.evaluate(RemotePolicy(url), task, ...)`` runs the evaluation through
    the server; a controller's ``reset`` carries the episode seed, so a run matches local
    evaluation seed for seed.
    """

    def __init__(self, url: str, token: str | None = None, *, timeout: float = 60.0) -> None:
        self.url, self.token, self.timeout = _check_url(url), token, timeout
        self._client: PolicyClient | None = None
        meta = self.client.metadata
        self.metadata = meta
        self.config = SimpleNamespace(
            name=meta["policy"],
            obs_keys=tuple(meta["obs_keys"]),
            n_obs_steps=meta["n_obs_steps"],
            horizon=meta["horizon"],
            n_action_steps=meta["n_action_steps"],
            action_start=meta["action_start"],
            action_dim=meta["action_dim"],
        )
        # unknown settings (None) are left out, so that the evaluator's defaults apply
        self.info = {k: v for k, v in (meta.get("run") or {}).items() if v is not None}

    @property
    def client(self) -> PolicyClient:
        """This process's connection (opened on first use, again after close())."""
        if self._client is None or self._client.closed:
            self._client = PolicyClient(self.url, self.token, timeout=self.timeout)
        return self._client

    def make_controller(self, seed: int) -> RemoteController:
        return RemoteController(self.client, seed)

    def eval(self) -> RemotePolicy:
        return self

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_client": None}

    def __str__(self) -> str:
        return self.url
