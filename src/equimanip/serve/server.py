"""PolicyServer: one loaded policy answering observation -> action over websockets.

Each connection has its own session: a controller (observation history, action queue) and
the seed of its sampling noise, so clients never see each other's state; a ``reset`` starts a
new episode for that connection only. The policy's weights are shared, so a policy's
``reset()`` must hold no per-episode state of its own (no built-in family has any).

Threads: the asyncio event loop reads, checks and answers messages; every call into the
policy runs on ONE inference thread (requests of all clients queue there, in arrival order),
so the loop keeps serving pings, errors and other clients while a chunk is sampled, and the
policy is never entered by two threads at once. torch's intra-op threads parallelise each call.

Batching (``max_batch`` > 1, the default): the ``act`` steps that need a prediction (a client
whose action queue is empty) and the ``infer`` requests of different connections that arrive
together run as ONE ``predict_action`` on a batch of their rows. A dispatcher on the event loop
collects them: it prepares every request that arrived (on the inference thread: the
controller records the frame and says whether the policy must run; a step served from the
queue is answered at once), then waits at most ``batch_window_ms`` for more (from the oldest
row, or from the previous batch's answers when later: its clients come back together), and
runs the rows as one forward as soon as ``max_batch`` rows are there, every open connection
has one, or the window ends; requests that arrive meanwhile form the next batch.
Only rows whose policy inputs have the same keys, shapes and dtypes are batched (others run
alone), and each row's sampling noise is drawn from its own connection's generator exactly as
when it runs alone (``_batch.py``), so batching changes no client's actions beyond float32
rounding of the batched kernels. ``max_batch=1`` runs every request alone, as before.

Bad input never ends the server nor another client's session: a message that is not msgpack,
over ``max_message_bytes``, of an unknown type, or with observations of the wrong keys, shapes
or dtypes is answered with an ``error`` message naming the problem, and the connection goes
on; an ``act`` before the connection's first ``reset`` is answered with ``no_episode``. Only a
frame over the transport limit (4 x max_message_bytes: it cannot be skipped unread) closes its
connection, with websocket close code 1009. A connection that is no websocket (a browser, a
port scanner, a client that gives up mid-handshake) is logged as one line naming the peer.

The protocol, for a client in any language: docs/serve.md.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
import os
import secrets
import sys
import threading
import time
import weakref
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from equimanip.eval import controller_for, load_for_eval

from ._batch import NotRowwise, predict_rows, signature
from ._spec import TEXT_KEYS, check_observation, obs_spec
from .protocol import PROTOCOL_VERSION, ProtocolError, pack, unpack

__all__ = [
    "DEFAULT_BATCH_WINDOW_MS",
    "DEFAULT_MAX_BATCH",
    "DEFAULT_MAX_MESSAGE_BYTES",
    "PolicyServer",
    "default_threads",
    "serve_in_thread",
]

log = logging.getLogger("equimanip.serve")

DEFAULT_MAX_MESSAGE_BYTES = 16 * 2**20
DEFAULT_MAX_BATCH = 8  # rows of one batched forward
DEFAULT_BATCH_WINDOW_MS = 5.0  # the most a row waits for others (a tenth of a small chunk)
TRANSPORT_FACTOR = 4  # frames up to this many times max_message_bytes get an error reply
RUN_KEYS = ("task", "setting", "n_points", "table_points", "gripper_points", "point_rgb")
_MAX_SEED = 2**63 - 1


def default_threads() -> int:
    """torch intra-op threads for the inference thread: half the cores, at most 4.

    The other half is left to the event loop, the clients and the robot's own processes.
    Every intra-op parallel region waits for its slowest thread, so threads that compete
    with other work for the cores are slower than fewer threads: measured 2026-12 on a
    2-core machine under other load, a tiny dp3 chunk took 13-39 ms with 1 thread and
    100-3,856 ms with 2. Small policies gain little past 4 threads."""
    return max(1, min(4, (os.cpu_count() or 2) // 2))


class _Session:
    """One connection's episode: controller, generator for ``infer``, counters, and the frame
    shapes of the episode's first step (its history is stacked, so they may not change)."""

    __slots__ = ("__weakref__", "controller", "generator", "seed", "episode", "steps", "peer",
                 "shapes", "kinds")  # fmt: skip

    def __init__(self, peer: str) -> None:
        self.controller: Any = None
        self.generator: torch.Generator | None = None
        self.seed: int | None = None
        self.episode, self.steps, self.peer = 0, 0, peer
        self.shapes: dict[str, tuple[int, ...]] = {}
        self.kinds: dict[str, str] = {}  # "uint8" or "float", per array key

    def check_same_frames(self, obs: Mapping[str, Any]) -> None:
        """ValueError if a frame's shape, or its kind of dtype (uint8 / float: an image's
        0..255 or 0..1), differs from the episode's first frame's. Checks every key before
        recording any, so that a refused frame leaves the episode as it was."""
        new_shapes, new_kinds = {}, {}
        for k, x in obs.items():
            shape = getattr(x, "shape", None)
            if shape is None:
                continue
            first = self.shapes.get(k, tuple(shape))
            if first != tuple(shape):
                raise ValueError(
                    f"observation {k!r} has shape {tuple(shape)}, but this episode's first "
                    f"frame had {first}: keep the shapes within an episode (or reset)"
                )
            kind = "float" if x.dtype.kind == "f" else str(x.dtype)
            was = self.kinds.get(k, kind)
            if was != kind:
                raise ValueError(
                    f"observation {k!r} is {x.dtype}, but this episode's first frame was "
                    f"{was}: keep one dtype within an episode (or reset)"
                )
            new_shapes[k], new_kinds[k] = tuple(shape), kind
        self.shapes.update(new_shapes)
        self.kinds.update(new_kinds)

    def close(self) -> None:
        self.controller = self.generator = None


