"""The policy server: what it answers, that connections never share state, that bad input is
answered by name while every other client is served, and that disconnects leak nothing."""

import asyncio
import gc
import threading
import time

import msgpack
import numpy as np
import pytest
import torch
from _eval_fakes import ScriptedPolicy
from websockets.asyncio.client import connect as aconnect
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from equimanip.eval import controller_for, load_for_eval
from equimanip.serve import (
    TOKEN_ENV,
    PolicyClient,
    PolicyServer,
    RemoteError,
    Unauthorized,
    pack,
    serve_in_thread,
    unpack,
)


def _frames(n: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [{"agent_pos": rng.normal(size=13).astype(np.float32)} for _ in range(n)]


def _local_actions(run, seed: int, frames: list[dict]) -> np.ndarray:
    """The evaluator's own stepping of the run: its controller, seeded by ``seed``."""
    ctrl = controller_for(load_for_eval(run)[0], seed)
    ctrl.reset()
    return np.stack([ctrl.act(f) for f in frames])


def _raw(url: str, reset: bool = True):
    ws = connect(url, compression=None, proxy=None, open_timeout=10).__enter__()
    assert unpack(ws.recv(timeout=10))["type"] == "metadata"
    if reset:
        ws.send(pack({"type": "reset", "seed": 0}))
        assert unpack(ws.recv(timeout=30))["type"] == "reset"
    return ws


def _ask(ws, payload) -> dict:
    ws.send(payload if isinstance(payload, (bytes, str)) else pack(payload))
    return unpack(ws.recv(timeout=30))


def test_metadata_names_the_policy_window_and_observations(served):
    _, url = served
    with PolicyClient(url) as client:
        m = client.metadata
    assert (m["protocol"], m["policy"], m["controller"]) == (1, "dp", "ChunkedController")
    assert m["obs"] == {"agent_pos": {"shape": [13], "dtype": "float32"}}
    assert (m["n_obs_steps"], m["horizon"], m["n_action_steps"], m["action_start"]) == (2, 16, 8, 1)
    assert m["action_dim"] == 10 and m["run"]["task"] == "line" and m["control_hz"] is None
    # a run on a benchmark task has the benchmark's control rate; a cloud policy's points are
    # any number n, shared by its point keys
    pol = ScriptedPolicy()
    pol.config.obs_keys = ("point_cloud", "point_rgb", "agent_pos")
    meta = PolicyServer(pol, {"task": "pick_place", "n_points": 256}).metadata
    assert meta["control_hz"] == 10.0 and meta["run"]["n_points"] == 256
    assert meta["obs"]["point_cloud"] == {"shape": ["n", 3], "dtype": "float32"}
    assert meta["obs"]["point_rgb"] == {"shape": ["n", 3], "dtype": "float32"}


def test_act_and_infer_match_local_inference_with_the_same_seed(served, tiny_run):
    _, url = served
    frames = _frames(20)
    with PolicyClient(url) as client:
        assert client.reset(seed=7) == 7
        remote = np.stack([client.act(f) for f in frames])
        window = {"agent_pos": np.stack([frames[0]["agent_pos"], frames[1]["agent_pos"]])}
        client.reset(seed=3)
        chunk = client.infer(window)
    local = _local_actions(tiny_run, 7, frames)
    assert remote.dtype == np.float32 and remote.shape == (20, 10)
    np.testing.assert_array_equal(remote, local)  # bit for bit: same floats in, same seed
    assert not np.allclose(remote[:8], remote[8:16])  # two chunks, the second one sampled anew
    policy = load_for_eval(tiny_run)[0]
    with torch.no_grad():
        want = policy.predict_action(
            {"agent_pos": torch.from_numpy(window["agent_pos"])[None]},
            generator=torch.Generator().manual_seed(3),
        )[0]
    np.testing.assert_array_equal(chunk, want.numpy())


@pytest.mark.parametrize("max_batch", [8, 1])
def test_connections_never_share_state(tiny_run, max_batch):
    """Eight clients step interleaved episodes at once, each with its own seed and frames;
    each gets what it gets alone (bit for bit without batching, to float32 rounding when its
    chunks were sampled in batches with other clients'), and one client's reset leaves the
    others' alone."""
    server = PolicyServer.from_run(tiny_run, max_batch=max_batch)
    with serve_in_thread(server) as url:
        _connections_never_share_state(url, tiny_run, max_batch)
    assert (server.batched_forwards > 0) == (max_batch > 1), server.stats


def _connections_never_share_state(url, tiny_run, max_batch):
    same = (np.testing.assert_array_equal if max_batch == 1 else
            lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5))  # fmt: skip
    frames = {i: _frames(12, seed=i) for i in range(8)}
    want = {i: _local_actions(tiny_run, 100 + i, frames[i]) for i in range(8)}
    got: dict[int, list] = {i: [] for i in range(8)}
    errors = []
    barrier = threading.Barrier(8)

    def run(i: int) -> None:
        try:
            with PolicyClient(url) as client:
                client.reset(seed=100 + i)
                barrier.wait(timeout=30)
                for t, f in enumerate(frames[i]):
                    if i == 0 and t == 5:  # a reset of another episode on the side
                        with PolicyClient(url) as other:
                            other.reset(seed=5)
                            other.act(f)
                    got[i].append(client.act(f))
        except Exception as err:  # reported below, in the test's thread
            errors.append(err)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors
    for i in range(8):
        same(np.stack(got[i]), want[i])
    with PolicyClient(url) as client:  # reset starts the episode over: same actions again
        for _ in range(2):
            client.reset(seed=100)
            np.testing.assert_array_equal(np.stack([client.act(f) for f in frames[0]]), want[0])


