"""Wire protocol: value encoding round trips, space JSON, framing over a real socketpair, refusals."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from gymnasium import spaces

from ldm_core.envs import wire
from ldm_core.envs.client import _through_frame
from ldm_core.envs.wire import polling, space_from_json


def roundtrip(value):
    return _through_frame("x", value)[1]


@pytest.mark.parametrize("dtype", ["float32", "float64", "uint8", "int64", "int8", "bool", "complex64", ">i4"])
def test_arrays_keep_dtype_shape_and_values(dtype):
    arr = (np.arange(24).reshape(2, 3, 4) % 2).astype(dtype)
    out = roundtrip(arr)
    assert out.dtype == arr.dtype and out.shape == arr.shape
    np.testing.assert_array_equal(out, arr)
    out[0, 0, 0] = 1  # received arrays are writable copies


def test_nested_values_keep_python_and_numpy_types():
    value = {
        "a": (np.float32(1.5), 2, 3.25, True, None, "s"),
        "b": [np.int64(7), {"c": np.zeros((0, 3))}],
        "nan": float("nan"),
        "big": np.arange(100_000, dtype=np.float64),
    }
    out = roundtrip(value)
    assert isinstance(out["a"], tuple) and type(out["a"][0]) is np.float32 and out["a"][0] == 1.5
    assert out["a"][1:] == (2, 3.25, True, None, "s") and type(out["a"][1]) is int
    assert type(out["b"][0]) is np.int64 and out["b"][1]["c"].shape == (0, 3)
    assert np.isnan(out["nan"])
    np.testing.assert_array_equal(out["big"], value["big"])


def test_non_contiguous_arrays_are_sent_in_order():
    arr = np.arange(20, dtype=np.float32).reshape(4, 5)[:, ::2]
    np.testing.assert_array_equal(roundtrip(arr), arr)


def test_objects_are_never_pickled():
    with pytest.raises(wire.ProtocolError, match="dtype object"):
        wire.encode_frame("x", np.array([object()]))
    assert roundtrip({"obj": object()})["obj"].startswith("<object")
    with pytest.raises(wire.ProtocolError, match="refusing"):
        wire.decode_frame(b'{"op":"x","a":{"__nd__":0},"b":[["|O",[1]]]}', bytearray(8))


def test_malformed_header_is_a_protocol_error():
    with pytest.raises(wire.ProtocolError, match="malformed"):
        wire.decode_frame(b"not json", b"")
    with pytest.raises(wire.ProtocolError, match="payload of 8 bytes, but its arrays take 40"):
        wire.decode_frame(b'{"op":"x","a":{"__nd__":0},"b":[["<f4",[10]]]}', bytearray(8))


SPACES = [
    spaces.Box(-1.0, 1.0, (3,), np.float32),
    spaces.Box(np.array([-np.inf, 0.0]), np.array([np.inf, 2.0]), dtype=np.float64),
    spaces.Box(0, 255, (84, 84, 3), np.uint8),
    spaces.Discrete(5, start=-2),
    spaces.MultiDiscrete([3, 4, 2]),
    spaces.MultiDiscrete(np.array([[2, 3], [4, 5]]), start=np.array([[1, 1], [0, 0]])),
    spaces.MultiBinary(6),
    spaces.MultiBinary([2, 3]),
    spaces.Tuple([spaces.Discrete(32), spaces.Discrete(11), spaces.Discrete(2)]),
    spaces.Dict(
        {
            "image": spaces.Box(0, 255, (16, 16, 3), np.uint8),
            "direction": spaces.Discrete(4),
            "pos": spaces.Tuple([spaces.Box(-1, 1, (2,)), spaces.MultiBinary(2)]),
        }
    ),
    spaces.Text(12, min_length=1, charset="abc "),
]


@pytest.mark.parametrize("space", SPACES, ids=lambda s: type(s).__name__)
def test_space_json_round_trip(space):
    back = space_from_json(wire.space_to_json(space))
    assert back == space
    if isinstance(space, spaces.Dict):
        assert list(back.spaces) == list(space.spaces)  # key order is the flattening order


def test_unknown_space_is_refused_with_its_name():
    with pytest.raises(wire.ProtocolError, match="Graph"):
        wire.space_to_json(spaces.Graph(spaces.Box(0, 1, (2,)), None))


def test_framed_socket_large_frames_and_receive_timeout():
    a, b = socket.socketpair()
    fa, fb = wire.FramedSocket(a, timeout=0.3), wire.FramedSocket(b, timeout=5)
    big = np.random.default_rng(0).integers(0, 255, (210, 160, 3, 4), dtype=np.uint8)
    for value in ({"small": 1}, big, [big[0], "x"]):
        sender = threading.Thread(target=fa.send, args=("msg", value))  # a large frame fills the socket buffer
        sender.start()
        op, out = fb.recv()
        sender.join()
        assert op == "msg"
        np.testing.assert_equal(out, value)
    start = time.monotonic()
    with pytest.raises(wire.ConnectionLost, match="no answer within 0.3s"):
        fa.recv()
    assert time.monotonic() - start < 2
    fb.close()
    with pytest.raises(wire.ConnectionLost, match="closed"):
        fa.recv()
    fa.close()


def test_server_answers_a_malformed_frame_with_an_error_and_goes_on():
    from ldm_core.envs import server

    a, b = socket.socketpair()
    worker = threading.Thread(target=server.serve_connection, args=(wire.FramedSocket(b),))
    worker.start()
    client = wire.FramedSocket(a, timeout=10)
    client.send("bogus-op")
    op, error = client.recv()
    assert op == "error" and error["type"] == "ProtocolError" and error["message"].startswith("unknown op 'bogus-op'")
    head = b"{not json"
    a.sendall(wire.PREFIX.pack(len(head), 0) + head)
    op, error = client.recv()
    assert op == "error" and "malformed frame header" in error["message"]
    client.send("hello")  # a malformed frame read whole: the connection goes on
    assert client.recv()[1]["protocol"] == wire.PROTOCOL_VERSION
    a.sendall(wire.PREFIX.pack(1 << 30, 1 << 30))  # over the limit: the stream is lost, the connection closes
    op, error = client.recv()
    assert op == "error" and "exceeds this receiver's limit" in error["message"]
    worker.join(timeout=10)
    assert not worker.is_alive()
    client.close()


@pytest.mark.parametrize("delay_s", [0.0, 0.05])  # answered within the polling budget / after it (then blocks)
def test_spinning_receive_gets_the_frame_either_way(delay_s):
    a, b = socket.socketpair()
    client = wire.FramedSocket(a, timeout=5, spin=0.002)
    peer = wire.FramedSocket(b, timeout=5)

    def answer():
        op, value = peer.recv()
        time.sleep(delay_s)
        peer.send("ok", {"echo": value, "arr": np.arange(3, dtype=np.int16)})

    worker = threading.Thread(target=answer)
    worker.start()
    try:
        client.send("step", np.ones(2))
        op, value = client.recv()
        assert op == "ok" and value["echo"].tolist() == [1.0, 1.0] and value["arr"].dtype == np.int16
    finally:
        worker.join()
        client.close()
        peer.close()


def test_spinning_receive_still_reports_a_closed_peer():
    a, b = socket.socketpair()
    client = wire.FramedSocket(a, timeout=5, spin=0.002)
    b.close()
    with pytest.raises(wire.ConnectionLost, match="closed"):
        client.recv()
    client.close()


@pytest.mark.parametrize("value,spin", [(None, 0.0), ("auto", 0.0), ("250", 250e-6)])
def test_a_plain_connection_polls_only_when_ldm_env_spin_us_is_a_number(monkeypatch, value, spin):
    """A connection of its own (the TCP sidecar's) never polls on auto: only child servers do (launch)."""
    from ldm_core.envs.client import SocketConnection

    if value is None:
        monkeypatch.delenv("LDM_ENV_SPIN_US", raising=False)
    else:
        monkeypatch.setenv("LDM_ENV_SPIN_US", value)
    a, b = socket.socketpair()
    assert SocketConnection(a, "t").framed.spin == pytest.approx(spin)
    a.close()
    b.close()


@pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity") or polling._RUSAGE_THREAD is None,
    reason="pins a competitor to this CPU and reads thread context switches (Linux)",
)
def test_a_poller_blocks_once_another_task_wants_its_cpu():
    """With a busy process on the same CPU, a receive with a long polling budget soon blocks instead of taking
    turns with it (a poller that kept yielding would be switched out once per time slice of the competitor)."""
    import resource

    saved = os.sched_getaffinity(0)
    cpu = {min(saved)}
    os.sched_setaffinity(0, cpu)
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    a, b = socket.socketpair()
    try:
        os.sched_setaffinity(busy.pid, cpu)
        time.sleep(0.2)  # the competitor is running
        client = wire.FramedSocket(a, timeout=5, spin=10.0)
        timer = threading.Timer(0.5, lambda: wire.FramedSocket(b).send("ok", 1))
        timer.start()
        before = resource.getrusage(resource.RUSAGE_THREAD).ru_nivcsw
        assert client.recv() == ("ok", 1)
        switched_out = resource.getrusage(resource.RUSAGE_THREAD).ru_nivcsw - before
        assert switched_out <= 5
        timer.join()
    finally:
        busy.kill()
        busy.wait()
        os.sched_setaffinity(0, saved)
        a.close()
        b.close()


