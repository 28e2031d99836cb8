"""docs/serve.md is the protocol: a client written from it alone (``_doc_client.py``: raw
websockets + msgpack, no equimanip) gets what the page says, for every message, metadata field
and error code, and the page names everything the server sends."""

import ast
import re
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
from _doc_client import DocClient, ServerError, encode
from _eval_fakes import ScriptedPolicy
from websockets.exceptions import ConnectionClosed

from equimanip.eval import controller_for, load_for_eval
from equimanip.serve import PolicyServer, serve_in_thread

DOC = Path(__file__).parents[2] / "docs" / "serve.md"
SERVER_SRC = Path(__file__).parents[2] / "src" / "equimanip" / "serve" / "server.py"


def _table_names(heading: str) -> list[str]:
    """The first column (`name`) of the table under ``heading`` in docs/serve.md."""
    text = DOC.read_text()
    part = text[text.index(heading) :]
    part = part[: part.index("\n## ", 1)] if "\n## " in part[1:] else part
    return re.findall(r"^\| `([a-z_]+)` \|", part, flags=re.M)


def test_the_doc_client_imports_nothing_of_equimanip():
    tree = ast.parse((Path(__file__).parent / "_doc_client.py").read_text())
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            roots.add((node.module or "").split(".")[0])
    assert roots <= {"__future__", "typing", "msgpack", "numpy", "websockets"}, roots


def test_the_page_names_every_metadata_field_and_error_code(served):
    server, url = served
    with DocClient(url) as c:
        sent = set(c.metadata)
    assert sent == set(_table_names("## The `metadata` message")), sent
    codes = set(re.findall(r'_error\(\s*"([a-z_]+)"', SERVER_SRC.read_text()))
    codes |= {"unauthorized"}  # sent from the handler's own call
    assert codes == set(_table_names("## Errors")), codes