class _Job:
    """One ``act`` / ``infer`` request on its way through the dispatcher: prepared on the
    inference thread into a ``reply`` or a policy input ``row`` (with its generator), then,
    for a row, predicted in a batch and finished into a ``reply``; or an ``error``."""

    __slots__ = ("session", "kind", "obs", "future", "t0", "ctrl", "row", "generator",
                 "before", "reply", "error")  # fmt: skip

    def __init__(self, session: _Session, kind: str, obs: dict, future: asyncio.Future,
                 t0: float) -> None:  # fmt: skip
        self.session, self.kind, self.obs, self.future, self.t0 = session, kind, obs, future, t0
        self.ctrl: Any = None
        self.row: dict[str, Any] | None = None
        self.generator: torch.Generator | None = None
        self.before: int | None = None
        self.reply: dict | None = None
        self.error: BaseException | None = None

    def resolve(self) -> None:
        """Hand the reply (or error) to the request's handler, unless it is gone."""
        if not self.future.done():  # done: the handler was cancelled (the server stops)
            if self.error is not None:
                self.future.set_exception(self.error)
            else:
                self.future.set_result(self.reply)
        # the dispatcher's locals may outlive the request: keep no session alive
        self.session = self.ctrl = self.obs = self.row = self.generator = None


def _peer(ws: Any) -> str:
    try:
        addr = ws.remote_address
    except Exception:  # a connection whose transport is gone
        addr = None
    return ":".join(map(str, addr[:2])) if addr else "?"


def _reason(err: BaseException | None) -> str:
    """``Type: message`` of an exception and the messages of its causes, on one line."""
    if err is None:
        return "unknown reason"
    parts, seen = [f"{type(err).__name__}: {err}"], 0
    cause = err.__cause__ or err.__context__
    while cause is not None and seen < 3:
        text = str(cause)
        if text and text not in parts[-1]:
            parts.append(text)
        cause, seen = cause.__cause__ or cause.__context__, seen + 1
    text = "; ".join(parts)  # a peer's bytes may be in it: one printable line, kept short
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    return text if len(text) <= 300 else text[:297] + "..."


class _HandshakeLog(logging.LoggerAdapter):
    """websockets' server logger, but a failed opening handshake (an HTTP client or browser, a
    port scanner or health check, a client that gives up half-way) is ONE line on
    ``equimanip.serve`` naming the peer and the reason, not an ERROR with a traceback."""

    def log(self, level: int, msg: Any, *args: Any, **kwargs: Any) -> None:
        if msg == "opening handshake failed":  # logged inside websockets' ``except``
            ws = (kwargs.get("extra") or {}).get("websocket")
            log.warning("refused %s: not a websocket handshake (%s)", _peer(ws),
                        _reason(sys.exc_info()[1]))  # fmt: skip
            return
        super().log(level, msg, *args, **kwargs)


