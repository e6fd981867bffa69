"""Malformed frames, fuzzed over the frame grammar (hypothesis) and one by one: a reply for each, no crash.

The grammar: ``<II`` prefix + header + payload, the header a JSON object ``{"op", "a", "b"}`` whose parts are drawn
from valid and invalid forms alike (op a string / an int / a list / missing, array references in and out of range,
dtypes accepted and refused, shapes well- and ill-formed, nesting shallow and very deep), or raw bytes (not UTF-8,
not JSON); the payload sized right, short or long. Each frame goes, with a prefix that matches it, to a real server
session over a socketpair: every frame must get exactly one reply, a malformed one a ProtocolError, and the
connection must serve the next. Decoding alone must raise nothing but ProtocolError.
"""

from __future__ import annotations

import json
import socket
import threading

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ldm_core.envs import server, wire

FUZZ = settings(
    max_examples=250,
    deadline=None,
    database=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

DTYPES = [
    "<f4",
    "<f8",
    "|u1",
    "<i8",
    "|b1",
    "<c8",
    ">i4",
    "|O",
    "<U3",
    "|V8",
    "<M8[s]",
    "f4,i4",
    "(2,)f4",
    "nope",
    "",
    "float32",
]
OPS = [op for op in server.OPS if op != "close"] + ["bogus", "__init__", "op_hello", ""]

scalars = st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=8)
references = st.fixed_dictionaries(
    {"__nd__": st.integers(-3, 6) | st.text(max_size=3) | st.floats() | st.booleans()},
    optional={"__scalar__": st.integers(0, 1)},
)
tuples = st.fixed_dictionaries({"__tuple__": st.lists(scalars, max_size=3) | scalars})
values = st.recursive(
    scalars | references | tuples,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12,
)
shapes = st.lists(st.integers(-2, 6) | st.booleans() | st.text(max_size=2), max_size=3) | scalars
array_entries = st.lists(st.sampled_from(DTYPES) | st.integers(), min_size=2, max_size=2) | scalars
array_lists = (
    st.none() | st.lists(st.tuples(st.sampled_from(DTYPES), shapes).map(list) | array_entries, max_size=3) | scalars
)


@st.composite
def deep(draw):
    """A value nested far beyond anything a real frame holds (or than Python's recursion limit)."""
    depth = draw(st.sampled_from([wire.frames.MAX_DEPTH, wire.frames.MAX_DEPTH + 1, 3000, 100_000]))
    opener, closer = draw(st.sampled_from([("[", "]"), ('{"a":', "}"), ('{"__tuple__":[', "]}")]))
    return opener * depth + "0" + closer * depth


@st.composite
def headers(draw):
    """Header bytes: a JSON object from the grammar's valid and invalid parts, deep nesting, or raw bytes."""
    kind = draw(st.sampled_from(["object", "object", "object", "deep", "raw", "not-an-object"]))
    if kind == "raw":
        return draw(
            st.binary(max_size=40)
            | st.sampled_from([b"\xff\xfe{}", b'{"op":"hello"}\xc3', b"{", b'{"op":"hello"} trailing'])
        )
    if kind == "not-an-object":
        return json.dumps(draw(st.lists(scalars, max_size=3) | scalars)).encode()
    if kind == "deep":
        return ('{"op":"step","a":' + draw(deep()) + "}").encode()
    header = {}
    if draw(st.integers(0, 9)):
        header["op"] = draw(
            st.sampled_from(OPS) | st.integers() | st.lists(st.text(max_size=3), max_size=2) | st.none()
        )
    if draw(st.booleans()):
        header["a"] = draw(values)
    if draw(st.booleans()):
        header["b"] = draw(array_lists)
    return json.dumps(header, allow_nan=True).encode("utf-8")


@st.composite
def frames(draw):
    """(header bytes, payload bytes): the payload sized for the header's arrays, or off by a little."""
    head = draw(headers())
    size = _payload_size(head)
    payload_len = draw(
        st.sampled_from([size, size, max(size - 1, 0), size + 3, 0]) if size is not None else st.integers(0, 24)
    )
    payload_len = min(payload_len, 4096)
    return head, bytes(draw(st.binary(min_size=payload_len, max_size=payload_len)))