def test_no_polling_while_the_machine_has_more_runnable_tasks_than_cpus(monkeypatch):
    calls = []
    monkeypatch.setattr(polling, "_cpus_to_spare", lambda: False)
    assert wire.poll_until(lambda: calls.append(1) or False, 1.0) is False
    assert calls == []  # gave up before the first poll: blocking is the answer under load
    monkeypatch.setattr(polling, "_cpus_to_spare", lambda: True)
    monkeypatch.setattr(polling, "_context_switches", lambda: 0)  # no yield ran another task (a busy CI machine may)
    assert wire.poll_until(lambda: calls.append(1) or len(calls) == 3, 1.0) is True


def test_a_receive_buffer_grows_with_what_arrived_not_with_what_a_header_claims():
    a, b = socket.socketpair()
    receiver = wire.FramedSocket(b, timeout=0.5, max_frame=256 << 20)
    sender = threading.Thread(target=a.sendall, args=(wire.PREFIX.pack(16, 200 << 20) + b"x" * 300_000,))
    sender.start()  # claims 200 MiB, sends 300 kB (more than a socket buffer holds), then stalls
    start = time.monotonic()
    with pytest.raises(wire.ConnectionLost, match="incomplete frame: 300008 bytes arrived, not the rest within 0.5s"):
        receiver.recv()
    assert time.monotonic() - start < 3
    sender.join()
    assert len(receiver._buf) <= 2 * 300_008
    a.close()
    receiver.close()
    a, b = socket.socketpair()
    receiver = wire.FramedSocket(b, timeout=0.5, max_frame=256 << 20)
    a.sendall(wire.PREFIX.pack(16, (256 << 20) - 15))
    with pytest.raises(wire.FramingError, match="a frame of 268435457 bytes exceeds this receiver's limit"):
        receiver.recv()
    assert len(receiver._buf) == 1 << 16
    a.close()
    receiver.close()


def test_a_frame_that_trickles_in_must_still_be_complete_within_the_timeout():
    """One byte at a time, each well within the receive timeout: the frame as a whole is bounded all the same."""
    a, b = socket.socketpair()
    receiver = wire.FramedSocket(b, timeout=0.4)
    stop = threading.Event()

    def trickle():
        a.sendall(wire.PREFIX.pack(100, 0))
        while not stop.wait(0.1):
            a.sendall(b" ")

    sender = threading.Thread(target=trickle)
    sender.start()
    start = time.monotonic()
    try:
        with pytest.raises(wire.ConnectionLost, match="incomplete frame"):
            receiver.recv()
        assert time.monotonic() - start < 2
    finally:
        stop.set()
        sender.join()
        a.close()
        receiver.close()


def test_limits_in_mib_are_checked():
    assert wire.max_frame_bytes(1.5) == 3 << 19 and wire.max_frame_bytes(10**6) == wire.MAX_FRAME
    for bad in (0, -1, "x", float("nan")):
        with pytest.raises(ValueError, match="max frame must be a"):
            wire.max_frame_bytes(bad)