class _ExplodingPolicy(ScriptedPolicy):
    """A policy with a bug: agent_pos x < -100 raises inside predict_action."""

    def predict_action(self, obs, generator=None):
        if float(obs["agent_pos"][0, -1, 0]) < -100:
            raise RuntimeError("simulated bug in the policy")
        return super().predict_action(obs, generator)


def test_bad_requests_are_answered_by_name_and_serving_goes_on():
    server = PolicyServer(_ExplodingPolicy(), {"task": "line"}, max_message_bytes=4096)
    good = {"type": "act", "obs": {"agent_pos": np.zeros(13, np.float32)}}
    bad_obs = lambda x: {"type": "act", "obs": {"agent_pos": x}}
    cases = [
        ("text frame", "bad_request", "expected a binary websocket message"),
        (b"\xc1\x01\x02", "bad_request", "byte 0xc1 at offset 0 of 3 starts no msgpack value"),
        (b"", "bad_request", "the message is empty"),
        (pack({"type": "act"})[:-2], "bad_request", "ends inside a msgpack value"),
        # a map with str and bin keys: was a 1011 close (sorting its keys raised TypeError)
        (msgpack.packb({"type": "act", b"obs": {}}), "bad_request",
         "map key b'obs' is msgpack bin, not str"),
        (msgpack.packb({b"type": "act", "obs": {}}), "bad_request", "map key b'type' is msgpack"),
        ({"type": "act", "obs": {"agent_pos": {"__ndarray__": 1, "dtype": "<f4", "shape": [13],
                                               b"data": b"0" * 52}}}, "bad_request",
         "map key b'data' is msgpack bin"),
        (pack({"type": "fly"}), "bad_request", "unknown message type 'fly'"),
        ({"type": "act"}, "bad_request", "'obs' must be a map"),
        ({"type": "act", "obs": {"agent_pose": np.zeros(13, np.float32)}}, "bad_request",
         r"lacks key 'agent_pos'; got ['agent_pose']"),
        (bad_obs(np.zeros(12, np.float32)), "bad_request", "must have shape (13,), got (12,)"),
        (bad_obs(np.zeros((1, 13), np.float32)), "bad_request", "got (1, 13)"),
        (bad_obs(np.zeros(13, np.int32)), "bad_request", "must be floating point, got int32"),
        (bad_obs([0.0] * 13), "bad_request", "must be an array"),
        (bad_obs(np.full(13, np.nan, np.float32)), "bad_request", "holds NaN or inf"),
        ({"type": "infer", "obs": {"agent_pos": np.zeros(13, np.float32)}}, "bad_request",
         "must have shape (2, 13), got (13,)"),
        ({"type": "reset", "seed": "abc"}, "bad_request", "seed='abc' must be an integer"),
        ({"type": "reset", "seed": -1}, "bad_request", "seed=-1 must be an integer"),
        (bad_obs(np.zeros(2000, np.float32)), "too_large", "over max_message_bytes=4096"),
        (bad_obs(np.full(13, -1e3, np.float32)), "internal", "simulated bug in the policy"),
    ]  # fmt: skip
    with serve_in_thread(server) as url:
        noisy, other = _raw(url), PolicyClient(url)
        other.reset(seed=1)
        for payload, code, message in cases:
            if code == "internal":  # a fresh episode: this act samples a chunk
                assert _ask(noisy, {"type": "reset", "seed": 0})["type"] == "reset"
            reply = _ask(noisy, payload)
            assert reply["type"] == "error" and reply["error"] == code, (payload, reply)
            assert message in reply["message"], (message, reply["message"])
            # the same connection and every other one go on being served
            assert _ask(noisy, good)["type"] == "action"
            assert other.act(good["obs"]).shape == (10,)
        # a request id is echoed, in an error too
        assert _ask(noisy, {**bad_obs(np.zeros(3, np.float32)), "id": 41})["id"] == 41
        assert _ask(noisy, {**good, "id": "a"})["id"] == "a"
        # the client names the server's refusal, and its connection stays usable
        with pytest.raises(RemoteError, match="bad_request: observation 'agent_pos' must have"):
            other.act({"agent_pos": np.zeros(3, np.float32)})
        with pytest.raises(ValueError, match="over the server's max_message_bytes=4096"):
            other.act({"agent_pos": np.zeros(5000, np.float32)})  # refused before sending
        assert other.act(good["obs"]).shape == (10,)
        # a frame past the transport limit (4 x max) cannot be skipped: that connection alone
        # is closed (1009, message too big); the others are served
        noisy.send(pack(bad_obs(np.zeros(5000, np.float32))))
        with pytest.raises(ConnectionClosed) as closed:
            noisy.recv(timeout=10)
        assert closed.value.rcvd.code == 1009
        assert other.act(good["obs"]).shape == (10,)
        assert _ask(_raw(url), good)["type"] == "action"
        other.close()
    assert server.errors == len(cases) + 2  # + the id case and the client's refused act