def _frames(n: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [{"agent_pos": rng.normal(size=13).astype(np.float32)} for _ in range(n)]


def test_doc_client_resets_acts_and_infers_as_the_evaluator_does(served, tiny_run):
    _, url = served
    frames = _frames(18)
    with DocClient(url) as c:
        m = c.metadata
        assert (m["type"], m["protocol"], m["policy"]) == ("metadata", 1, "dp")
        assert m["obs_keys"] == list(m["obs"]) == ["agent_pos"]
        assert m["obs"]["agent_pos"] == {"shape": [13], "dtype": "float32"}
        assert m["action_dim"] == 10 and m["run"]["task"] == "line"
        assert c.ask({"type": "metadata", "id": 9}) == {**m, "id": 9}
        assert c.reset(7) == {"type": "reset", "seed": 7, "episode": 1}
        replies = [c.act(f) for f in frames]
        drawn = c.reset(None)
        assert drawn["episode"] == 2 and isinstance(drawn["seed"], int)
        window = {"agent_pos": np.stack([frames[0]["agent_pos"], frames[1]["agent_pos"]])}
        chunk = c.infer(window)["actions"]
    ctrl = controller_for(load_for_eval(tiny_run)[0], 7)
    ctrl.reset()
    local = np.stack([ctrl.act(f) for f in frames])
    actions = np.stack([r["action"] for r in replies])
    assert actions.dtype == np.float32 and actions.shape == (18, 10)
    np.testing.assert_array_equal(actions, local)  # bit for bit, as the page says
    assert [r["step"] for r in replies] == list(range(1, 19))
    # n_action_steps=8 actions per chunk: the policy runs at steps 1, 9 and 17
    assert [i + 1 for i, r in enumerate(replies) if r["new_chunk"]] == [1, 9, 17]
    assert chunk.dtype == np.float32 and chunk.shape == (m["horizon"], 10)


class _ExplodingPolicy(ScriptedPolicy):
    def predict_action(self, obs, generator=None):
        if float(obs["agent_pos"][0, -1, 0]) < -100:
            raise RuntimeError("simulated bug in the policy")
        return super().predict_action(obs, generator)


def test_doc_client_meets_every_error_code_and_the_connection_goes_on():
    zeros = {"agent_pos": np.zeros(13, np.float32)}
    seen: set[str] = set()

    def refused(c, payload, code, words):
        reply = c.send_raw(payload if isinstance(payload, (bytes, str)) else
                           msgpack.packb(payload, use_bin_type=True))  # fmt: skip
        assert reply["type"] == "error" and reply["error"] == code, reply
        assert words in reply["message"], (words, reply["message"])
        seen.add(code)
        return reply

    server = PolicyServer(_ExplodingPolicy(), {"task": "line"}, max_message_bytes=4096)
    with serve_in_thread(server) as url, DocClient(url) as c:
        # no_episode: an act before the first reset starts nothing
        reply = refused(c, {"type": "act", "obs": {"agent_pos": encode(zeros["agent_pos"])},
                            "id": "x"}, "no_episode", "act before reset")  # fmt: skip
        assert (reply["request"], reply["id"]) == ("act", "x")
        assert c.reset(0)["episode"] == 1
        # bad_request: each names what was wrong; the connection and episode go on
        cases = [
            (b"\xc1\x00junk", "byte 0xc1 at offset 0"),
            ("a text frame", "got text"),
            (b"", "empty"),
            (msgpack.packb({"type": "act"}, use_bin_type=True)[:-1], "ends inside a msgpack"),
            (msgpack.packb({"type": "act", b"obs": {}}, use_bin_type=True), "map key b'obs'"),
            ({"type": "fly"}, "unknown message type 'fly'"),
            ({"type": "act", "obs": {"agent_pos": encode(np.zeros(12, np.float32))}},
             "must have shape (13,), got (12,)"),
            ({"type": "act", "obs": {"agent_pos": {**encode(zeros["agent_pos"]), "dtype": "|O8"}}},
             "dtype '|O8' is not one of"),
            ({"type": "reset", "seed": -1}, "seed=-1"),
        ]  # fmt: skip
        for payload, words in cases:
            refused(c, payload, "bad_request", words)
            assert c.act(zeros)["type"] == "action"
        assert c.act(zeros)["step"] == len(cases) + 1  # the refusals left the episode alone
        # too_large: over max_message_bytes, answered; past 4 x that, this connection is closed
        refused(c, {"type": "act", "obs": {"agent_pos": encode(np.zeros(2000, np.float32))}},
                "too_large", "max_message_bytes=4096")  # fmt: skip
        # internal: the policy failed; the connection goes on
        c.reset(0)
        refused(c, {"type": "act", "obs": {"agent_pos": encode(np.full(13, -1e3, np.float32))}},
                "internal", "simulated bug")  # fmt: skip
        assert c.ask({"type": "metadata"})["type"] == "metadata"
        c.ws.send(msgpack.packb({"type": "act", "obs": {"x": encode(np.zeros(5000, np.float32))}}))
        with pytest.raises(ConnectionClosed) as closed:
            c.ws.recv(timeout=10)
        assert closed.value.rcvd.code == 1009
    # unauthorized: sent instead of the metadata, then close code 1008
    with serve_in_thread(PolicyServer(ScriptedPolicy(), token="s3cret")) as url:
        for token in (None, "wrong"):
            c = DocClient(url, token=token)
            assert c.metadata["type"] == "error" and c.metadata["error"] == "unauthorized"
            seen.add("unauthorized")
            with pytest.raises(ConnectionClosed) as closed:
                c.ws.recv(timeout=10)
            assert closed.value.rcvd.code == 1008
        with DocClient(url, token="s3cret") as c:
            assert c.metadata["type"] == "metadata" and c.reset(1)["seed"] == 1
    assert seen == set(_table_names("## Errors"))


def test_wrist_rgb_as_uint8_or_as_float_in_0_1_and_nothing_else():
    """The e3flow / dp docs take the wrist image as uint8 or as float in [0, 1]; so does the
    server (it refused floats): the same picture either way gives the same actions."""
    from equimanip.data import make_synthetic_store
    from equimanip.policies import config_class, make_policy

    store = make_synthetic_store(None, n_episodes=2, episode_len=12, n_points=16,
                                 wrist_rgb=(84, 84))  # fmt: skip
    torch.manual_seed(0)
    policy = make_policy(config_class("dp").tiny(obs_keys=("agent_pos", "wrist_rgb")))
    policy.fit_normalizer(store)
    rng = np.random.default_rng(0)
    pictures = [rng.integers(0, 256, size=(84, 84, 3), dtype=np.uint8) for _ in range(3)]
    pos = np.zeros(13, np.float32)
    with serve_in_thread(PolicyServer(policy)) as url, DocClient(url) as c:
        spec = c.metadata["obs"]["wrist_rgb"]
        assert spec == {"shape": [84, 84, 3], "dtype": "uint8", "float_range": [0.0, 1.0]}
        runs = {}
        for kind in ("uint8", "float32", "float64"):
            c.reset(3)
            frames = pictures if kind == "uint8" else [p.astype(kind) / 255 for p in pictures]
            runs[kind] = [c.act({"agent_pos": pos, "wrist_rgb": f})["action"] for f in frames]
        np.testing.assert_allclose(runs["float32"], runs["uint8"], atol=1e-5)
        np.testing.assert_allclose(runs["float64"], runs["uint8"], atol=1e-5)
        c.reset(3)
        for img, words in [
            (pictures[0].astype(np.float32), "values in [0, 255]; floats must be in [0, 1]"),
            (pictures[0].astype(np.int32), "must be uint8 (0..255) or floating point in [0, 1]"),
            (np.full((84, 84, 3), np.nan, np.float32), "holds NaN or inf"),
        ]:
            with pytest.raises(ServerError, match=re.escape(words)) as err:
                c.act({"agent_pos": pos, "wrist_rgb": img})
            assert err.value.code == "bad_request" and "'wrist_rgb'" in err.value.message