def _payload_size(head: bytes) -> int | None:
    """The payload a header's array list implies, where it is well-formed enough to tell."""
    try:
        return wire.frames._parse_header(head)[3]
    except wire.ProtocolError:
        return None


@pytest.fixture(scope="module")
def session():
    """One server session over a real socketpair, served in a thread for the whole module; yields the client end."""
    a, b = socket.socketpair()
    worker = threading.Thread(target=server.serve_connection, args=(wire.FramedSocket(b),), daemon=True)
    worker.start()
    client = wire.FramedSocket(a, timeout=10)
    yield client, worker
    client.send("close")
    client.recv()
    worker.join(timeout=10)
    client.close()


@FUZZ
@given(frame=frames())
def test_decoding_raises_nothing_but_protocol_error(frame):
    head, payload = frame
    try:
        op, _ = wire.decode_frame(head, bytearray(payload))
    except wire.ProtocolError:
        return
    assert type(op) is str


@FUZZ
@given(frame=frames())
def test_every_fuzzed_frame_gets_one_reply_and_the_connection_goes_on(session, frame):
    client, worker = session
    head, payload = frame
    client.sock.sendall(wire.PREFIX.pack(len(head), len(payload)) + head + payload)
    op, reply = client.recv()
    assert op in ("ok", "error") and worker.is_alive()
    try:
        sent_op, _ = wire.decode_frame(head, bytearray(payload))
    except wire.ProtocolError as exc:
        assert op == "error" and reply["type"] == "ProtocolError" and reply["message"] == str(exc)
        return
    if sent_op not in server.OPS:
        assert op == "error" and reply["message"].startswith("unknown op")


def test_the_connection_still_serves_after_the_fuzzing(session):
    client, worker = session
    client.send("hello")
    assert client.recv()[1]["protocol"] == wire.PROTOCOL_VERSION and worker.is_alive()


@pytest.mark.filterwarnings("ignore:.*render method without specifying any render mode")
def test_values_of_a_made_env_are_fuzzed_too():
    """Requests to a session holding real envs (a vector of CartPoles): random actions, seeds and options are
    refused with a reply, and the envs step on afterwards."""
    a, b = socket.socketpair()
    worker = threading.Thread(target=server.serve_connection, args=(wire.FramedSocket(b),), daemon=True)
    worker.start()
    client = wire.FramedSocket(a, timeout=30)
    client.send("make", {"env_id": "CartPole-v1", "num_envs": 2, "vector": True, "autoreset": True})
    assert client.recv()[0] == "ok"

    @settings(FUZZ, max_examples=150)
    @given(op=st.sampled_from(["step", "reset", "render"]), value=values | st.just(np.zeros((2, 3), np.float32)))
    def fuzz(op, value):
        client.send(op, value)
        assert client.recv()[0] in ("ok", "error") and worker.is_alive()

    fuzz()
    client.send("reset", {"seed": 0})
    assert client.recv()[0] == "ok"
    client.send("step", np.zeros(2, np.int64))
    reply_op, (obs, rewards, *_) = client.recv()
    assert reply_op == "ok" and obs.shape == (2, 4) and rewards.tolist() == [1.0, 1.0]
    client.send("close")
    client.recv()
    worker.join(timeout=10)
    client.close()


templated = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(width=64),
    st.sampled_from(
        [
            np.zeros(3, np.float32),
            np.ones((2, 2), np.int64),
            np.zeros(0, np.uint8),
            np.arange(4, dtype=">i4"),
            np.zeros(3, np.float32)[::2],
        ]
    ),
    st.sampled_from([[], {}]),
)
messages = templated | st.lists(templated, max_size=5)


@FUZZ
@given(sequence=st.lists(messages, min_size=1, max_size=6))
def test_header_templates_write_the_bytes_the_encoder_writes(sequence):
    """A hot loop's frames take their header from a template (encode_frame): whatever came before, the bytes are
    those of the general encoder, so the receiver cannot tell."""
    for value in sequence:
        fast = b"".join(bytes(p) for p in wire.encode_frame("step", value))
        general = b"".join(bytes(p) for p in wire.frames._encode_frame("step", value))
        assert fast == general