def test_a_cloud_that_changes_size_mid_episode_is_named():
    """A controller stacks an episode's frames: a point count that changes between steps is
    the client's error, named at once (unchecked, it went into the history silently and
    failed inside torch.stack at the next chunk), and a reset accepts the new size."""
    policy = ScriptedPolicy()
    policy.config.obs_keys = ("point_cloud", "agent_pos")
    frame = lambda n: {"point_cloud": np.zeros((n, 3), np.float32),
                       "agent_pos": np.zeros(13, np.float32)}  # fmt: skip
    with serve_in_thread(PolicyServer(policy)) as url, PolicyClient(url) as client:
        client.reset(seed=0)
        client.act(frame(32))
        with pytest.raises(RemoteError, match=r"'point_cloud' has shape \(16, 3\), but this "
                           r"episode's first frame had \(32, 3\)"):  # fmt: skip
            client.act(frame(16))
        assert client.act(frame(32)).shape == (10,)  # the episode goes on
        client.reset(seed=0)
        assert client.act(frame(16)).shape == (10,) and client.act(frame(16)).shape == (10,)


def test_token_is_checked_on_connect(tiny_run, monkeypatch):
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    server = PolicyServer.from_run(tiny_run, token="s3cret")
    with serve_in_thread(server) as url:
        for token in (None, "wrong", "s3cre"):
            with pytest.raises(Unauthorized, match="unauthorized: a valid token is required"):
                PolicyClient(url, token=token)
        ws = connect(url, compression=None, proxy=None).__enter__()  # no token: told, closed
        assert unpack(ws.recv(timeout=10))["error"] == "unauthorized"
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)
        assert closed.value.rcvd.code == 1008
        with PolicyClient(url, token="s3cret") as client:
            assert client.reset(seed=1) == 1
        monkeypatch.setenv(TOKEN_ENV, "s3cret")  # the variable, kept out of argv
        with PolicyClient(url) as client:
            assert client.metadata["policy"] == "dp"
        assert server.n_connections <= 1


def test_client_errors_are_clear(tiny_run):
    with pytest.raises(ValueError, match="must be a websocket URL"):
        PolicyClient("http://127.0.0.1:1")
    server = PolicyServer.from_run(tiny_run)
    with serve_in_thread(server) as url:
        client = PolicyClient(url)
    with pytest.raises(ConnectionError, match="cannot connect to the policy server at ws://"):
        PolicyClient(url)  # nobody listens there any more
    with pytest.raises(ConnectionError, match="closed the connection"):  # server stopped
        client.act(_frames(1)[0])
    with pytest.raises(ConnectionError, match="is closed"):
        client.reset()


class _SlowPolicy(ScriptedPolicy):
    def predict_action(self, obs, generator=None):
        time.sleep(1.0)
        return super().predict_action(obs, generator)


def test_a_late_reply_is_a_timeout_and_the_server_is_not_stuck():
    server = PolicyServer(_SlowPolicy())
    with serve_in_thread(server) as url:
        client = PolicyClient(url, timeout=0.2)
        client.reset(seed=0)
        with pytest.raises(TimeoutError, match="no reply within 0.2 s"):
            client.act(_frames(1)[0])
        with pytest.raises(ConnectionError, match="is closed"):
            client.act(_frames(1)[0])
        with PolicyClient(url) as again:  # the loop answered while the policy was busy
            assert again.metadata["policy"] == "scripted"
            assert again.reset(seed=2) == 2


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


