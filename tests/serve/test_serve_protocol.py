"""The wire format: arrays round-trip exactly; anything outside the protocol is refused by name."""

import re

import msgpack
import numpy as np
import pytest
import torch

from equimanip.serve import ProtocolError, decode_array, encode_array, pack, unpack

DTYPES = ["bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
          "float16", "float32", "float64"]  # fmt: skip


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", [(), (0,), (13,), (2, 5, 3)])
def test_arrays_round_trip_exactly(dtype, shape):
    rng = np.random.default_rng(0)
    a = np.asarray(rng.normal(size=shape) * 100).astype(dtype)
    msg = {"type": "act", "obs": {"x": a, "nested": [a, {"y": a}]}, "n": np.int64(3)}
    out = unpack(pack(msg))
    for got in (out["obs"]["x"], out["obs"]["nested"][0], out["obs"]["nested"][1]["y"]):
        assert got.dtype == a.dtype and got.shape == a.shape
        np.testing.assert_array_equal(got, a)
        assert got.flags.writeable and got.flags.c_contiguous
    assert out["n"] == 3 and type(out["n"]) is int


def test_non_contiguous_big_endian_and_tensor_inputs():
    a = np.arange(24, dtype=np.float32).reshape(4, 6)[:, ::2]  # a strided view
    np.testing.assert_array_equal(unpack(pack({"type": "t", "a": a}))["a"], a)
    big = np.arange(5, dtype=">f8")
    got = decode_array(encode_array(big))
    assert got.dtype == np.float64 and got.dtype.isnative
    np.testing.assert_array_equal(got, big)
    t = torch.arange(6, dtype=torch.float32).reshape(2, 3)
    np.testing.assert_array_equal(unpack(pack({"type": "t", "a": t}))["a"], t.numpy())


def _array_map(**over):
    d = encode_array(np.zeros((2, 3), np.float32))
    d.update(over)
    return d


@pytest.mark.parametrize(
    "bad, msg",
    [
        (_array_map(dtype="|O8"), "dtype '|O8' is not one of"),
        (_array_map(dtype="<c8"), "dtype '<c8' is not one of"),
        (_array_map(dtype="f4"), "dtype 'f4' is not one of"),
        (_array_map(dtype=7), "dtype 7 is not one of"),
        (_array_map(shape=[2, -3]), r"shape \[2, -3\] must be a list"),
        (_array_map(shape=[True, 3]), r"shape \[True, 3\] must be a list"),
        (_array_map(shape=[1] * 33), "at most 32 integers"),
        (_array_map(shape=[4, 3]), r"needs 48 bytes; got 24"),
        (_array_map(data="text"), "data must be msgpack bin, got str"),
        ({"__ndarray__": 1, "dtype": "<f4", "shape": [1]}, "exactly the keys"),
    ],
)
def test_bad_array_maps_are_named(bad, msg):
    with pytest.raises(ProtocolError, match=msg):
        decode_array(bad)
    raw = msgpack.packb({"type": "act", "obs": {"agent_pos": bad}})
    with pytest.raises(ProtocolError, match=msg):  # also when it arrives inside a message
        unpack(raw)


@pytest.mark.parametrize(
    "raw, msg",
    [
        ("a text frame", "expected a binary websocket message"),
        # each decoding error says what was wrong (it was "FormatError: " with nothing after)
        (b"\xc1\x00garbage", "byte 0xc1 at offset 0 of 9 starts no msgpack value"),
        (b"\x82\xa4type\xa3act\xa3obs\xc1", "byte 0xc1 at offset 14 of 15"),
        (msgpack.packb({"type": "act"})[:-2], "ends inside a msgpack value after 8 bytes"),
        (
            msgpack.packb({"type": "a"}) + b"\x01",
            "1 byte follows the first msgpack value (which ends at offset 8)",
        ),
        (b"", "the message is empty (0 bytes)"),
        (b"\x91" * 2000, "nested deeper than msgpack's limit"),
        (
            b"\xdd\xff\xff\xff\xff",
            "declares an array of 4294967295 items, more than its 5 bytes",
        ),
        (b"\x81\xa4type\xa2\xff\xfe", "a msgpack str is not valid UTF-8"),
        (msgpack.packb([1, 2]), "must be a msgpack map, got list"),
        (msgpack.packb({"obs": {}}), "needs a string 'type'"),
        (msgpack.packb({"type": 3}), "needs a string 'type'"),
        (msgpack.packb({1: "x", "type": "a"}), "a map key is a msgpack int; every map key must"),
        # str and bin keys in one map (sorting them raised TypeError: the server closed, 1011)
        (msgpack.packb({"type": "act", b"obs": {}}), "map key b'obs' is msgpack bin, not str"),
        (msgpack.packb({b"type": "act"}), "map key b'type' is msgpack bin"),
        (
            msgpack.packb({"type": "a", "o": {"k": {"__ndarray__": 1, b"dtype": "<f4"}}}),
            "map key b'dtype' is msgpack bin",
        ),
        (msgpack.packb({"type": "a", "x": msgpack.ExtType(5, b"pickle")}), "extension type 5"),
    ],
)
def test_bad_messages_are_named(raw, msg):
    with pytest.raises(ProtocolError, match=re.escape(msg)):
        unpack(raw)


def test_pack_refuses_what_the_protocol_cannot_carry():
    with pytest.raises(ProtocolError, match="dtype object cannot be sent"):
        pack({"type": "t", "a": np.array([{}, None], dtype=object)})
    with pytest.raises(ProtocolError, match="dtype <U3 cannot be sent"):
        pack({"type": "t", "a": np.array(["abc"])})
    with pytest.raises(ProtocolError, match="cannot send a set"):
        pack({"type": "t", "a": {1, 2}})