def _error(code: str, message: str, request: str | None = None, rid: Any = None) -> dict:
    out = {"type": "error", "error": code, "message": message, "request": request}
    if rid is not None:
        out["id"] = rid
    return out


def _control_hz(info: Mapping[str, Any]) -> float | None:
    """The run's control rate: data.json's ``control_hz`` (a LeRobot import's ``fps``), else
    the benchmark's for its tasks; None when the run does not say."""
    for key in ("control_hz", "fps"):
        if info.get(key):
            return float(info[key])
    task = info.get("task")
    if not task:
        return None
    from equimanip.envs import TASKS, EquiManipEnv

    if task in TASKS or task == "multi":  # one control step per rendered frame
        return float(EquiManipEnv.metadata["render_fps"])
    return None


class PolicyServer:
    """Serve ``policy`` (eval mode; on the device it is on) to websocket clients.

    Args:
        policy: a Policy (``config.obs_keys``, ``n_obs_steps``, ``horizon``,
            ``n_action_steps``; ``predict_action``) or any object the evaluator can step.
        info: the run's ``data.json`` (task, n_points, ...), sent in the metadata.
        token: if set, a connection must send ``Authorization: Bearer <token>``; any other
            is answered with an ``unauthorized`` error and closed (close code 1008).
        max_message_bytes: larger requests are answered with a ``too_large`` error.
        threads: torch intra-op threads of the inference thread (None: torch's setting).
        max_batch: the most rows of one batched forward (1: every request runs alone).
        batch_window_ms: the most a request that needs the policy waits for requests of
            other connections to batch with (none when every open connection has one).

    Use :meth:`from_run`, then ``await server.serve(host, port)`` (blocks) or
    :func:`serve_in_thread` (a background thread, for notebooks and tests).
    """

    def __init__(
        self,
        policy: Any,
        info: Mapping[str, Any] | None = None,
        *,
        token: str | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        threads: int | None = None,
        max_batch: int = DEFAULT_MAX_BATCH,
        batch_window_ms: float = DEFAULT_BATCH_WINDOW_MS,
    ) -> None:
        if isinstance(max_batch, bool) or not isinstance(max_batch, int) or max_batch < 1:
            raise ValueError(f"max_batch={max_batch!r} must be an integer >= 1 (1: no batching)")
        if not (isinstance(batch_window_ms, (int, float)) and 0 <= batch_window_ms <= 1000):
            raise ValueError(f"batch_window_ms={batch_window_ms!r} must be in [0, 1000]")
        if threads is not None and threads < 1:
            raise ValueError(f"threads={threads} must be >= 1 (or None: torch's setting)")
        if max_message_bytes < 1024:
            raise ValueError(f"max_message_bytes={max_message_bytes} must be >= 1024")
        if token is not None and not token:
            raise ValueError("token='' is empty: give a secret, or None for no token")
        self.policy = policy.eval() if hasattr(policy, "eval") else policy
        self.info = dict(info or {})
        self.token = token
        self.max_message_bytes = int(max_message_bytes)
        cfg = policy.config
        self.spec = obs_spec(policy)
        self.n_obs_steps = int(cfg.n_obs_steps)
        probe = controller_for(self.policy, 0)  # fails here, not on a client's first step
        self.metadata: dict[str, Any] = {
            "type": "metadata",
            "protocol": PROTOCOL_VERSION,
            "policy": getattr(cfg, "name", type(policy).__name__),
            "obs": self.spec,
            "text_keys": list(TEXT_KEYS),
            "obs_keys": list(cfg.obs_keys),
            "n_obs_steps": self.n_obs_steps,
            "horizon": int(cfg.horizon),
            "n_action_steps": int(cfg.n_action_steps),
            "action_start": int(getattr(cfg, "action_start", cfg.n_obs_steps - 1)),
            "action_dim": int(getattr(cfg, "action_dim", 10)),
            "control_hz": _control_hz(self.info),
            "controller": type(probe).__name__,
            "equivariance_group": getattr(type(policy), "equivariance_group", None),
            "run": {k: self.info.get(k) for k in RUN_KEYS},
            "max_message_bytes": self.max_message_bytes,
            "max_batch": int(max_batch),
            "batch_window_ms": float(batch_window_ms),
        }
        self._metadata_bytes = pack(self.metadata)
        self.threads = threads
        self._executor: ThreadPoolExecutor | None = None  # the inference thread, while serving
        self._active: set[_Session] = set()
        self._alive: weakref.WeakSet[_Session] = weakref.WeakSet()
        self.requests = self.errors = self.connections_total = 0
        self.max_batch, self.batch_window = int(max_batch), float(batch_window_ms) / 1e3
        # predict_action calls; those on 2+ rows, and their rows; the largest batch
        self.forwards = self.batched_forwards = self.batched_rows = self.largest_batch = 0
        self._rowwise = True  # False once the policy's noise proved not splittable by row
        self._pending: list[_Job] = []  # arrived, not yet prepared
        self._wake: asyncio.Event | None = None
        self._dispatcher: asyncio.Task | None = None
        self._server: Server | None = None

    @classmethod
    def from_run(cls, run: str | Path, *, device: str = "cpu", **kwargs: Any) -> PolicyServer:
        """Load a training run directory (its EMA ``policy/`` and ``data.json``) or a saved
        policy directory, as the evaluator does, onto ``device``."""
        policy, info = load_for_eval(run)
        return cls(policy.to(device), info, **kwargs)

    # ---------------------------------------------------------------- state, for tests
    @property
    def n_connections(self) -> int:
        """Connections open now."""
        return len(self._active)

    @property
    def n_sessions_alive(self) -> int:
        """Session objects not yet freed (equals n_connections once garbage is collected)."""
        return len(self._alive)

    @property
    def stats(self) -> dict[str, Any]:
        """Counters since start: requests, errors, connections, and the policy's forwards
        (``forwards``; ``batched_forwards`` of 2+ rows, holding ``batched_rows`` rows; the
        ``largest_batch``). Also the reply to a ``stats`` request."""
        return {
            "requests": self.requests,
            "errors": self.errors,
            "connections": self.connections_total,
            "forwards": self.forwards,
            "batched_forwards": self.batched_forwards,
            "batched_rows": self.batched_rows,
            "largest_batch": self.largest_batch,
        }

    @property
    def port(self) -> int:
        if self._server is None:
            raise RuntimeError("the server is not listening")
        return int(self._server.sockets[0].getsockname()[1])

    # ---------------------------------------------------------------- policy calls
    def _new_episode(self, session: _Session, seed: int) -> None:
        """(inference thread) A fresh controller, seeded as the evaluator seeds one."""
        session.controller = controller_for(self.policy, seed)
        session.controller.reset()
        device = next(iter(self.policy.buffers()), torch.empty(0)).device
        session.generator = torch.Generator(device).manual_seed(seed)
        session.seed, session.steps, session.shapes, session.kinds = seed, 0, {}, {}
        session.episode += 1

    def _act(self, session: _Session, obs: dict) -> dict:
        ctrl = session.controller
        before = getattr(ctrl, "n_predictions", None)
        reply = self._action_reply(session, ctrl, before, ctrl.act(obs))
        self.forwards += reply["new_chunk"]
        return reply

    def _action_reply(self, session: _Session, ctrl: Any, before: int | None,
                      action: Any) -> dict:  # fmt: skip
        session.steps += 1
        new = before is not None and getattr(ctrl, "n_predictions", None) != before
        action = np.asarray(action, dtype=np.float32)
        return {"type": "action", "action": action, "step": session.steps, "new_chunk": new}

    def _infer(self, session: _Session, obs: dict) -> dict:
        batch = self._infer_input(session, obs)
        with torch.no_grad():
            chunk = self.policy.predict_action(batch, generator=session.generator)
        self.forwards += 1
        return self._chunk_reply(chunk)

    def _infer_input(self, session: _Session, obs: dict) -> dict[str, Any]:
        if session.generator is None:  # stateless: noise drawn from a random seed, no episode
            device = next(iter(self.policy.buffers()), torch.empty(0)).device
            session.generator = torch.Generator(device).manual_seed(secrets.randbelow(_MAX_SEED))
        device = session.generator.device
        batch: dict[str, Any] = {}
        for k, v in obs.items():
            if isinstance(v, str):
                batch[k] = [v]
                continue
            t = torch.from_numpy(v)
            batch[k] = (t.float() if t.is_floating_point() else t)[None].to(device)
        return batch

    @staticmethod
    def _chunk_reply(chunk: torch.Tensor) -> dict:
        return {"type": "chunk", "actions": chunk[0].detach().to("cpu", torch.float32).numpy()}

    # ---------------------------------------------------------------- batching
    def _prepare(self, jobs: list[_Job]) -> None:
        """(inference thread) Each job into a reply, or a policy input row to predict."""
        for job in jobs:
            try:
                session = job.session
                if job.kind == "infer":
                    job.row = self._infer_input(session, job.obs)
                    job.generator = session.generator
                    continue
                ctrl = job.ctrl = session.controller
                if ctrl is None:
                    raise RuntimeError("the connection's episode is gone")
                gen = getattr(ctrl, "generator", None)
                if not (hasattr(ctrl, "begin_act") and isinstance(gen, torch.Generator)):
                    job.reply = self._act(session, job.obs)  # a controller of its own: alone
                    continue
                job.before = ctrl.n_predictions
                row = ctrl.begin_act(job.obs)
                if row is None:  # from the queue
                    job.reply = self._action_reply(session, ctrl, job.before, ctrl.end_act(None))
                else:
                    job.row, job.generator = row, gen
            except Exception as err:
                job.error, job.row = err, None

    def _finish(self, job: _Job, out: torch.Tensor) -> None:
        if job.kind == "infer":
            job.reply = self._chunk_reply(out)
        else:
            action = job.ctrl.end_act(out)
            job.reply = self._action_reply(job.session, job.ctrl, job.before, action)

    def _alone(self, job: _Job) -> None:
        self.forwards += 1
        try:
            with torch.no_grad():
                out = self.policy.predict_action(job.row, generator=job.generator)
            self._finish(job, out)
        except Exception as err:
            job.error = err

    def _forward(self, jobs: list[_Job]) -> None:
        """(inference thread) Predict the rows of ``jobs``: one forward per group of rows with
        the same input signature (a group of one, or a policy whose noise is not drawn row by
        row, runs alone, as without batching)."""
        groups: dict[Any, list[_Job]] = {}
        for i, job in enumerate(jobs):
            sig = signature(job.row)
            groups.setdefault(i if sig is None else sig, []).append(job)
        for group in groups.values():
            if len(group) == 1 or not self._rowwise:
                for job in group:
                    self._alone(job)
                continue
            try:
                outs = predict_rows(self.policy, [j.row for j in group],
                                    [j.generator for j in group])  # fmt: skip
            except NotRowwise as err:
                self._rowwise = False
                log.warning("batching off: %s; every request runs alone", err)
                outs = None
            except Exception as err:  # one row's failure must not fail the others: rerun
                log.info("a batch of %d rows failed (%s); running them one by one",
                         len(group), _reason(err))  # fmt: skip
                outs = None
            if outs is None:
                for job in group:
                    self._alone(job)
                continue
            self.forwards += 1
            self.batched_forwards += 1
            self.batched_rows += len(group)
            self.largest_batch = max(self.largest_batch, len(group))
            for job, out in zip(group, outs):
                try:
                    self._finish(job, out)
                except Exception as err:
                    job.error = err

    async def _submit(self, session: _Session, kind: str, obs: dict) -> dict:
        loop = asyncio.get_running_loop()
        job = _Job(session, kind, obs, loop.create_future(), loop.time())
        self._pending.append(job)
        self._wake.set()
        return await job.future

    async def _dispatch(self) -> None:
        """(event loop) Prepare arriving requests, collect rows, run them in batches."""
        loop = asyncio.get_running_loop()
        rows: list[_Job] = []
        answered = 0.0  # when the last batch was answered: its clients' next requests come soon
        while True:
            taken: list[_Job] = []
            try:
                if not self._pending and not rows:
                    self._wake.clear()
                    await self._wake.wait()
                if self._pending:
                    taken, self._pending = self._pending, []
                    self._wake.clear()
                    await loop.run_in_executor(self._executor, self._prepare, taken)
                    for job in taken:
                        if job.row is None:  # answered (from the queue) or refused
                            job.resolve()
                        else:
                            rows.append(job)
                    taken = []
                    continue  # more may have arrived meanwhile
                full = len(rows) >= min(self.max_batch, max(1, len(self._active)))
                # the window opens with the oldest row, or with the last answers if later, so
                # rows that queued behind a forward wait for that forward's clients to come
                # back (else clients split into groups whose batches alternate for good)
                wait = max(rows[0].t0, answered) + self.batch_window - loop.time()
                if not full and wait > 0:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(self._wake.wait(), wait)
                    continue
                taken, rows = rows[: self.max_batch], rows[self.max_batch :]
                await loop.run_in_executor(self._executor, self._forward, taken)
                for job in taken:
                    job.resolve()
                taken, answered = [], loop.time()
            except asyncio.CancelledError:
                for job in taken + rows + self._pending:
                    job.future.cancel()
                raise
            except Exception as err:  # a bug here must not hang the clients waiting
                log.exception("the batch dispatcher failed")
                for job in taken + rows:
                    if job.reply is None and job.error is None:
                        job.error = err
                    job.resolve()
                rows = []

    # ---------------------------------------------------------------- messages
    async def _call(self, fn: Callable, *args: Any) -> Any:
        return await asyncio.get_running_loop().run_in_executor(self._executor, fn, *args)

    async def _answer(self, session: _Session, raw: bytes | str) -> dict | bytes:
        try:
            return await self._answer_or_raise(session, raw)
        except Exception as err:  # a bug outside a request's own handling: a reply, not a 1011
            log.exception("a message from %s failed", session.peer)
            return _error("internal", f"{type(err).__name__}: {err}")

    async def _answer_or_raise(self, session: _Session, raw: bytes | str) -> dict | bytes:
        self.requests += 1
        if len(raw) > self.max_message_bytes:
            return _error(
                "too_large",
                f"message of {len(raw)} bytes is over max_message_bytes={self.max_message_bytes}",
            )
        try:
            msg = unpack(raw)
        except ProtocolError as err:
            return _error("bad_request", str(err))
        kind, rid = msg["type"], msg.get("id")
        try:
            if kind == "metadata":
                return self._metadata_bytes if rid is None else {**self.metadata, "id": rid}
            if kind == "stats":
                return {"type": "stats", **self.stats, **({} if rid is None else {"id": rid})}
            if kind == "reset":
                seed = msg.get("seed")
                if seed is None:
                    seed = secrets.randbelow(_MAX_SEED)
                elif (
                    isinstance(seed, bool)
                    or not isinstance(seed, int)
                    or not (0 <= seed <= _MAX_SEED)
                ):
                    raise ValueError(f"seed={seed!r} must be an integer in [0, 2**63 - 1] or nil")
                await self._call(self._new_episode, session, seed)
                reply = {"type": "reset", "seed": seed, "episode": session.episode}
            elif kind == "act":
                if session.controller is None:
                    return _error(
                        "no_episode",
                        "act before reset: this connection has no episode yet; send "
                        "{'type': 'reset', 'seed': int or nil} first (and at each new episode)",
                        kind,
                        rid,
                    )
                obs = check_observation(msg.get("obs"), self.spec)
                session.check_same_frames(obs)
                if self._dispatcher is not None:
                    reply = await self._submit(session, "act", obs)
                else:
                    reply = await self._call(self._act, session, obs)
            elif kind == "infer":
                obs = check_observation(msg.get("obs"), self.spec, window=self.n_obs_steps)
                if self._dispatcher is not None:
                    reply = await self._submit(session, "infer", obs)
                else:
                    reply = await self._call(self._infer, session, obs)
            else:
                raise ValueError(
                    f"unknown message type {kind!r} (reset, act, infer, metadata or stats)"
                )
        except ValueError as err:  # bad input, as the checks and the policy name it
            return _error("bad_request", str(err), kind, rid)
        except Exception as err:  # a bug or a failed device: this request fails, not the server
            log.exception("request %r from %s failed", kind, session.peer)
            return _error("internal", f"{type(err).__name__}: {err}", kind, rid)
        if rid is not None:
            reply["id"] = rid
        return reply

    def _authorized(self, ws: ServerConnection) -> bool:
        if self.token is None:
            return True
        got = (ws.request.headers.get("Authorization") or "") if ws.request else ""
        return hmac.compare_digest(got.encode(), f"Bearer {self.token}".encode())

    async def handler(self, ws: ServerConnection) -> None:
        """One connection: metadata, then one reply per request, until it closes."""
        peer = _peer(ws)
        self.connections_total += 1
        if not self._authorized(ws):
            log.warning("refused %s: wrong or missing token", peer)
            with contextlib.suppress(ConnectionClosed):
                await ws.send(pack(_error("unauthorized", "a valid token is required "
                                          "(header 'Authorization: Bearer <token>')")))  # fmt: skip
                await ws.close(1008, "unauthorized")
            return
        session = _Session(peer)
        self._active.add(session)
        self._alive.add(session)
        log.info("connected %s (%d open)", peer, len(self._active))
        try:
            await ws.send(self._metadata_bytes)
            async for raw in ws:
                reply = await self._answer(session, raw)
                if isinstance(reply, dict) and reply.get("type") == "error":
                    self.errors += 1
                    log.info("%s: %s: %s", peer, reply["error"], reply["message"])
                await ws.send(reply if isinstance(reply, bytes) else pack(reply))
        except ConnectionClosed:
            pass  # the client went away, even mid-request: its session goes with it
        finally:
            self._active.discard(session)
            session.close()
            log.info("disconnected %s (%d open)", peer, len(self._active))

    # ---------------------------------------------------------------- lifecycle
    async def start(self, host: str = "127.0.0.1", port: int = 8765) -> Server:
        """Listen on ``host:port`` (port 0: any free port, see :attr:`port`)."""
        if self._server is not None:
            raise RuntimeError("PolicyServer.start: already serving")
        init = (torch.set_num_threads, (self.threads,)) if self.threads else (None, ())
        self._executor = ThreadPoolExecutor(
            1, thread_name_prefix="equimanip-infer", initializer=init[0], initargs=init[1]
        )
        try:
            self._server = await serve(
                self.handler,
                host,
                port,
                compression=None,  # arrays hardly compress; deflate would cost more than it saves
                max_size=TRANSPORT_FACTOR * self.max_message_bytes,
                max_queue=4,
                server_header=None,
                logger=_HandshakeLog(logging.getLogger("websockets.server"), {}),
            )
        except OSError as err:
            self._executor.shutdown()
            self._executor = None
            raise OSError(
                err.errno, f"cannot listen on {host}:{port}: {err.strerror or err}"
            ) from err
        if self.max_batch > 1:
            self._wake = asyncio.Event()
            self._dispatcher = asyncio.create_task(self._dispatch(), name="equimanip-batch")
        return self._server

    async def close(self) -> None:
        """Stop listening, close every connection, and finish the inference thread."""
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
        if self._dispatcher is not None:
            task, self._dispatcher = self._dispatcher, None
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if self._executor is not None:  # waits for a request in flight, off the event loop
            ex, self._executor = self._executor, None
            await asyncio.to_thread(ex.shutdown, True)

    async def serve(
        self,
        host: str = "127.0.0.1",
        port: int = 8765,
        *,
        stop: asyncio.Event | None = None,
        ready: Callable[[str], None] | None = None,
    ) -> None:
        """Serve until ``stop`` is set (forever if None); ``ready(url)`` once listening."""
        await self.start(host, port)
        try:
            if ready is not None:
                ready(f"ws://{_url_host(host)}:{self.port}")
            await (stop.wait() if stop is not None else asyncio.get_running_loop().create_future())
        finally:
            await self.close()


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