async def _connect_and_drop(url: str, i: int, obs: dict) -> None:
    """One short connection, left in one of four ways: closed at once; closed mid-episode;
    dropped (TCP abort, no close handshake) mid-episode; dropped with a request in flight."""
    ws = await aconnect(url, compression=None, proxy=None)
    await ws.recv()
    how = i % 4
    if how == 0:
        await ws.close()
        return
    await ws.send(pack({"type": "reset", "seed": i}))
    await ws.recv()
    await ws.send(pack({"type": "act", "obs": obs}))
    if how == 3:
        ws.transport.abort()
        return
    await ws.recv()
    if how == 2:
        ws.transport.abort()
        return
    await ws.close()


def test_a_thousand_connects_leak_nothing():
    """1,000 connections, most of them left mid-episode (some with no close handshake, some
    with a request in flight): afterwards no session, connection or thread is left, and
    memory is flat."""
    from websockets.asyncio.server import ServerConnection

    server = PolicyServer(ScriptedPolicy())  # the policy is not what is measured
    obs = {"agent_pos": np.zeros(13, np.float32)}

    async def connects(start: int, n: int, parallel: int = 8) -> None:
        for k in range(start, start + n, parallel):
            await asyncio.gather(*(_connect_and_drop(url, i, obs) for i in range(k, k + parallel)))

    def settle() -> None:
        t0 = time.monotonic()
        while server.n_connections and time.monotonic() - t0 < 20:
            time.sleep(0.02)
        gc.collect()

    with serve_in_thread(server) as url:
        asyncio.run(connects(0, 200))  # warm-up: allocator pools, caches
        settle()
        threads, rss = threading.active_count(), _rss_mib()
        t0 = time.perf_counter()
        asyncio.run(connects(200, 1000))
        seconds = time.perf_counter() - t0
        settle()
        assert server.n_connections == 0 and server.n_sessions_alive == 0
        assert not [o for o in gc.get_objects() if type(o) is ServerConnection]
        assert threading.active_count() == threads
        grown = _rss_mib() - rss
        assert grown < 16, f"RSS grew {grown:.1f} MiB over 1,000 connections"
        assert seconds < 60, f"1,000 connections took {seconds:.0f} s"
        assert server.connections_total == 1200
        with PolicyClient(url) as client:  # and it still serves
            client.reset(seed=0)
            assert client.act(obs).shape == (10,)


def test_act_before_reset_is_a_named_error_and_infer_needs_none():
    """An act on a connection that has no episode yet is answered with ``no_episode`` (it
    silently started an episode with a random seed); the connection goes on, a reset starts
    the episode, and the stateless infer needs no reset."""
    server = PolicyServer(ScriptedPolicy())
    frame = {"agent_pos": np.zeros(13, np.float32)}
    with serve_in_thread(server) as url:
        ws = _raw(url, reset=False)
        for _ in range(2):  # asked twice: the same answer, nothing started meanwhile
            reply = _ask(ws, {"type": "act", "obs": frame, "id": 5})
            assert (reply["type"], reply["error"], reply["request"], reply["id"]) == (
                "error", "no_episode", "act", 5)  # fmt: skip
            assert "act before reset" in reply["message"] and "'reset'" in reply["message"]
        window = {"agent_pos": np.zeros((2, 13), np.float32)}
        assert _ask(ws, {"type": "infer", "obs": window})["type"] == "chunk"
        assert _ask(ws, {"type": "reset", "seed": 3}) == {"type": "reset", "seed": 3, "episode": 1}
        assert _ask(ws, {"type": "act", "obs": frame})["step"] == 1
        with PolicyClient(url) as client, pytest.raises(RemoteError, match="no_episode: act"):
            client.act(frame)
        ws.close()


def test_an_image_that_changes_dtype_mid_episode_is_named():
    """A wrist image may come as uint8 (0..255) or float (0..1), but not both in one episode:
    the controller would stack the two scales into one window silently."""
    policy = ScriptedPolicy()
    policy.config.obs_keys = ("wrist_rgb", "agent_pos")
    frame = lambda img: {"wrist_rgb": img, "agent_pos": np.zeros(13, np.float32)}
    u8, f32 = np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8, 3), np.float32)
    with serve_in_thread(PolicyServer(policy)) as url, PolicyClient(url) as client:
        client.reset(seed=0)
        client.act(frame(u8))
        with pytest.raises(RemoteError, match="'wrist_rgb' is float32, but this episode's first "
                           "frame was uint8"):  # fmt: skip
            client.act(frame(f32))
        assert client.act(frame(u8)).shape == (10,)
        client.reset(seed=0)
        assert client.act(frame(f32)).shape == (10,)