@contextlib.contextmanager
def serve_in_thread(
    server: PolicyServer, host: str = "127.0.0.1", port: int = 0, *, timeout: float = 30.0
) -> Iterator[str]:
    """Run ``server`` on an event loop in a background thread; yields its ``ws://`` URL and
    stops it (closing every connection) on exit. Start-up errors (port in use) are raised."""
    started = threading.Event()
    box: dict[str, Any] = {}

    def run() -> None:
        async def main() -> None:
            box["loop"], box["stop"] = asyncio.get_running_loop(), asyncio.Event()

            def ready(url: str) -> None:
                box["url"] = url
                started.set()

            await server.serve(host, port, stop=box["stop"], ready=ready)

        try:
            asyncio.run(main())
        except BaseException as err:  # reported to the caller if start-up failed
            box["error"] = err
            started.set()

    thread = threading.Thread(target=run, name="equimanip-serve", daemon=True)
    thread.start()
    t0 = time.monotonic()
    while not started.wait(0.05):
        if time.monotonic() - t0 > timeout:
            raise TimeoutError(f"the policy server did not start within {timeout:g} s")
    if "error" in box:
        raise box["error"]
    try:
        yield box["url"]
    finally:
        box["loop"].call_soon_threadsafe(box["stop"].set)
        thread.join(timeout)
